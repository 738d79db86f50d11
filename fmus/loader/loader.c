/* bipcons FMU loader: the library a host loads as binaries/linux64/<modelIdentifier>.so.

   pythonfmu's own library (shipped beside this one, renamed <modelIdentifier>.pythonfmu.so) does
   not link libpython: it needs a Python interpreter already in the process. This loader
   provides one, and guards the FMI 2.0 contract in front of it:

   * Python. If the process already has a running interpreter (a Python host: fmpy, libcosimpy,
     ecospy), the FMU shares it. Otherwise the loader dlopens the libpython recorded when the FMU
     was built (RTLD_GLOBAL), starts it with the recorded home and program name, no site module
     and no PYTHON* environment variables, puts the site-packages that hold numpy on sys.path,
     and releases the GIL (pythonfmu takes it with PyGILState_Ensure). pythonfmu starts Python
     only when Py_IsInitialized() is false, so the loader owns an interpreter it started; it
     never finalises it: the process exit ends it. (Finalising from an exit handler exits 0 as
     well, 10 of 10 runs of the C host of tests/hosts, but a host that unloads the FMU that
     started Python while it goes on with others would pull the interpreter from under them.)
     BIPCONS_FMU_PYTHON=/path/to/python names another interpreter (an FMU moved
     to another machine): the loader runs it once with the query script of the build
     (bipcons/fmus/loader/pyinfo.py) to learn its library, home and numpy. Without a usable
     Python, fmi2Instantiate logs what it looked for and which variable to set, and returns
     NULL.

   * The contract. Every instance has a state (instantiated, initialisation mode, step mode,
     step failed, terminated, error, fatal); a call not allowed in the instance's state returns
     fmi2Error with a logger message. Handles are checked against a registry of the live
     instances before anything is dereferenced: a freed or unknown handle is refused (a message
     on stderr, the only channel left) and fmi2Error returned, so use after free and double
     free cannot crash. Value references are checked against the model description (type and,
     for a set, causality) before the call reaches Python.

   Configuration (identifier, GUID, recorded Python, the variables) comes from the generated
   header included below; bipcons/fmus/loader/__init__.py writes it and compiles this file. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <limits.h>
#include <pthread.h>
#include <spawn.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>
#include <wchar.h>

#include "fmi2Functions.h"
#include "bipcons_loader_config.h"   /* generated: see the end of this comment block */

/* The generated header defines:
     BIPCONS_IDENT, BIPCONS_GUID                 strings
     BIPCONS_PY_LIBRARY, BIPCONS_PY_HOME, BIPCONS_PY_PROGRAM, BIPCONS_PY_STDLIB, BIPCONS_PY_PATH
     BIPCONS_PY_QUERY                            the query script (Python source)
     BIPCONS_NVARS and  static const unsigned char bipcons_var_kind[BIPCONS_NVARS];
                        static const char *const bipcons_var_name[BIPCONS_NVARS];      */

extern char **environ;

#define ENV_PYTHON "BIPCONS_FMU_PYTHON"

/* variable kinds: low 3 bits the type, then what may be set */
enum { T_NONE = 0, T_REAL = 1, T_INTEGER = 2, T_BOOLEAN = 3, T_STRING = 4 };
#define K_TYPE(k) ((k) & 7)
#define K_SETTABLE 8          /* parameter or input: may be set (the slave refuses a fixed
                                 parameter after initialisation itself) */

enum State { S_INSTANTIATED, S_INIT, S_STEP, S_STEP_FAILED, S_TERMINATED, S_ERROR, S_FATAL };
static const char *const STATE_NAME[] = {
    "instantiated", "initialization mode", "step mode", "step failed (fmi2DoStep returned fmi2Discard)",
    "terminated", "error", "fatal"};
#define ST(s) (1u << (s))
/* The getters: from initialisation mode on, as the FMI 2.0 co-simulation state machine says
   (section 4.2.4: fmi2GetXXX is not allowed in "instantiated"; the Reference FMUs refuse it
   too). */
#define READABLE (ST(S_INIT) | ST(S_STEP) | ST(S_STEP_FAILED) | ST(S_TERMINATED) | ST(S_ERROR))
#define RESETTABLE (ST(S_INSTANTIATED) | READABLE)
#define WRITABLE (ST(S_INSTANTIATED) | ST(S_INIT) | ST(S_STEP))
#define NOT_FATAL (RESETTABLE)

typedef struct Inst {
    fmi2Component real;               /* pythonfmu's component */
    enum State state;
    int logging;                      /* what the host asked for (fmi2OK messages only then) */
    char *name;
    fmi2CallbackFunctions cb;         /* the host's callbacks, copied */
    fmi2CallbackFunctions ours;       /* what pythonfmu gets: our logger, the host's memory */
} Inst;

/* ------------------------------------------------------------------ the real library */
static struct {
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *freeInstance;
    fmi2SetDebugLoggingTYPE *setDebugLogging;
    fmi2SetupExperimentTYPE *setupExperiment;
    fmi2EnterInitializationModeTYPE *enterInitializationMode;
    fmi2ExitInitializationModeTYPE *exitInitializationMode;
    fmi2TerminateTYPE *terminate;
    fmi2ResetTYPE *reset;
    fmi2GetRealTYPE *getReal;
    fmi2GetIntegerTYPE *getInteger;
    fmi2GetBooleanTYPE *getBoolean;
    fmi2GetStringTYPE *getString;
    fmi2SetRealTYPE *setReal;
    fmi2SetIntegerTYPE *setInteger;
    fmi2SetBooleanTYPE *setBoolean;
    fmi2SetStringTYPE *setString;
    fmi2DoStepTYPE *doStep;
    fmi2GetStatusTYPE *getStatus;
    fmi2GetRealStatusTYPE *getRealStatus;
    fmi2GetIntegerStatusTYPE *getIntegerStatus;
    fmi2GetBooleanStatusTYPE *getBooleanStatus;
    fmi2GetStringStatusTYPE *getStringStatus;
} R;

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static int ready = 0;                  /* 1: Python and the real library are up; -1: failed */
static char failure[4 * PATH_MAX + 512]; /* why, when ready == -1 */

#include "registry.c"   /* the live instances' hash set and the freed ones: shared with loader3.c */

/* ------------------------------------------------------------------ messages */
static void vlog(Inst *in, fmi2Status status, const char *fmt, va_list ap) {
    char msg[2048], esc[4096];
    vsnprintf(msg, sizeof msg, fmt, ap);
    if (!in || !in->cb.logger) {
        fprintf(stderr, "%s: %s\n", in && in->name ? in->name : BIPCONS_IDENT, msg);
        return;
    }
    /* the logger takes a printf format: escape '%' so the text arrives as written */
    size_t j = 0;
    for (size_t i = 0; msg[i] && j + 2 < sizeof esc; i++) {
        if (msg[i] == '%') esc[j++] = '%';
        esc[j++] = msg[i];
    }
    esc[j] = 0;
    in->cb.logger(in->cb.componentEnvironment, in->name, status, "bipcons", esc);
}

static void logf_(Inst *in, fmi2Status status, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(in, status, fmt, ap);
    va_end(ap);
}

/* pythonfmu's messages pass through here: always for fmi2Warning and worse, fmi2OK ones only
   when the host turned logging on. (pythonfmu itself drops every message, errors included,
   unless logging is on: the loader turns it on and filters.) */
static void relay(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                  fmi2String category, fmi2String message, ...) {
    Inst *in = (Inst *)env;
    if (!in || !in->cb.logger || (status == fmi2OK && !in->logging)) return;
    char esc[8192];
    size_t j = 0;
    for (size_t i = 0; message && message[i] && j + 2 < sizeof esc; i++) {
        if (message[i] == '%') esc[j++] = '%';
        esc[j++] = message[i];
    }
    esc[j] = 0;
    in->cb.logger(in->cb.componentEnvironment, name ? name : in->name, status, category, esc);
}

/* ------------------------------------------------------------------ finding an instance */
static Inst *find(fmi2Component c, const char *fn) {
    Inst *in = NULL;
    const char *freed = NULL;
    pthread_mutex_lock(&lock);
    if (cap_live) in = live[live_slot(c)];
    if (!in)
        for (size_t i = n_dead; i-- > 0;)
            if ((fmi2Component)dead[i] == c) { freed = dead[i]->name; break; }
    pthread_mutex_unlock(&lock);
    if (!in) {
        if (freed)
            fprintf(stderr, "%s: %s: instance %s was freed by fmi2FreeInstance: call refused "
                    "(fmi2Error)\n", BIPCONS_IDENT, fn, freed);
        else
            fprintf(stderr, "%s: %s: %p is not an instance of this FMU: call refused (fmi2Error)\n",
                    BIPCONS_IDENT, fn, c);
    }
    return in;
}

#include "pystart.c"   /* Python brought up, the GIL pinned per thread: shared with loader3.c */

/* the instance if ``fn`` is allowed in its state, else NULL (after a message) */
static Inst *enter(fmi2Component c, const char *fn, unsigned allowed) {
    pin_thread_state();
    Inst *in = find(c, fn);
    if (in && !(allowed & ST(in->state))) {
        logf_(in, fmi2Error, "%s: %s is not allowed in state '%s' (FMI 2.0 co-simulation "
              "state machine): call refused", in->name, fn, STATE_NAME[in->state]);
        return NULL;
    }
    return in;
}

/* the state after a forwarded call returned ``st`` (``ok`` the state on success) */
static fmi2Status after(Inst *in, fmi2Status st, enum State ok) {
    if (st == fmi2OK || st == fmi2Warning) in->state = ok;
    else if (st == fmi2Error) in->state = S_ERROR;
    else if (st == fmi2Fatal) in->state = S_FATAL;
    return st;
}

static const char *TYPE_NAME[] = {"(none)", "Real", "Integer", "Boolean", "String"};

static fmi2Status check_vrs(Inst *in, const char *fn, const fmi2ValueReference vr[], size_t nvr,
                            const void *values, int type, int set) {
    if (nvr && (!vr || !values)) {
        logf_(in, fmi2Error, "%s: %s: a NULL array for %zu values: call refused", in->name, fn, nvr);
        return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) {
        unsigned v = vr[i];
        if (v >= BIPCONS_NVARS || K_TYPE(bipcons_var_kind[v]) != type) {
            if (v < BIPCONS_NVARS)
                logf_(in, fmi2Error, "%s: %s: value reference %u is %s, a %s variable, not %s: "
                      "call refused (nothing was %s)", in->name, fn, v, bipcons_var_name[v],
                      TYPE_NAME[K_TYPE(bipcons_var_kind[v])], TYPE_NAME[type], set ? "set" : "read");
            else
                logf_(in, fmi2Error, "%s: %s: value reference %u is not a variable of this FMU "
                      "(it has %u): call refused (nothing was %s)", in->name, fn, v,
                      (unsigned)BIPCONS_NVARS, set ? "set" : "read");
            return fmi2Error;
        }
        if (set && !(bipcons_var_kind[v] & K_SETTABLE)) {
            logf_(in, fmi2Error, "%s: %s: %s is an output: only parameters and inputs can be set "
                  "(nothing was set)", in->name, fn, bipcons_var_name[v]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

static int load_real(void) {
    char path[PATH_MAX];
    void *h = open_real(path);
    if (!h) return -1;
    int miss = 0;
#define GET(field, name) R.field = (name##TYPE *)sym(h, #name, &miss)
    GET(instantiate, fmi2Instantiate);
    GET(freeInstance, fmi2FreeInstance);
    GET(setDebugLogging, fmi2SetDebugLogging);
    GET(setupExperiment, fmi2SetupExperiment);
    GET(enterInitializationMode, fmi2EnterInitializationMode);
    GET(exitInitializationMode, fmi2ExitInitializationMode);
    GET(terminate, fmi2Terminate);
    GET(reset, fmi2Reset);
    GET(getReal, fmi2GetReal);
    GET(getInteger, fmi2GetInteger);
    GET(getBoolean, fmi2GetBoolean);
    GET(getString, fmi2GetString);
    GET(setReal, fmi2SetReal);
    GET(setInteger, fmi2SetInteger);
    GET(setBoolean, fmi2SetBoolean);
    GET(setString, fmi2SetString);
    GET(doStep, fmi2DoStep);
    GET(getStatus, fmi2GetStatus);
    GET(getRealStatus, fmi2GetRealStatus);
    GET(getIntegerStatus, fmi2GetIntegerStatus);
    GET(getBooleanStatus, fmi2GetBooleanStatus);
    GET(getStringStatus, fmi2GetStringStatus);
#undef GET
    if (miss) {
        snprintf(failure, sizeof failure, "%s lacks an FMI 2.0 function", path);
        return -1;
    }
    keep_pystate(h);
    return 0;
}

static int ensure_ready(void) {
    pthread_mutex_lock(&lock);
    if (ready == 0) ready = (start_python() == 0 && load_real() == 0) ? 1 : -1;
    if (ready == 1 && !gil_save) find_gil_functions();
    int r = ready;
    pthread_mutex_unlock(&lock);
    return r;
}

/* a file:// URI as a plain path (percent-decoded), what pythonfmu opens */
static char *resource_path(const char *uri) {
    const char *p = uri;
    if (!strncmp(p, "file://localhost/", 17)) p += 16;
    else if (!strncmp(p, "file:///", 8)) p += 7;
    else if (!strncmp(p, "file:/", 6)) p += 5;
    char *out = malloc(strlen(p) + 1);
    if (!out) return NULL;
    size_t j = 0;
    for (size_t i = 0; p[i]; i++) {
        unsigned hi, lo;
        if (p[i] == '%' && p[i + 1] && p[i + 2] && sscanf(p + i + 1, "%1x%1x", &hi, &lo) == 2) {
            out[j++] = (char)(hi * 16 + lo);
            i += 2;
        } else {
            out[j++] = p[i];
        }
    }
    out[j] = 0;
    while (j > 1 && out[j - 1] == '/') out[--j] = 0;
    return out;
}

/* ================================================================== FMI 2.0 */
FMI2_Export const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
FMI2_Export const char *fmi2GetVersion(void) { return fmi2Version; }

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType,
                                          fmi2String fmuGUID, fmi2String fmuResourceLocation,
                                          const fmi2CallbackFunctions *functions,
                                          fmi2Boolean visible, fmi2Boolean loggingOn) {
    Inst probe = {0};
    probe.name = (char *)(instanceName ? instanceName : BIPCONS_IDENT);
    if (functions) probe.cb = *functions;
    if (!instanceName || !instanceName[0]) {
        logf_(&probe, fmi2Error, "fmi2Instantiate: the instance name is empty: refused");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        logf_(&probe, fmi2Error, "%s: fmi2Instantiate: this FMU is for co-simulation only "
              "(fmuType = %d): refused", instanceName, (int)fmuType);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, BIPCONS_GUID) != 0) {
        logf_(&probe, fmi2Error, "%s: fmi2Instantiate: GUID %s does not match this FMU's %s "
              "(a modelDescription.xml of another build?): refused", instanceName,
              fmuGUID ? fmuGUID : "(NULL)", BIPCONS_GUID);
        return NULL;
    }
    if (!fmuResourceLocation) {
        logf_(&probe, fmi2Error, "%s: fmi2Instantiate: no resource location: refused", instanceName);
        return NULL;
    }
    if (ensure_ready() != 1) {
        logf_(&probe, fmi2Fatal, "%s: fmi2Instantiate: %s", instanceName, failure);
        return NULL;
    }
    pin_thread_state();
    Inst *in = calloc(1, sizeof *in);
    char *res = resource_path(fmuResourceLocation);
    if (!in || !res || !(in->name = strdup(instanceName))) {
        free(in);
        free(res);
        logf_(&probe, fmi2Fatal, "%s: fmi2Instantiate: out of memory", instanceName);
        return NULL;
    }
    if (functions) in->cb = *functions;
    in->ours = in->cb;
    in->ours.logger = relay;
    in->ours.componentEnvironment = in;
    in->logging = loggingOn;
    in->state = S_INSTANTIATED;
    in->real = R.instantiate(instanceName, fmuType, fmuGUID, res, &in->ours, visible, fmi2True);
    free(res);
    if (!in->real) {
        logf_(in, fmi2Error, "%s: fmi2Instantiate: the Python slave could not be created (see "
              "the messages above)", instanceName);
        free(in->name);
        free(in);
        return NULL;
    }
    pthread_mutex_lock(&lock);
    int bad = live_add(in);
    pthread_mutex_unlock(&lock);
    if (bad) {
        R.freeInstance(in->real);
        free(in->name);
        free(in);
        return NULL;
    }
    return (fmi2Component)in;
}

FMI2_Export void fmi2FreeInstance(fmi2Component c) {
    if (!c) return;                               /* FMI: freeing NULL does nothing */
    Inst *in = NULL;
    pthread_mutex_lock(&lock);
    in = live_remove(c);
    if (in) push(&dead, &n_dead, &cap_dead, in);  /* a failed push only loses the message */
    pthread_mutex_unlock(&lock);
    if (!in) {
        find(c, "fmi2FreeInstance");              /* says why (freed twice, or unknown) */
        return;
    }
    R.freeInstance(in->real);
    in->real = NULL;
    in->state = S_FATAL;
}

FMI2_Export fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                           const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    Inst *in = enter(c, "fmi2SetDebugLogging", NOT_FATAL);
    if (!in) return fmi2Error;
    in->logging = loggingOn;          /* pythonfmu keeps logging on; the relay filters */
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                                           fmi2Real tolerance, fmi2Real startTime,
                                           fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Inst *in = enter(c, "fmi2SetupExperiment", ST(S_INSTANTIATED));
    if (!in) return fmi2Error;
    return after(in, R.setupExperiment(in->real, toleranceDefined, tolerance, startTime,
                                       stopTimeDefined, stopTime), S_INSTANTIATED);
}

FMI2_Export fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Inst *in = enter(c, "fmi2EnterInitializationMode", ST(S_INSTANTIATED));
    if (!in) return fmi2Error;
    return after(in, R.enterInitializationMode(in->real), S_INIT);
}

FMI2_Export fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Inst *in = enter(c, "fmi2ExitInitializationMode", ST(S_INIT));
    if (!in) return fmi2Error;
    return after(in, R.exitInitializationMode(in->real), S_STEP);
}

FMI2_Export fmi2Status fmi2Terminate(fmi2Component c) {
    Inst *in = enter(c, "fmi2Terminate", ST(S_STEP) | ST(S_STEP_FAILED));
    if (!in) return fmi2Error;
    return after(in, R.terminate(in->real), S_TERMINATED);
}

FMI2_Export fmi2Status fmi2Reset(fmi2Component c) {
    Inst *in = enter(c, "fmi2Reset", NOT_FATAL);
    if (!in) return fmi2Error;
    return after(in, R.reset(in->real), S_INSTANTIATED);
}

#define GETTER(NAME, FIELD, CTYPE, TYPE)                                                      \
    FMI2_Export fmi2Status NAME(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,  \
                                CTYPE value[]) {                                             \
        Inst *in = enter(c, #NAME, READABLE);                                                \
        if (!in || check_vrs(in, #NAME, vr, nvr, value, TYPE, 0) != fmi2OK) return fmi2Error; \
        if (!nvr) return fmi2OK;                                                             \
        return after(in, R.FIELD(in->real, vr, nvr, value), in->state);                      \
    }
#define SETTER(NAME, FIELD, CTYPE, TYPE)                                                      \
    FMI2_Export fmi2Status NAME(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,  \
                                const CTYPE value[]) {                                       \
        Inst *in = enter(c, #NAME, WRITABLE);                                                \
        if (!in || check_vrs(in, #NAME, vr, nvr, value, TYPE, 1) != fmi2OK) return fmi2Error; \
        if (!nvr) return fmi2OK;                                                             \
        return after(in, R.FIELD(in->real, vr, nvr, value), in->state);                      \
    }
GETTER(fmi2GetReal, getReal, fmi2Real, T_REAL)
GETTER(fmi2GetInteger, getInteger, fmi2Integer, T_INTEGER)
GETTER(fmi2GetBoolean, getBoolean, fmi2Boolean, T_BOOLEAN)
GETTER(fmi2GetString, getString, fmi2String, T_STRING)
SETTER(fmi2SetReal, setReal, fmi2Real, T_REAL)
SETTER(fmi2SetInteger, setInteger, fmi2Integer, T_INTEGER)
SETTER(fmi2SetBoolean, setBoolean, fmi2Boolean, T_BOOLEAN)
SETTER(fmi2SetString, setString, fmi2String, T_STRING)

FMI2_Export fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                                  fmi2Real communicationStepSize,
                                  fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Inst *in = enter(c, "fmi2DoStep", ST(S_STEP));
    if (!in) return fmi2Error;
    fmi2Status st = R.doStep(in->real, currentCommunicationPoint, communicationStepSize,
                             noSetFMUStatePriorToCurrentPoint);
    if (st == fmi2Discard) {          /* the slave refused the step: it stays at the current point */
        in->state = S_STEP_FAILED;
        return st;
    }
    return after(in, st, S_STEP);
}

FMI2_Export fmi2Status fmi2CancelStep(fmi2Component c) {
    Inst *in = enter(c, "fmi2CancelStep", NOT_FATAL);
    if (in) logf_(in, fmi2Error, "%s: fmi2CancelStep: not supported (steps are synchronous)", in->name);
    return fmi2Error;
}

#define STATUS_FN(NAME, FIELD, CTYPE)                                                         \
    FMI2_Export fmi2Status NAME(fmi2Component c, const fmi2StatusKind s, CTYPE *value) {     \
        Inst *in = enter(c, #NAME, ST(S_STEP) | ST(S_STEP_FAILED) | ST(S_TERMINATED));       \
        if (!in) return fmi2Error;                                                           \
        if (!value) {                                                                        \
            logf_(in, fmi2Error, "%s: %s: value is NULL: call refused", in->name, #NAME);    \
            return fmi2Error;                                                                \
        }                                                                                    \
        return R.FIELD(in->real, s, value);                                                  \
    }
STATUS_FN(fmi2GetStatus, getStatus, fmi2Status)
STATUS_FN(fmi2GetRealStatus, getRealStatus, fmi2Real)
STATUS_FN(fmi2GetIntegerStatus, getIntegerStatus, fmi2Integer)
STATUS_FN(fmi2GetBooleanStatus, getBooleanStatus, fmi2Boolean)
STATUS_FN(fmi2GetStringStatus, getStringStatus, fmi2String)

/* Not offered by these FMUs (canGetAndSetFMUstate, canSerializeFMUstate and
   providesDirectionalDerivative are false, canInterpolateInputs is false): refused. */
static fmi2Status unsupported(fmi2Component c, const char *fn) {
    Inst *in = enter(c, fn, NOT_FATAL);
    if (in) logf_(in, fmi2Error, "%s: %s: not supported by this FMU (see its modelDescription.xml)",
                  in->name, fn);
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s;
    return unsupported(c, "fmi2GetFMUstate");
}
FMI2_Export fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    (void)s;
    return unsupported(c, "fmi2SetFMUstate");
}
FMI2_Export fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s;
    return unsupported(c, "fmi2FreeFMUstate");
}
FMI2_Export fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)s;
    (void)n;
    return unsupported(c, "fmi2SerializedFMUstateSize");
}
FMI2_Export fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s;
    (void)b;
    (void)n;
    return unsupported(c, "fmi2SerializeFMUstate");
}
FMI2_Export fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                               fmi2FMUstate *s) {
    (void)b;
    (void)n;
    (void)s;
    return unsupported(c, "fmi2DeSerializeFMUstate");
}
FMI2_Export fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[],
                                                    size_t nu, const fmi2ValueReference z[], size_t nz,
                                                    const fmi2Real dv[], fmi2Real dz[]) {
    (void)u, (void)nu, (void)z, (void)nz, (void)dv, (void)dz;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}
FMI2_Export fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                                   size_t nvr, const fmi2Integer order[],
                                                   const fmi2Real value[]) {
    (void)vr, (void)nvr, (void)order, (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}
FMI2_Export fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                                    size_t nvr, const fmi2Integer order[],
                                                    fmi2Real value[]) {
    (void)vr, (void)nvr, (void)order, (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}
