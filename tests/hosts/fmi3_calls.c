/* FMI 3.0 calls, one per line from stdin, on one FMU, from a process with no Python in it:
   tests/test_fmi3.py drives the FMI 3.0 contract the loader guards (call order, freed handles,
   value references, array sizes, the types and functions the FMU lacks) through it.

   usage: fmi3_calls DIR IDENT TOKEN < SCRIPT

   SCRIPT lines ("#" starts a comment; I is an instance slot 0..7):
     instantiate I NAME [TOKEN [EVENTMODE]]   fmi3InstantiateCoSimulation
     me I NAME | se I NAME        fmi3InstantiateModelExchange / ScheduledExecution
     enter I T0 | exit I | terminate I | reset I | free I
     step I T H                   fmi3DoStep (prints eventHandlingNeeded terminateSimulation
                                  earlyReturn lastSuccessfulTime)
     getf I NV VR...              fmi3GetFloat64 with nValues NV (prints the values)
     setf I NV VR... = V...       fmi3SetFloat64 with nValues NV ("nan", "inf" parse)
     gets I VR | sets I VR TEXT   fmi3GetString / fmi3SetString, one value
     get I TYPE VR | set I TYPE VR   fmi3Get<TYPE> / fmi3Set<TYPE> of one value, TYPE one of
                                  Float32 Int8 UInt8 Int16 UInt16 Int32 UInt32 Int64 UInt64
                                  Boolean Binary Clock
     call I FUNCTION              one of the functions these FMUs do not offer (see below)
   For each line it prints "<line> -> <status>" (99: NULL from an instantiate); the FMU's log
   goes to stdout as "log <instance> <status> <message>". A slot keeps its handle after "free",
   so later lines use the freed handle on purpose. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"

static void logger(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    (void)category;
    printf("log %s %d %s\n", env ? (const char *)env : "?", (int)status, message ? message : "");
    fflush(stdout);
}

static void *lib;
static void *sym(const char *name) {
    void *p = dlsym(lib, name);
    if (!p) {
        fprintf(stderr, "%s: %s\n", name, dlerror());
        exit(1);
    }
    return p;
}

static char names[8][256];

static int typed(fmi3Instance c, const char *type, int set, fmi3ValueReference vr) {
    char fn[64];
    snprintf(fn, sizeof fn, "fmi3%s%s", set ? "Set" : "Get", type);
    void *f = sym(fn);
    union { double d; float f; long long i; bool b; } v;
    memset(&v, 0, sizeof v);
    const fmi3Byte bytes[1] = {0};
    fmi3Binary bin = bytes;
    size_t size = 1;
    fmi3Clock clk = fmi3False;
    if (!strcmp(type, "Binary"))
        return set ? ((fmi3SetBinaryTYPE *)f)(c, &vr, 1, &size, &bin, 1)
                   : ((fmi3GetBinaryTYPE *)f)(c, &vr, 1, &size, &bin, 1);
    if (!strcmp(type, "Clock"))
        return set ? ((fmi3SetClockTYPE *)f)(c, &vr, 1, &clk) : ((fmi3GetClockTYPE *)f)(c, &vr, 1, &clk);
    /* every other getter/setter has the shape (instance, vrs, nvr, values, nValues) */
    typedef fmi3Status anyTYPE(fmi3Instance, const fmi3ValueReference *, size_t, void *, size_t);
    return ((anyTYPE *)f)(c, &vr, 1, &v, 1);
}

static int other(fmi3Instance c, const char *fn) {
    fmi3Boolean b[6] = {0};
    fmi3Float64 d[8] = {0};
    fmi3FMUState s = NULL;
    size_t n = 0;
    fmi3ValueReference vr = 0;
    if (!strcmp(fn, "EnterEventMode")) return ((fmi3EnterEventModeTYPE *)sym("fmi3EnterEventMode"))(c);
    if (!strcmp(fn, "EnterStepMode")) return ((fmi3EnterStepModeTYPE *)sym("fmi3EnterStepMode"))(c);
    if (!strcmp(fn, "EnterConfigurationMode"))
        return ((fmi3EnterConfigurationModeTYPE *)sym("fmi3EnterConfigurationMode"))(c);
    if (!strcmp(fn, "ExitConfigurationMode"))
        return ((fmi3ExitConfigurationModeTYPE *)sym("fmi3ExitConfigurationMode"))(c);
    if (!strcmp(fn, "GetFMUState")) return ((fmi3GetFMUStateTYPE *)sym("fmi3GetFMUState"))(c, &s);
    if (!strcmp(fn, "SetFMUState")) return ((fmi3SetFMUStateTYPE *)sym("fmi3SetFMUState"))(c, s);
    if (!strcmp(fn, "SerializedFMUStateSize"))
        return ((fmi3SerializedFMUStateSizeTYPE *)sym("fmi3SerializedFMUStateSize"))(c, s, &n);
    if (!strcmp(fn, "GetDirectionalDerivative"))
        return ((fmi3GetDirectionalDerivativeTYPE *)sym("fmi3GetDirectionalDerivative"))(
            c, &vr, 1, &vr, 1, d, 1, d + 1, 1);
    if (!strcmp(fn, "UpdateDiscreteStates"))
        return ((fmi3UpdateDiscreteStatesTYPE *)sym("fmi3UpdateDiscreteStates"))(c, b, b + 1, b + 2, b + 3,
                                                                                  b + 4, d);
    if (!strcmp(fn, "SetTime")) return ((fmi3SetTimeTYPE *)sym("fmi3SetTime"))(c, 0.5);
    if (!strcmp(fn, "GetNumberOfContinuousStates"))
        return ((fmi3GetNumberOfContinuousStatesTYPE *)sym("fmi3GetNumberOfContinuousStates"))(c, &n);
    if (!strcmp(fn, "GetNumberOfVariableDependencies"))
        return ((fmi3GetNumberOfVariableDependenciesTYPE *)sym("fmi3GetNumberOfVariableDependencies"))(c, 0, &n);
    if (!strcmp(fn, "GetOutputDerivatives")) {
        fmi3Int32 order = 1;
        return ((fmi3GetOutputDerivativesTYPE *)sym("fmi3GetOutputDerivatives"))(c, &vr, 1, &order, d, 1);
    }
    if (!strcmp(fn, "ActivateModelPartition"))
        return ((fmi3ActivateModelPartitionTYPE *)sym("fmi3ActivateModelPartition"))(c, 0, 0.0);
    if (!strcmp(fn, "SetDebugLogging"))
        return ((fmi3SetDebugLoggingTYPE *)sym("fmi3SetDebugLogging"))(c, fmi3True, 0, NULL);
    return -2;
}

int main(int argc, char **argv) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s DIR IDENT TOKEN < SCRIPT\n", argv[0]);
        return 1;
    }
    char path[4096], resources[4096];
    snprintf(path, sizeof path, "%s/binaries/x86_64-linux/%s.so", argv[1], argv[2]);
    snprintf(resources, sizeof resources, "%s/resources/", argv[1]);
    lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "dlopen: %s\n", dlerror());
        return 1;
    }
    fmi3InstantiateCoSimulationTYPE *instantiate = sym("fmi3InstantiateCoSimulation");
    fmi3InstantiateModelExchangeTYPE *instantiateME = sym("fmi3InstantiateModelExchange");
    fmi3InstantiateScheduledExecutionTYPE *instantiateSE = sym("fmi3InstantiateScheduledExecution");
    fmi3FreeInstanceTYPE *freeInstance = sym("fmi3FreeInstance");
    fmi3EnterInitializationModeTYPE *enter = sym("fmi3EnterInitializationMode");
    fmi3ExitInitializationModeTYPE *exitInit = sym("fmi3ExitInitializationMode");
    fmi3TerminateTYPE *terminate = sym("fmi3Terminate");
    fmi3ResetTYPE *reset = sym("fmi3Reset");
    fmi3DoStepTYPE *doStep = sym("fmi3DoStep");
    fmi3GetFloat64TYPE *getFloat64 = sym("fmi3GetFloat64");
    fmi3SetFloat64TYPE *setFloat64 = sym("fmi3SetFloat64");
    fmi3GetStringTYPE *getString = sym("fmi3GetString");
    fmi3SetStringTYPE *setString = sym("fmi3SetString");

    fmi3Instance slots[8] = {0};
    char line[8192];
    while (fgets(line, sizeof line, stdin)) {
        line[strcspn(line, "\n")] = 0;
        if (!line[0] || line[0] == '#') continue;
        char cmd[64];
        int i, n = 0;
        if (sscanf(line, "%63s %d %n", cmd, &i, &n) < 2 || i < 0 || i > 7) {
            printf("%s -> bad line\n", line);
            continue;
        }
        const char *rest = line + n;
        fmi3Instance c = slots[i];
        int st = -1;
        char out[8192] = "";
        if (!strcmp(cmd, "instantiate") || !strcmp(cmd, "me") || !strcmp(cmd, "se")) {
            char token[256];
            int event = 0;
            snprintf(names[i], sizeof names[i], "x");
            snprintf(token, sizeof token, "%s", argv[3]);
            sscanf(rest, "%255s %255s %d", names[i], token, &event);
            if (!strcmp(cmd, "instantiate"))
                slots[i] = instantiate(names[i], token, resources, fmi3False, fmi3False, event ? fmi3True : fmi3False,
                                       fmi3False, NULL, 0, names[i], logger, NULL);
            else if (!strcmp(cmd, "me"))
                slots[i] = instantiateME(names[i], token, resources, fmi3False, fmi3False, names[i], logger);
            else
                slots[i] = instantiateSE(names[i], token, resources, fmi3False, fmi3False, names[i], logger,
                                         NULL, NULL, NULL);
            st = slots[i] ? 0 : 99;
        } else if (!strcmp(cmd, "enter")) {
            st = enter(c, fmi3False, 0.0, atof(rest), fmi3False, 0.0);
        } else if (!strcmp(cmd, "exit")) {
            st = exitInit(c);
        } else if (!strcmp(cmd, "terminate")) {
            st = terminate(c);
        } else if (!strcmp(cmd, "reset")) {
            st = reset(c);
        } else if (!strcmp(cmd, "free")) {
            freeInstance(c);
            st = 0;
        } else if (!strcmp(cmd, "step")) {
            double t = 0, h = 0, last = -1;
            fmi3Boolean ev = fmi3True, term = fmi3True, early = fmi3True;
            sscanf(rest, "%lf %lf", &t, &h);
            st = doStep(c, t, h, fmi3True, &ev, &term, &early, &last);
            snprintf(out, sizeof out, " %d %d %d %.17g", (int)ev, (int)term, (int)early, last);
        } else if (!strcmp(cmd, "getf") || !strcmp(cmd, "setf")) {
            fmi3ValueReference vr[64];
            double v[256];
            size_t k = 0, nv = 0, m = 0;
            int setting = !strcmp(cmd, "setf"), used;
            const char *p = rest;
            unsigned long x;
            if (sscanf(p, "%lu%n", &x, &used) == 1) {
                nv = x;
                p += used;
            }
            while (k < 64 && sscanf(p, "%lu%n", &x, &used) == 1) {
                vr[k++] = (fmi3ValueReference)x;
                p += used;
            }
            if (setting) {
                const char *eq = strchr(p, '=');
                p = eq ? eq + 1 : p;
                char word[64];
                while (m < 256 && sscanf(p, "%63s%n", word, &used) == 1) {
                    v[m++] = strtod(word, NULL);
                    p += used;
                }
            }
            if (nv > 256) nv = 256;            /* the buffer: a larger nValues is a lie, refused anyway */
            st = setting ? setFloat64(c, vr, k, v, nv) : getFloat64(c, vr, k, v, nv);
            if (!setting && st <= fmi3Warning)
                for (size_t j = 0; j < nv; j++) snprintf(out + strlen(out), sizeof out - strlen(out), " %.17g", v[j]);
        } else if (!strcmp(cmd, "gets")) {
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(rest, NULL, 10);
            fmi3String s = NULL;
            st = getString(c, &vr, 1, &s, 1);
            if (st <= fmi3Warning && s) snprintf(out, sizeof out, " %s", s);
        } else if (!strcmp(cmd, "sets")) {
            char *end;
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(rest, &end, 10);
            fmi3String s = end + (*end == ' ');
            st = setString(c, &vr, 1, &s, 1);
        } else if (!strcmp(cmd, "get") || !strcmp(cmd, "set")) {
            char type[32];
            unsigned long vr = 0;
            sscanf(rest, "%31s %lu", type, &vr);
            st = typed(c, type, !strcmp(cmd, "set"), (fmi3ValueReference)vr);
        } else if (!strcmp(cmd, "call")) {
            char fn[64] = "";
            sscanf(rest, "%63s", fn);
            st = other(c, fn);
        } else {
            printf("%s -> unknown command\n", line);
            continue;
        }
        printf("%s -> %d%s\n", line, st, out);
        fflush(stdout);
    }
    printf("done\n");
    return 0;
}
