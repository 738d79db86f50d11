/* FMI 2.0 calls, one per line from stdin, on one FMU, from a process with no Python in it:
   tests/test_hosts.py drives the FMU contract (call order, freed handles, value references,
   refused steps) through it.

   usage: fmi2_calls DIR IDENT GUID < SCRIPT

   SCRIPT lines ("#" starts a comment; I is an instance slot 0..7):
     instantiate I NAME [GUID]    fmi2Instantiate (GUID defaults to the one given)
     setup I T0 | enter I | exit I | terminate I | reset I | free I
     step I T H                   fmi2DoStep
     getreal I VR... | setreal I VR VALUE... | getstring I VR | setstring I VR TEXT
     lastsuccessfultime I         fmi2GetRealStatus(fmi2LastSuccessfulTime)
   For each line it prints "<line> -> <status>" (and the values read); the FMU's log goes to
   stdout as "log <instance> <status> <message>". A slot keeps its handle after "free", so later
   lines use the freed handle on purpose. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    (void)env;
    (void)category;
    char buf[8192];
    va_list ap;
    va_start(ap, message);
    vsnprintf(buf, sizeof buf, message, ap);
    va_end(ap);
    printf("log %s %d %s\n", name ? name : "?", (int)status, buf);
    fflush(stdout);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void *lib;
static void *sym(const char *name) {
    void *p = dlsym(lib, name);
    if (!p) {
        fprintf(stderr, "%s: %s\n", name, dlerror());
        exit(1);
    }
    return p;
}

int main(int argc, char **argv) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s DIR IDENT GUID < SCRIPT\n", argv[0]);
        return 1;
    }
    char path[4096], uri[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", argv[1], argv[2]);
    snprintf(uri, sizeof uri, "file://%s/resources", argv[1]);
    lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "dlopen: %s\n", dlerror());
        return 1;
    }
    fmi2InstantiateTYPE *instantiate = sym("fmi2Instantiate");
    fmi2FreeInstanceTYPE *freeInstance = sym("fmi2FreeInstance");
    fmi2SetupExperimentTYPE *setup = sym("fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = sym("fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exitInit = sym("fmi2ExitInitializationMode");
    fmi2TerminateTYPE *terminate = sym("fmi2Terminate");
    fmi2ResetTYPE *reset = sym("fmi2Reset");
    fmi2DoStepTYPE *doStep = sym("fmi2DoStep");
    fmi2GetRealTYPE *getReal = sym("fmi2GetReal");
    fmi2SetRealTYPE *setReal = sym("fmi2SetReal");
    fmi2GetStringTYPE *getString = sym("fmi2GetString");
    fmi2SetStringTYPE *setString = sym("fmi2SetString");
    fmi2GetRealStatusTYPE *getRealStatus = sym("fmi2GetRealStatus");

    fmi2Component slots[8] = {0};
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
        fmi2Component c = slots[i];
        int st = -1;
        char out[4096] = "";
        if (!strcmp(cmd, "instantiate")) {
            char name[256] = "x", guid[256];
            snprintf(guid, sizeof guid, "%s", argv[3]);
            sscanf(rest, "%255s %255s", name, guid);
            slots[i] = instantiate(name, fmi2CoSimulation, guid, uri, &callbacks, fmi2False, fmi2False);
            st = slots[i] ? 0 : 99;          /* 99: NULL */
        } else if (!strcmp(cmd, "setup")) {
            st = setup(c, fmi2False, 0.0, atof(rest), fmi2False, 0.0);
        } else if (!strcmp(cmd, "enter")) {
            st = enter(c);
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
            double t, h;
            sscanf(rest, "%lf %lf", &t, &h);
            st = doStep(c, t, h, fmi2True);
        } else if (!strcmp(cmd, "getreal") || !strcmp(cmd, "setreal")) {
            fmi2ValueReference vr[64];
            double v[64];
            size_t k = 0;
            int setting = !strcmp(cmd, "setreal"), used;
            const char *p = rest;
            while (k < 64) {
                unsigned long x;
                if (sscanf(p, "%lu%n", &x, &used) != 1) break;
                vr[k] = (fmi2ValueReference)x;
                p += used;
                if (setting) {
                    if (sscanf(p, "%lf%n", &v[k], &used) != 1) break;
                    p += used;
                }
                k++;
            }
            st = setting ? setReal(c, vr, k, v) : getReal(c, vr, k, v);
            if (!setting && st <= fmi2Warning)
                for (size_t j = 0; j < k; j++) snprintf(out + strlen(out), sizeof out - strlen(out), " %.17g", v[j]);
        } else if (!strcmp(cmd, "getstring")) {
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(rest, NULL, 10);
            fmi2String s = NULL;
            st = getString(c, &vr, 1, &s);
            if (st <= fmi2Warning && s) snprintf(out, sizeof out, " %s", s);
        } else if (!strcmp(cmd, "setstring")) {
            char *end;
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(rest, &end, 10);
            fmi2String s = end + (*end == ' ');
            st = setString(c, &vr, 1, &s);
        } else if (!strcmp(cmd, "lastsuccessfultime")) {
            double t = -1.0;
            st = getRealStatus(c, fmi2LastSuccessfulTime, &t);
            snprintf(out, sizeof out, " %.17g", t);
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
