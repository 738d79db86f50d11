/* bipcons FMU loader, FMI 3.0: the library a host loads as binaries/x86_64-linux/<modelIdentifier>.so.

   pythonfmu3's library (shipped beside this one, renamed <modelIdentifier>.pythonfmu.so) embeds
   Python like pythonfmu's: it needs an interpreter already in the process. This loader brings
   one up exactly as the FMI 2.0 loader does (pystart.c, shared with loader.c) and guards the FMI
   3.0 co-simulation contract in front of pythonfmu3:

   * Call order. Every instance has a state (instantiated, initialization mode, step mode, step
     discarded, terminated, error, fatal); a call not allowed in it returns fmi3Error with a log
     message. Handles are checked against a registry of the live instances before anything is
     dereferenced: a freed or unknown handle is refused (a message on stderr) with fmi3Error.
   * Variables. Value references are checked against the model description (type, whether it
     may be set, and for fmi3GetFloat64/fmi3SetFloat64 that nValues is the number of array
     elements of the value references) before the call reaches Python; a non-finite value set
     is refused here (fmi3Error; the slave would refuse it too, but as fmi3Fatal).
   * What pythonfmu3 lacks. Its Float32, Int8/16, UInt8/16/32, Binary and Clock getters and
     setters throw a C++ exception through extern "C" (the host aborts); its Int32, Int64, UInt64
     and Boolean ones reach Python for variables these FMUs do not have: none of them is
     forwarded. A call with value references answers fmi3Error naming the first one (these FMUs
     have Float64 and String variables only); one with none is fmi3OK. Every other function
     these FMUs do not offer (event mode, configuration mode, clocks, FMU state, derivatives,
     dependencies, model exchange, scheduled execution) answers fmi3Error with a log line.
   * The step, past the first one. pythonfmu3's fmi3DoStep reads the slave's result through
     two hasattr and two getattr calls with fresh Python strings (345 ns a step, measured in a C
     harness; pythonfmu 0.7's fmi2DoStep reads a bool). Once the first step is taken, this
     loader calls the slave's Front._step_fast(t, h) itself (the GIL taken as pythonfmu3 takes
     it); a step that succeeded with no message queued is answered here, fmi3OK. Anything else
     (a refused step, a message, an exception) is stored in the slave, and pythonfmu3's
     fmi3DoStep is then called as before: the slave answers it with the stored outcome (nothing
     is stepped twice), so messages, fmi3Discard and fmi3Fatal are pythonfmu3's own. Without
     Python functions found in the process, or without the slave's method, every step goes
     through pythonfmu3 (bipcons.fmus.runtime.fmi3 documents the slave's side).
   * fmi3GetFloat64/fmi3SetFloat64, the same way. pythonfmu3's wrapper calls the slave's method
     by name (PyObject_CallMethod) and makes four fresh strings for its log queue at every call;
     the slave's method then maps the arrays to the core's elements. Once the call passed the
     guards here, this loader calls the core's get_real/set_real itself with the element value
     references the slave gave for that list of value references (Front._io_elements, asked once
     per list and kept here, compared with the host's list at every call): the first IO_SLOTS
     lists of up to IO_MAXVR value references a host uses from initialization mode on (the
     parameters set once in the instantiated state, each its own list, go through pythonfmu3;
     the lists a master uses at every step are then the first ones). A call that raised or
     queued a message is stored in the slave (Front._io_stash) and pythonfmu3's function is then
     called as before: the slave answers it with the stored outcome (nothing is read or set
     twice), so messages and statuses are pythonfmu3's. A list with the independent variable,
     or any other list, goes through pythonfmu3.
   * What pythonfmu3 drops. fmi3EnterInitializationMode's startTime is passed to the slave (the
     undeclared value reference BIPCONS_START_TIME_VR, bipcons.fmus.runtime.fmi3.START_TIME_VR);
     fmi3DoStep's eventHandlingNeeded and earlyReturn are written false (pythonfmu3 leaves them
     unwritten) and lastSuccessfulTime is the step's end on success, its start otherwise.

   Configuration (identifier, instantiation token, recorded Python, the variables) comes from the
   generated header; bipcons/fmus/loader/__init__.py writes it and compiles this file. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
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

#include "fmi3Functions.h"
#include "bipcons_loader_config.h"   /* generated: see the end of this comment block */

/* The generated header defines what loader.c's does, and:
     BIPCONS_START_TIME_VR
     static const unsigned char bipcons_var_kind[BIPCONS_NVARS];   type | K_SETTABLE
     static const size_t bipcons_var_size[BIPCONS_NVARS];          array elements (1: a scalar) */

extern char **environ;

#define ENV_PYTHON "BIPCONS_FMU_PYTHON"

enum { T_NONE = 0, T_FLOAT64 = 1, T_STRING = 4 };
#define K_TYPE(k) ((k) & 7)
#define K_SETTABLE 8          /* parameter or input (not the independent variable, not an output) */

enum State { S_INSTANTIATED, S_INIT, S_STEP, S_STEP_FAILED, S_TERMINATED, S_ERROR, S_FATAL };
static const char *const STATE_NAME[] = {
    "instantiated", "initialization mode", "step mode", "step discarded (fmi3DoStep returned fmi3Discard)",
    "terminated", "error", "fatal"};
#define ST(s) (1u << (s))
/* fmi3Get*: not in Instantiated (FMI 3.0: values exist from initialization mode on; the slave
   computes its outputs there); the error state keeps them readable, for diagnosis */
#define READABLE (ST(S_INIT) | ST(S_STEP) | ST(S_STEP_FAILED) | ST(S_TERMINATED) | ST(S_ERROR))
#define WRITABLE (ST(S_INSTANTIATED) | ST(S_INIT) | ST(S_STEP))
#define NOT_FATAL (READABLE | ST(S_INSTANTIATED))

#define IO_SLOTS 16           /* lists of value references kept per instance */
#define IO_MAXVR 16           /* value references in one of them, at most */
enum { PY_STEP, PY_GET, PY_SET, PY_ELEMENTS, PY_STASH, PY_QUEUE, N_PY };

typedef struct Inst {
    fmi3Instance real;                /* pythonfmu3's instance */
    enum State state;
    int logging;                      /* what the host asked for (fmi3OK messages only then) */
    char *name;
    fmi3InstanceEnvironment env;      /* the host's */
    fmi3LogMessageCallback logger;    /* the host's */
    /* what this loader calls itself (PyObject *, Front._loader_calls: the slave's _step_fast,
       the core's get_real and set_real, the slave's _io_elements and _io_stash, its log
       queue), or all NULL (every call through pythonfmu3) */
    void *py[N_PY];
    size_t n_io;                      /* lists of value references seen: io[0 .. n_io) */
    struct IoSlot {
        size_t nvr;
        fmi3ValueReference vr[IO_MAXVR];
        void *els;                    /* the core's element value references (a list), or NULL */
    } io[IO_SLOTS];
} Inst;

/* ------------------------------------------------------------------ the real library */
static struct {
    fmi3InstantiateCoSimulationTYPE *instantiate;
    fmi3FreeInstanceTYPE *freeInstance;
    fmi3EnterInitializationModeTYPE *enterInitializationMode;
    fmi3ExitInitializationModeTYPE *exitInitializationMode;
    fmi3TerminateTYPE *terminate;
    fmi3ResetTYPE *reset;
    fmi3GetFloat64TYPE *getFloat64;
    fmi3SetFloat64TYPE *setFloat64;
    fmi3GetStringTYPE *getString;
    fmi3SetStringTYPE *setString;
    fmi3DoStepTYPE *doStep;
} R;

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static int ready = 0;                  /* 1: Python and the real library are up; -1: failed */
static char failure[4 * PATH_MAX + 512]; /* why, when ready == -1 */

#include "registry.c"   /* the live instances' hash set and the freed ones: shared with loader.c */

/* ------------------------------------------------------------------ messages */
static void logf_(Inst *in, fmi3Status status, const char *fmt, ...) {
    char msg[2048];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    if (!in || !in->logger) {
        fprintf(stderr, "%s: %s\n", in && in->name ? in->name : BIPCONS_IDENT, msg);
        return;
    }
    in->logger(in->env, status, "bipcons", msg);   /* FMI 3.0 messages are plain text */
}

/* pythonfmu3's messages: fmi3Warning and worse always, fmi3OK ones when the host turned logging
   on (pythonfmu3 gets logging on and the relay filters, as for FMI 2.0) */
static void relay(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    Inst *in = (Inst *)env;
    if (!in || !in->logger || (status == fmi3OK && !in->logging)) return;
    in->logger(in->env, status, category ? category : "", message ? message : "");
}

/* ------------------------------------------------------------------ finding an instance */
static Inst *find(fmi3Instance c, const char *fn) {
    Inst *in = NULL;
    const char *freed = NULL;
    pthread_mutex_lock(&lock);
    if (cap_live) in = live[live_slot(c)];
    if (!in)
        for (size_t i = n_dead; i-- > 0;)
            if ((fmi3Instance)dead[i] == c) { freed = dead[i]->name; break; }
    pthread_mutex_unlock(&lock);
    if (!in) {
        if (freed)
            fprintf(stderr, "%s: %s: instance %s was freed by fmi3FreeInstance: call refused "
                    "(fmi3Error)\n", BIPCONS_IDENT, fn, freed);
        else
            fprintf(stderr, "%s: %s: %p is not an instance of this FMU: call refused (fmi3Error)\n",
                    BIPCONS_IDENT, fn, c);
    }
    return in;
}

#include "pystart.c"   /* Python brought up, the GIL pinned per thread: shared with loader.c */

/* ------------------------------------------------------------------ the step without pythonfmu3 */
/* Python's functions, found in the process (as pystart.c finds the GIL's); PyObject * as void * */
static struct {
    int (*ensure)(void);
    void (*release)(int);
    void *(*import)(const char *);
    void *(*getattr)(void *, const char *);
    void *(*call_method)(void *, const char *, const char *, ...);
    void *(*vectorcall)(void *, void *const *, size_t, void *);
    void *(*from_double)(double);
    double (*as_double)(void *);
    void *(*from_ulong)(unsigned long);
    long (*as_long)(void *);
    void *(*list_new)(ptrdiff_t);
    int (*list_set)(void *, ptrdiff_t, void *);
    ptrdiff_t (*list_size)(void *);
    void *(*list_get)(void *, ptrdiff_t);
    void *(*tuple_get)(void *, ptrdiff_t);
    void *none;                     /* Py_None */
    void (*incref)(void *);
    void (*decref)(void *);
    void *(*occurred)(void);
    void (*fetch)(void **, void **, void **);
    void (*normalize)(void **, void **, void **);
    void (*clear)(void);
    int found;                      /* 0: not looked up yet; 1: all there; -1: some missing */
} P;

static int python_functions(void) {
    pthread_mutex_lock(&lock);
    if (P.found) {
        int r = P.found == 1;
        pthread_mutex_unlock(&lock);
        return r;
    }
#define PYF(field, name) *(void **)&P.field = dlsym(RTLD_DEFAULT, name)
    PYF(ensure, "PyGILState_Ensure");
    PYF(release, "PyGILState_Release");
    PYF(import, "PyImport_ImportModule");
    PYF(getattr, "PyObject_GetAttrString");
    PYF(call_method, "PyObject_CallMethod");
    PYF(vectorcall, "PyObject_Vectorcall");
    PYF(from_double, "PyFloat_FromDouble");
    PYF(as_double, "PyFloat_AsDouble");
    PYF(from_ulong, "PyLong_FromUnsignedLong");
    PYF(as_long, "PyLong_AsLong");
    PYF(list_new, "PyList_New");
    PYF(list_set, "PyList_SetItem");
    PYF(list_size, "PyList_Size");
    PYF(list_get, "PyList_GetItem");
    PYF(tuple_get, "PyTuple_GetItem");
    PYF(none, "_Py_NoneStruct");
    PYF(incref, "Py_IncRef");
    PYF(decref, "Py_DecRef");
    PYF(occurred, "PyErr_Occurred");
    PYF(fetch, "PyErr_Fetch");
    PYF(normalize, "PyErr_NormalizeException");
    PYF(clear, "PyErr_Clear");
#undef PYF
    P.found = (P.ensure && P.release && P.import && P.getattr && P.call_method &&
               P.vectorcall && P.from_double && P.as_double && P.from_ulong && P.as_long &&
               P.list_new && P.list_set && P.list_size && P.list_get && P.tuple_get && P.none &&
               P.incref && P.decref && P.occurred && P.fetch && P.normalize && P.clear) ? 1 : -1;
    pthread_mutex_unlock(&lock);
    return P.found == 1;
}

/* the slave pythonfmu3 just created on this thread: its calls this loader makes itself into
   in->py (Front._loader_calls), or all NULL (then every call goes through pythonfmu3). The
   FMU's module is named after the model identifier; its Front class hands over the instance it
   made last on this thread (Front._claim). */
static void claim_fast_paths(Inst *in) {
    memset(in->py, 0, sizeof in->py);
    in->n_io = 0;
    if (!python_functions()) return;
    int g = P.ensure();
    void *calls = NULL, *front = NULL, *cls = NULL;
    void *mod = P.import(BIPCONS_IDENT);
    if (mod) cls = P.getattr(mod, "_Front");
    if (cls) front = P.call_method(cls, "_claim", NULL);
    if (front) calls = P.call_method(front, "_loader_calls", NULL);
    int ok = calls != NULL;
    for (int i = 0; ok && i < N_PY; i++)          /* borrowed from the tuple (NULL: not one) */
        ok = (in->py[i] = P.tuple_get(calls, i)) != NULL;
    if (ok) ok = P.list_size(in->py[PY_QUEUE]) >= 0;    /* the log queue is a list */
    for (int i = 0; i < N_PY; i++) {
        if (ok) P.incref(in->py[i]);
        else in->py[i] = NULL;
    }
    P.clear();
    if (calls) P.decref(calls);
    if (front) P.decref(front);
    if (cls) P.decref(cls);
    if (mod) P.decref(mod);
    P.release(g);
}

static void drop_fast_paths(Inst *in) {
    if (!in->py[PY_STEP]) return;
    int g = P.ensure();
    for (int i = 0; i < N_PY; i++) {
        P.decref(in->py[i]);
        in->py[i] = NULL;
    }
    for (size_t i = 0; i < in->n_io; i++)
        if (in->io[i].els) P.decref(in->io[i].els);
    in->n_io = 0;
    P.release(g);
}

/* 1: the step was taken and succeeded with nothing to say (fmi3OK); 0: pythonfmu3's fmi3DoStep
   must be called (the slave holds the outcome of a step it took, or it took none) */
static int fast_step(Inst *in, fmi3Float64 t, fmi3Float64 h) {
    int g = P.ensure();
    void *args[2] = {P.from_double(t), P.from_double(h)}, *r = NULL;
    if (args[0] && args[1]) r = P.vectorcall(in->py[PY_STEP], args, 2, NULL);
    long code = r ? P.as_long(r) : -1;
    if (!r || code == -1) P.clear();
    if (r) P.decref(r);
    if (args[1]) P.decref(args[1]);
    if (args[0]) P.decref(args[0]);
    P.release(g);
    return code == 0;
}

/* the core's element value references for the host's list vr[0 .. nvr) (a list, borrowed), or
   NULL: that list goes through pythonfmu3. Asked from the slave (Front._io_elements) the first
   time a list is seen; the GIL held. */
static void *io_elements(Inst *in, const fmi3ValueReference vr[], size_t nvr) {
    for (size_t i = 0; i < in->n_io; i++)
        if (in->io[i].nvr == nvr && memcmp(in->io[i].vr, vr, nvr * sizeof *vr) == 0)
            return in->io[i].els;
    if (in->n_io == IO_SLOTS || nvr > IO_MAXVR) return NULL;
    void *list = P.list_new((ptrdiff_t)nvr), *els = NULL;
    int ok = list != NULL;
    for (size_t i = 0; ok && i < nvr; i++) {
        void *v = P.from_ulong(vr[i]);
        ok = v && P.list_set(list, (ptrdiff_t)i, v) == 0;     /* steals v */
    }
    if (ok) els = P.vectorcall(in->py[PY_ELEMENTS], &list, 1, NULL);
    if (list) P.decref(list);
    if (els == P.none || (els && P.list_size(els) < 0)) {     /* None, or not a list */
        P.decref(els);
        els = NULL;
    }
    if (!els && !ok) {            /* Python failed (out of memory): not remembered, ask again */
        P.clear();
        return NULL;
    }
    P.clear();
    struct IoSlot *slot = &in->io[in->n_io++];
    slot->nvr = nvr;
    memcpy(slot->vr, vr, nvr * sizeof *vr);
    slot->els = els;
    return els;
}

/* the outcome of a get/set made here that pythonfmu3's call must report: ``value`` (a new
   reference, taken), or the exception raised (value NULL); the GIL held */
static void io_stash(Inst *in, void *value) {
    if (!value) {
        void *type = NULL, *tb = NULL;
        P.fetch(&type, &value, &tb);
        P.normalize(&type, &value, &tb);
        if (type) P.decref(type);
        if (tb) P.decref(tb);
    }
    if (value) {
        void *r = P.vectorcall(in->py[PY_STASH], &value, 1, NULL);
        if (r) P.decref(r);
        P.decref(value);
    }
    P.clear();
}

/* fmi3GetFloat64 past the guards: 1 when read here (fmi3OK: values[] written); 0 when
   pythonfmu3's fmi3GetFloat64 must be called (the slave holds the outcome of a read made here,
   or none was made) */
static int fast_get(Inst *in, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                    size_t nValues) {
    int g = P.ensure(), done = 0;
    void *els = io_elements(in, vr, nvr);
    if (els) {
        void *r = P.vectorcall(in->py[PY_GET], &els, 1, NULL);
        if (!r) {
            io_stash(in, NULL);
        } else if (P.list_size(r) != (ptrdiff_t)nValues || P.list_size(in->py[PY_QUEUE]) != 0) {
            P.clear();
            io_stash(in, r);                  /* pythonfmu3 reads the values and the messages */
        } else {
            done = 1;
            for (size_t i = 0; done && i < nValues; i++) {
                double x = P.as_double(P.list_get(r, (ptrdiff_t)i));
                if (x == -1.0 && P.occurred()) done = 0;
                values[i] = x;
            }
            if (done) P.decref(r);
            else {
                P.clear();
                io_stash(in, r);
            }
        }
    }
    P.release(g);
    return done;
}

/* fmi3SetFloat64 past the guards (the values finite): 1 when set here (fmi3OK); 0 when
   pythonfmu3's fmi3SetFloat64 must be called (as fast_get) */
static int fast_set(Inst *in, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 values[],
                    size_t nValues) {
    int g = P.ensure(), done = 0;
    void *els = io_elements(in, vr, nvr);
    void *list = els ? P.list_new((ptrdiff_t)nValues) : NULL;
    int ok = list != NULL;
    for (size_t i = 0; ok && i < nValues; i++) {
        void *x = P.from_double(values[i]);
        ok = x && P.list_set(list, (ptrdiff_t)i, x) == 0;     /* steals x */
    }
    if (ok) {
        void *args[2] = {els, list};
        void *r = P.vectorcall(in->py[PY_SET], args, 2, NULL);
        if (!r) {
            io_stash(in, NULL);
        } else {
            P.decref(r);
            if (P.list_size(in->py[PY_QUEUE]) != 0) {
                P.incref(els);                /* any value but None: "set" */
                io_stash(in, els);            /* pythonfmu3 reports the messages */
            } else {
                done = 1;
            }
        }
    }
    if (list) P.decref(list);
    if (els && !ok) P.clear();
    P.release(g);
    return done;
}

static Inst *enter(fmi3Instance c, const char *fn, unsigned allowed) {
    pin_thread_state();
    Inst *in = find(c, fn);
    if (in && !(allowed & ST(in->state))) {
        logf_(in, fmi3Error, "%s: %s is not allowed in state '%s' (FMI 3.0 co-simulation "
              "state machine): call refused", in->name, fn, STATE_NAME[in->state]);
        return NULL;
    }
    return in;
}

static fmi3Status after(Inst *in, fmi3Status st, enum State ok) {
    if (st == fmi3OK || st == fmi3Warning) in->state = ok;
    else if (st == fmi3Error) in->state = S_ERROR;
    else if (st == fmi3Fatal) in->state = S_FATAL;
    return st;
}

static const char *TYPE_NAME[] = {"(none)", "Float64", "(none)", "(none)", "String"};

/* fmi3OK if every value reference is a variable of ``type`` (settable, for a set) and the
   values number ``nValues``; else fmi3Error after a message */
static fmi3Status check_vrs(Inst *in, const char *fn, const fmi3ValueReference vr[], size_t nvr,
                            const void *values, size_t nValues, int type, int set) {
    if (nvr && (!vr || !values)) {
        logf_(in, fmi3Error, "%s: %s: a NULL array for %zu value references: call refused", in->name, fn, nvr);
        return fmi3Error;
    }
    size_t total = 0;
    for (size_t i = 0; i < nvr; i++) {
        unsigned v = vr[i];
        if (v >= BIPCONS_NVARS || K_TYPE(bipcons_var_kind[v]) != type) {
            if (v < BIPCONS_NVARS)
                logf_(in, fmi3Error, "%s: %s: value reference %u is %s, a %s variable, not %s: "
                      "call refused (nothing was %s)", in->name, fn, v, bipcons_var_name[v],
                      TYPE_NAME[K_TYPE(bipcons_var_kind[v])], TYPE_NAME[type], set ? "set" : "read");
            else
                logf_(in, fmi3Error, "%s: %s: value reference %u is not a variable of this FMU "
                      "(it has %u): call refused (nothing was %s)", in->name, fn, v,
                      (unsigned)BIPCONS_NVARS, set ? "set" : "read");
            return fmi3Error;
        }
        if (set && !(bipcons_var_kind[v] & K_SETTABLE)) {
            logf_(in, fmi3Error, "%s: %s: %s is an output or the independent variable: only "
                  "parameters and inputs can be set (nothing was set)", in->name, fn, bipcons_var_name[v]);
            return fmi3Error;
        }
        total += bipcons_var_size[v];
    }
    if (total != nValues) {
        logf_(in, fmi3Error, "%s: %s: nValues = %zu, but the %zu value references have %zu "
              "element(s): call refused (nothing was %s)", in->name, fn, nValues, nvr, total,
              set ? "set" : "read");
        return fmi3Error;
    }
    return fmi3OK;
}

static int load_real(void) {
    char path[PATH_MAX];
    void *h = open_real(path);
    if (!h) return -1;
    int miss = 0;
#define GET(field, name) R.field = (name##TYPE *)sym(h, #name, &miss)
    GET(instantiate, fmi3InstantiateCoSimulation);
    GET(freeInstance, fmi3FreeInstance);
    GET(enterInitializationMode, fmi3EnterInitializationMode);
    GET(exitInitializationMode, fmi3ExitInitializationMode);
    GET(terminate, fmi3Terminate);
    GET(reset, fmi3Reset);
    GET(getFloat64, fmi3GetFloat64);
    GET(setFloat64, fmi3SetFloat64);
    GET(getString, fmi3GetString);
    GET(setString, fmi3SetString);
    GET(doStep, fmi3DoStep);
#undef GET
    if (miss) {
        snprintf(failure, sizeof failure, "%s lacks an FMI 3.0 function", path);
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

/* ================================================================== FMI 3.0 */
FMI3_Export const char *fmi3GetVersion(void) { return fmi3Version; }

FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)earlyReturnAllowed;          /* allowed: these FMUs never return early */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate;
    Inst probe = {0};
    probe.name = (char *)(instanceName ? instanceName : BIPCONS_IDENT);
    probe.env = instanceEnvironment;
    probe.logger = logMessage;
    if (!instanceName || !instanceName[0]) {
        logf_(&probe, fmi3Error, "fmi3InstantiateCoSimulation: the instance name is empty: refused");
        return NULL;
    }
    if (!instantiationToken || strcmp(instantiationToken, BIPCONS_GUID) != 0) {
        logf_(&probe, fmi3Error, "%s: fmi3InstantiateCoSimulation: instantiationToken %s does not "
              "match this FMU's %s (a modelDescription.xml of another build?): refused", instanceName,
              instantiationToken ? instantiationToken : "(NULL)", BIPCONS_GUID);
        return NULL;
    }
    if (eventModeUsed) {
        logf_(&probe, fmi3Error, "%s: fmi3InstantiateCoSimulation: eventModeUsed = true, but this "
              "FMU has no event mode (hasEventMode is false): refused", instanceName);
        return NULL;
    }
    if (nRequiredIntermediateVariables) {
        logf_(&probe, fmi3Error, "%s: fmi3InstantiateCoSimulation: %zu required intermediate "
              "variables, but this FMU has none: refused", instanceName, nRequiredIntermediateVariables);
        return NULL;
    }
    if (!resourcePath) {
        logf_(&probe, fmi3Error, "%s: fmi3InstantiateCoSimulation: no resource path: refused", instanceName);
        return NULL;
    }
    if (ensure_ready() != 1) {
        logf_(&probe, fmi3Fatal, "%s: fmi3InstantiateCoSimulation: %s", instanceName, failure);
        return NULL;
    }
    pin_thread_state();
    Inst *in = calloc(1, sizeof *in);
    if (!in || !(in->name = strdup(instanceName))) {
        free(in);
        logf_(&probe, fmi3Fatal, "%s: fmi3InstantiateCoSimulation: out of memory", instanceName);
        return NULL;
    }
    in->env = instanceEnvironment;
    in->logger = logMessage;
    in->logging = loggingOn;
    in->state = S_INSTANTIATED;
    in->real = R.instantiate(instanceName, instantiationToken, resourcePath, visible, fmi3True,
                             fmi3False, fmi3False, NULL, 0, (fmi3InstanceEnvironment)in, relay, NULL);
    if (!in->real) {
        logf_(in, fmi3Error, "%s: fmi3InstantiateCoSimulation: the Python slave could not be "
              "created (see the messages above)", instanceName);
        free(in->name);
        free(in);
        return NULL;
    }
    claim_fast_paths(in);
    pthread_mutex_lock(&lock);
    int bad = live_add(in);
    pthread_mutex_unlock(&lock);
    if (bad) {
        drop_fast_paths(in);
        R.freeInstance(in->real);
        free(in->name);
        free(in);
        return NULL;
    }
    return (fmi3Instance)in;
}

static fmi3Instance refuse_instantiate(fmi3String name, fmi3InstanceEnvironment env,
                                       fmi3LogMessageCallback logger, const char *fn, const char *what) {
    Inst probe = {0};
    probe.name = (char *)(name ? name : BIPCONS_IDENT);
    probe.env = env;
    probe.logger = logger;
    logf_(&probe, fmi3Error, "%s: %s: this FMU is for co-simulation only (no %s in its "
          "modelDescription.xml): refused", probe.name, fn, what);
    return NULL;
}

FMI3_Export fmi3Instance fmi3InstantiateModelExchange(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage) {
    (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn;
    return refuse_instantiate(instanceName, instanceEnvironment, logMessage,
                              "fmi3InstantiateModelExchange", "ModelExchange");
}

FMI3_Export fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn;
    (void)clockUpdate, (void)lockPreemption, (void)unlockPreemption;
    return refuse_instantiate(instanceName, instanceEnvironment, logMessage,
                              "fmi3InstantiateScheduledExecution", "ScheduledExecution");
}

FMI3_Export void fmi3FreeInstance(fmi3Instance c) {
    if (!c) return;                               /* freeing NULL does nothing */
    Inst *in = NULL;
    pthread_mutex_lock(&lock);
    in = live_remove(c);
    if (in) push(&dead, &n_dead, &cap_dead, in);  /* a failed push only loses the message */
    pthread_mutex_unlock(&lock);
    if (!in) {
        find(c, "fmi3FreeInstance");              /* says why (freed twice, or unknown) */
        return;
    }
    pin_thread_state();
    drop_fast_paths(in);
    R.freeInstance(in->real);
    in->real = NULL;
    in->state = S_FATAL;
}

FMI3_Export fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t nCategories,
                                           const fmi3String categories[]) {
    (void)nCategories;
    (void)categories;
    Inst *in = enter(c, "fmi3SetDebugLogging", NOT_FATAL);
    if (!in) return fmi3Error;
    in->logging = loggingOn;
    return fmi3OK;
}

FMI3_Export fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined,
                                                   fmi3Float64 tolerance, fmi3Float64 startTime,
                                                   fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Inst *in = enter(c, "fmi3EnterInitializationMode", ST(S_INSTANTIATED));
    if (!in) return fmi3Error;
    fmi3ValueReference t0 = BIPCONS_START_TIME_VR;        /* pythonfmu3 drops startTime */
    fmi3Status st = R.setFloat64(in->real, &t0, 1, &startTime, 1);
    if (st > fmi3Warning) return after(in, st, S_INSTANTIATED);
    return after(in, R.enterInitializationMode(in->real, toleranceDefined, tolerance, startTime,
                                               stopTimeDefined, stopTime), S_INIT);
}

FMI3_Export fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    Inst *in = enter(c, "fmi3ExitInitializationMode", ST(S_INIT));
    if (!in) return fmi3Error;
    return after(in, R.exitInitializationMode(in->real), S_STEP);
}

FMI3_Export fmi3Status fmi3Terminate(fmi3Instance c) {
    Inst *in = enter(c, "fmi3Terminate", ST(S_STEP) | ST(S_STEP_FAILED));
    if (!in) return fmi3Error;
    return after(in, R.terminate(in->real), S_TERMINATED);
}

FMI3_Export fmi3Status fmi3Reset(fmi3Instance c) {
    Inst *in = enter(c, "fmi3Reset", NOT_FATAL);
    if (!in) return fmi3Error;
    drop_fast_paths(in);                           /* pythonfmu3 makes a new slave */
    fmi3Status st = R.reset(in->real);
    claim_fast_paths(in);
    return after(in, st, S_INSTANTIATED);
}

FMI3_Export fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                      fmi3Float64 values[], size_t nValues) {
    Inst *in = enter(c, "fmi3GetFloat64", READABLE);
    if (!in || check_vrs(in, "fmi3GetFloat64", vr, nvr, values, nValues, T_FLOAT64, 0) != fmi3OK)
        return fmi3Error;
    if (!nvr || (in->py[PY_GET] && in->state != S_INSTANTIATED && fast_get(in, vr, nvr, values, nValues)))
        return fmi3OK;
    return after(in, R.getFloat64(in->real, vr, nvr, values, nValues), in->state);
}

FMI3_Export fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                      const fmi3Float64 values[], size_t nValues) {
    Inst *in = enter(c, "fmi3SetFloat64", WRITABLE);
    if (!in || check_vrs(in, "fmi3SetFloat64", vr, nvr, values, nValues, T_FLOAT64, 1) != fmi3OK)
        return fmi3Error;
    if (!nvr) return fmi3OK;
    /* a non-finite value: refused here with fmi3Error (the slave would refuse it too, but
       pythonfmu3 turns every exception into fmi3Fatal) */
    for (size_t i = 0, j = 0; i < nvr; j += bipcons_var_size[vr[i]], i++)
        for (size_t e = 0; e < bipcons_var_size[vr[i]]; e++)
            if (!isfinite(values[j + e])) {
                logf_(in, fmi3Error, "%s: fmi3SetFloat64: element %zu of %s = %g is not finite "
                      "(nothing was set)", in->name, e + 1, bipcons_var_name[vr[i]], values[j + e]);
                return fmi3Error;
            }
    if (in->py[PY_SET] && in->state != S_INSTANTIATED && fast_set(in, vr, nvr, values, nValues)) return fmi3OK;
    return after(in, R.setFloat64(in->real, vr, nvr, values, nValues), in->state);
}

FMI3_Export fmi3Status fmi3GetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                     fmi3String values[], size_t nValues) {
    Inst *in = enter(c, "fmi3GetString", READABLE);
    if (!in || check_vrs(in, "fmi3GetString", vr, nvr, values, nValues, T_STRING, 0) != fmi3OK)
        return fmi3Error;
    if (!nvr) return fmi3OK;
    return after(in, R.getString(in->real, vr, nvr, values, nValues), in->state);
}

FMI3_Export fmi3Status fmi3SetString(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                     const fmi3String values[], size_t nValues) {
    Inst *in = enter(c, "fmi3SetString", WRITABLE);
    if (!in || check_vrs(in, "fmi3SetString", vr, nvr, values, nValues, T_STRING, 1) != fmi3OK)
        return fmi3Error;
    for (size_t i = 0; i < nvr; i++)
        if (!values[i]) {
            logf_(in, fmi3Error, "%s: fmi3SetString: value %zu is NULL: call refused (nothing was "
                  "set)", in->name, i);
            return fmi3Error;
        }
    if (!nvr) return fmi3OK;
    return after(in, R.setString(in->real, vr, nvr, values, nValues), in->state);
}

FMI3_Export fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint,
                                  fmi3Float64 communicationStepSize,
                                  fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                  fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                                  fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Inst *in = enter(c, "fmi3DoStep", ST(S_STEP));
    if (!in) return fmi3Error;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        logf_(in, fmi3Error, "%s: fmi3DoStep: a NULL result pointer (eventHandlingNeeded, "
              "terminateSimulation, earlyReturn, lastSuccessfulTime): call refused", in->name);
        return fmi3Error;
    }
    fmi3Boolean event = fmi3False, stop = fmi3False, early = fmi3False;
    fmi3Float64 last = currentCommunicationPoint;
    fmi3Status st = fmi3OK;
    if (!in->py[PY_STEP] || !fast_step(in, currentCommunicationPoint, communicationStepSize))
        st = R.doStep(in->real, currentCommunicationPoint, communicationStepSize,
                      noSetFMUStatePriorToCurrentPoint, &event, &stop, &early, &last);
    *eventHandlingNeeded = fmi3False;             /* no event mode */
    *earlyReturn = fmi3False;                     /* never early */
    *terminateSimulation = stop ? fmi3True : fmi3False;
    *lastSuccessfulTime = st == fmi3OK || st == fmi3Warning
                          ? currentCommunicationPoint + communicationStepSize : currentCommunicationPoint;
    if (st == fmi3Discard) {          /* the slave refused the step: it stays at the current point */
        in->state = S_STEP_FAILED;
        return st;
    }
    return after(in, st, S_STEP);
}

/* ------------------------------------------------------------------ types these FMUs lack */
/* pythonfmu3 would throw through extern "C" (Float32, Int8/16, UInt8/16/32, Binary, Clock) or
   reach Python for a variable that is not there (Int32, Int64, UInt64, Boolean): answered here */
static fmi3Status no_such_type(fmi3Instance c, const char *fn, const char *type,
                               const fmi3ValueReference vr[], size_t nvr, int set) {
    Inst *in = enter(c, fn, set ? WRITABLE : READABLE);
    if (!in) return fmi3Error;
    if (!nvr) return fmi3OK;
    if (!vr) {
        logf_(in, fmi3Error, "%s: %s: a NULL array for %zu value references: call refused", in->name, fn, nvr);
        return fmi3Error;
    }
    unsigned v = vr[0];
    if (v < BIPCONS_NVARS)
        logf_(in, fmi3Error, "%s: %s: value reference %u is %s, a %s variable, not %s (this FMU "
              "has no %s variable): call refused", in->name, fn, v, bipcons_var_name[v],
              TYPE_NAME[K_TYPE(bipcons_var_kind[v])], type, type);
    else
        logf_(in, fmi3Error, "%s: %s: value reference %u is not a variable of this FMU (it has "
              "%u; none is %s): call refused", in->name, fn, v, (unsigned)BIPCONS_NVARS, type);
    return fmi3Error;
}

#define NO_GETTER(T, CTYPE)                                                                   \
    FMI3_Export fmi3Status fmi3Get##T(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, \
                                      CTYPE values[], size_t nValues) {                       \
        (void)values, (void)nValues;                                                          \
        return no_such_type(c, "fmi3Get" #T, #T, vr, nvr, 0);                                  \
    }
#define NO_SETTER(T, CTYPE)                                                                   \
    FMI3_Export fmi3Status fmi3Set##T(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, \
                                      const CTYPE values[], size_t nValues) {                 \
        (void)values, (void)nValues;                                                          \
        return no_such_type(c, "fmi3Set" #T, #T, vr, nvr, 1);                                  \
    }
#define NO_TYPE(T, CTYPE) NO_GETTER(T, CTYPE) NO_SETTER(T, CTYPE)
NO_TYPE(Float32, fmi3Float32)
NO_TYPE(Int8, fmi3Int8)
NO_TYPE(UInt8, fmi3UInt8)
NO_TYPE(Int16, fmi3Int16)
NO_TYPE(UInt16, fmi3UInt16)
NO_TYPE(Int32, fmi3Int32)
NO_TYPE(UInt32, fmi3UInt32)
NO_TYPE(Int64, fmi3Int64)
NO_TYPE(UInt64, fmi3UInt64)
NO_TYPE(Boolean, fmi3Boolean)

FMI3_Export fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                     size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes, (void)values, (void)nValues;
    return no_such_type(c, "fmi3GetBinary", "Binary", vr, nvr, 0);
}
FMI3_Export fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                     const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes, (void)values, (void)nValues;
    return no_such_type(c, "fmi3SetBinary", "Binary", vr, nvr, 1);
}
FMI3_Export fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                    fmi3Clock values[]) {
    (void)values;
    return no_such_type(c, "fmi3GetClock", "Clock", vr, nvr, 0);
}
FMI3_Export fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                    const fmi3Clock values[]) {
    (void)values;
    return no_such_type(c, "fmi3SetClock", "Clock", vr, nvr, 1);
}

/* ------------------------------------------------------------------ functions not offered */
static fmi3Status unsupported(fmi3Instance c, const char *fn, const char *why) {
    Inst *in = enter(c, fn, NOT_FATAL);
    if (in) logf_(in, fmi3Error, "%s: %s: not supported by this FMU (%s): call refused", in->name, fn, why);
    return fmi3Error;
}

#define NO_EVENTS "no event mode, no clocks"
#define NO_ME "co-simulation only"

FMI3_Export fmi3Status fmi3EnterEventMode(fmi3Instance c) {
    return unsupported(c, "fmi3EnterEventMode", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3EnterStepMode(fmi3Instance c) {
    return unsupported(c, "fmi3EnterStepMode", "no event mode: fmi3ExitInitializationMode enters step mode");
}
FMI3_Export fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) {
    return unsupported(c, "fmi3EnterConfigurationMode", "no structural parameters");
}
FMI3_Export fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) {
    return unsupported(c, "fmi3ExitConfigurationMode", "no structural parameters");
}
FMI3_Export fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference valueReference,
                                                           size_t *nDependencies) {
    (void)valueReference, (void)nDependencies;
    return unsupported(c, "fmi3GetNumberOfVariableDependencies", "the dependencies are in modelDescription.xml");
}
FMI3_Export fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent,
                                                   size_t elementIndicesOfDependent[],
                                                   fmi3ValueReference independents[],
                                                   size_t elementIndicesOfIndependents[],
                                                   fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent, (void)elementIndicesOfDependent, (void)independents;
    (void)elementIndicesOfIndependents, (void)dependencyKinds, (void)nDependencies;
    return unsupported(c, "fmi3GetVariableDependencies", "the dependencies are in modelDescription.xml");
}
#define NO_STATE "canGetAndSetFMUState and canSerializeFMUState are false"
FMI3_Export fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *s) {
    (void)s;
    return unsupported(c, "fmi3GetFMUState", NO_STATE);
}
FMI3_Export fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState s) {
    (void)s;
    return unsupported(c, "fmi3SetFMUState", NO_STATE);
}
FMI3_Export fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *s) {
    (void)s;
    return unsupported(c, "fmi3FreeFMUState", NO_STATE);
}
FMI3_Export fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState s, size_t *size) {
    (void)s, (void)size;
    return unsupported(c, "fmi3SerializedFMUStateSize", NO_STATE);
}
FMI3_Export fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState s, fmi3Byte b[], size_t size) {
    (void)s, (void)b, (void)size;
    return unsupported(c, "fmi3SerializeFMUState", NO_STATE);
}
FMI3_Export fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte b[], size_t size,
                                               fmi3FMUState *s) {
    (void)b, (void)size, (void)s;
    return unsupported(c, "fmi3DeserializeFMUState", NO_STATE);
}
#define DERIVATIVE_ARGS                                                                        \
    fmi3Instance c, const fmi3ValueReference unknowns[], size_t nUnknowns,                     \
    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, \
    fmi3Float64 sensitivity[], size_t nSensitivity
FMI3_Export fmi3Status fmi3GetDirectionalDerivative(DERIVATIVE_ARGS) {
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed;
    (void)sensitivity, (void)nSensitivity;
    return unsupported(c, "fmi3GetDirectionalDerivative", "providesDirectionalDerivatives is false");
}
FMI3_Export fmi3Status fmi3GetAdjointDerivative(DERIVATIVE_ARGS) {
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed;
    (void)sensitivity, (void)nSensitivity;
    return unsupported(c, "fmi3GetAdjointDerivative", "providesAdjointDerivatives is false");
}
FMI3_Export fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                                const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)vr, (void)nvr, (void)orders, (void)values, (void)nValues;
    return unsupported(c, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder is 0");
}
FMI3_Export fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                              fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr, (void)nvr, (void)intervals, (void)qualifiers;
    return unsupported(c, "fmi3GetIntervalDecimal", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                               fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                               fmi3IntervalQualifier qualifiers[]) {
    (void)vr, (void)nvr, (void)counters, (void)resolutions, (void)qualifiers;
    return unsupported(c, "fmi3GetIntervalFraction", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                           fmi3Float64 shifts[]) {
    (void)vr, (void)nvr, (void)shifts;
    return unsupported(c, "fmi3GetShiftDecimal", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                            fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr, (void)nvr, (void)counters, (void)resolutions;
    return unsupported(c, "fmi3GetShiftFraction", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                              const fmi3Float64 intervals[]) {
    (void)vr, (void)nvr, (void)intervals;
    return unsupported(c, "fmi3SetIntervalDecimal", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                               const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr, (void)nvr, (void)counters, (void)resolutions;
    return unsupported(c, "fmi3SetIntervalFraction", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                           const fmi3Float64 shifts[]) {
    (void)vr, (void)nvr, (void)shifts;
    return unsupported(c, "fmi3SetShiftDecimal", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                            const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr, (void)nvr, (void)counters, (void)resolutions;
    return unsupported(c, "fmi3SetShiftFraction", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) {
    return unsupported(c, "fmi3EvaluateDiscreteStates", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *discreteStatesNeedUpdate,
                                                fmi3Boolean *terminateSimulation,
                                                fmi3Boolean *nominalsOfContinuousStatesChanged,
                                                fmi3Boolean *valuesOfContinuousStatesChanged,
                                                fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate, (void)terminateSimulation, (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged, (void)nextEventTimeDefined, (void)nextEventTime;
    return unsupported(c, "fmi3UpdateDiscreteStates", NO_EVENTS);
}
FMI3_Export fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) {
    return unsupported(c, "fmi3EnterContinuousTimeMode", NO_ME);
}
FMI3_Export fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                                   fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint, (void)enterEventMode, (void)terminateSimulation;
    return unsupported(c, "fmi3CompletedIntegratorStep", NO_ME);
}
FMI3_Export fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 time) {
    (void)time;
    return unsupported(c, "fmi3SetTime", NO_ME);
}
FMI3_Export fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t n) {
    (void)x, (void)n;
    return unsupported(c, "fmi3SetContinuousStates", NO_ME);
}
FMI3_Export fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 d[], size_t n) {
    (void)d, (void)n;
    return unsupported(c, "fmi3GetContinuousStateDerivatives", NO_ME);
}
FMI3_Export fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 e[], size_t n) {
    (void)e, (void)n;
    return unsupported(c, "fmi3GetEventIndicators", NO_ME);
}
FMI3_Export fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x, (void)n;
    return unsupported(c, "fmi3GetContinuousStates", NO_ME);
}
FMI3_Export fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x, (void)n;
    return unsupported(c, "fmi3GetNominalsOfContinuousStates", NO_ME);
}
FMI3_Export fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *n) {
    (void)n;
    return unsupported(c, "fmi3GetNumberOfEventIndicators", NO_ME);
}
FMI3_Export fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *n) {
    (void)n;
    return unsupported(c, "fmi3GetNumberOfContinuousStates", NO_ME);
}
FMI3_Export fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clockReference,
                                                  fmi3Float64 activationTime) {
    (void)clockReference, (void)activationTime;
    return unsupported(c, "fmi3ActivateModelPartition", "co-simulation only");
}
