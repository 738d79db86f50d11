/* A small FMI 2.0 co-simulation host with no Python in it: what a C application, a tool such as
   OMSimulator or the FMI Compliance Checker does with an FMU. tests/test_hosts.py compiles it
   with the machine's C compiler and runs it on bipcons FMUs.

   usage: fmi2_host PLAN OUT.csv

   PLAN is a text file, one item per line (written by the test from an exported archive):
     step H                          communication step [s]
     steps K                         number of steps
     fmu NAME DIR IDENT GUID         an instance: the unzipped FMU folder, its model identifier
     connect I VR J VR               output VR of instance I drives input VR of instance J
     record I VR                     a column of OUT.csv
   The host sets no parameter: every value comes from the FMU's start values. Its order is
   libcosim's plain Jacobi (and `bipcons run --no-feedthrough`): initialise (iterating the
   initial exchange), then per step set all inputs from the outputs at t, step all, read all.
   OUT.csv: "t" and the recorded columns, every step, 17 significant digits.
   Exit status: 0, or 1 with a message on stderr naming the call that failed. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"

#define MAX_FMUS 64
#define MAX_LINKS 4096
#define MAX_COLS 1024

typedef struct {
    char name[128], dir[1024], ident[256], guid[128];
    void *lib;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *freeInstance;
    fmi2SetupExperimentTYPE *setupExperiment;
    fmi2EnterInitializationModeTYPE *enterInit;
    fmi2ExitInitializationModeTYPE *exitInit;
    fmi2TerminateTYPE *terminate;
    fmi2GetRealTYPE *getReal;
    fmi2SetRealTYPE *setReal;
    fmi2DoStepTYPE *doStep;
    /* the outputs this instance drives and records, the inputs it receives */
    fmi2ValueReference out_vr[MAX_COLS], in_vr[MAX_COLS];
    double out[MAX_COLS], in[MAX_COLS];
    size_t n_out, n_in;
} Fmu;

typedef struct { int src, dst; size_t src_slot, dst_slot; } Link;

static Fmu fmus[MAX_FMUS];
static int n_fmus = 0;
static Link links[MAX_LINKS];
static int n_links = 0;
static int col_fmu[MAX_COLS];
static size_t col_slot[MAX_COLS];
static int n_cols = 0;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    (void)env;
    va_list ap;
    va_start(ap, message);
    fprintf(stderr, "[%s %d %s] ", name ? name : "?", (int)status, category ? category : "");
    vfprintf(stderr, message, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
    va_end(ap);
    exit(1);
}

static void *sym(Fmu *f, const char *name) {
    void *p = dlsym(f->lib, name);
    if (!p) die("%s: %s: %s", f->name, name, dlerror());
    return p;
}

static size_t slot(fmi2ValueReference *vrs, size_t *n, fmi2ValueReference vr) {
    for (size_t i = 0; i < *n; i++)
        if (vrs[i] == vr) return i;
    if (*n == MAX_COLS) die("too many variables");
    vrs[*n] = vr;
    return (*n)++;
}

static void check(Fmu *f, const char *what, fmi2Status st) {
    if (st > fmi2Warning) die("%s: %s returned status %d", f->name, what, (int)st);
}

static void get_all(void) {
    for (int i = 0; i < n_fmus; i++)
        if (fmus[i].n_out) check(&fmus[i], "fmi2GetReal", fmus[i].getReal(fmus[i].c, fmus[i].out_vr, fmus[i].n_out, fmus[i].out));
}

static void set_all(void) {
    for (int l = 0; l < n_links; l++)
        fmus[links[l].dst].in[links[l].dst_slot] = fmus[links[l].src].out[links[l].src_slot];
    for (int i = 0; i < n_fmus; i++)
        if (fmus[i].n_in) check(&fmus[i], "fmi2SetReal", fmus[i].setReal(fmus[i].c, fmus[i].in_vr, fmus[i].n_in, fmus[i].in));
}

static void record(FILE *out, double t) {
    fprintf(out, "%.17g", t);
    for (int j = 0; j < n_cols; j++) fprintf(out, ",%.17g", fmus[col_fmu[j]].out[col_slot[j]]);
    fputc('\n', out);
}

int main(int argc, char **argv) {
    if (argc != 3) die("usage: %s PLAN OUT.csv", argv[0]);
    FILE *plan = fopen(argv[1], "r");
    if (!plan) die("cannot open %s", argv[1]);
    double h = 0.0;
    long steps = 0;
    char line[4096];
    while (fgets(line, sizeof line, plan)) {
        int i, j;
        unsigned a, b;
        if (sscanf(line, "step %lf", &h) == 1 || sscanf(line, "steps %ld", &steps) == 1) continue;
        if (!strncmp(line, "fmu ", 4)) {
            if (n_fmus == MAX_FMUS) die("too many FMUs");
            Fmu *f = &fmus[n_fmus++];
            if (sscanf(line, "fmu %127s %1023s %255s %127s", f->name, f->dir, f->ident, f->guid) != 4)
                die("bad line: %s", line);
        } else if (sscanf(line, "connect %d %u %d %u", &i, &a, &j, &b) == 4) {
            if (n_links == MAX_LINKS || i < 0 || j < 0 || i >= n_fmus || j >= n_fmus) die("bad line: %s", line);
            links[n_links].src = i;
            links[n_links].dst = j;
            links[n_links].src_slot = slot(fmus[i].out_vr, &fmus[i].n_out, a);
            links[n_links].dst_slot = slot(fmus[j].in_vr, &fmus[j].n_in, b);
            n_links++;
        } else if (sscanf(line, "record %d %u", &i, &a) == 2) {
            if (n_cols == MAX_COLS || i < 0 || i >= n_fmus) die("bad line: %s", line);
            col_fmu[n_cols] = i;
            col_slot[n_cols++] = slot(fmus[i].out_vr, &fmus[i].n_out, a);
        }
    }
    fclose(plan);
    if (h <= 0.0 || steps <= 0 || !n_fmus) die("the plan needs step, steps and fmu lines");

    for (int i = 0; i < n_fmus; i++) {
        Fmu *f = &fmus[i];
        char path[2048], uri[1100];
        snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", f->dir, f->ident);
        f->lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
        if (!f->lib) die("%s: dlopen: %s", f->name, dlerror());
        f->instantiate = sym(f, "fmi2Instantiate");
        f->freeInstance = sym(f, "fmi2FreeInstance");
        f->setupExperiment = sym(f, "fmi2SetupExperiment");
        f->enterInit = sym(f, "fmi2EnterInitializationMode");
        f->exitInit = sym(f, "fmi2ExitInitializationMode");
        f->terminate = sym(f, "fmi2Terminate");
        f->getReal = sym(f, "fmi2GetReal");
        f->setReal = sym(f, "fmi2SetReal");
        f->doStep = sym(f, "fmi2DoStep");
        snprintf(uri, sizeof uri, "file://%s/resources", f->dir);
        f->c = f->instantiate(f->name, fmi2CoSimulation, f->guid, uri, &callbacks, fmi2False, fmi2False);
        if (!f->c) die("%s: fmi2Instantiate returned NULL", f->name);
    }
    for (int i = 0; i < n_fmus; i++) {
        check(&fmus[i], "fmi2SetupExperiment", fmus[i].setupExperiment(fmus[i].c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
        check(&fmus[i], "fmi2EnterInitializationMode", fmus[i].enterInit(fmus[i].c));
    }
    for (int pass = 0; pass <= n_fmus; pass++) {   /* the initial exchange, to a fixed point */
        get_all();
        set_all();
    }
    for (int i = 0; i < n_fmus; i++) check(&fmus[i], "fmi2ExitInitializationMode", fmus[i].exitInit(fmus[i].c));
    get_all();

    FILE *out = fopen(argv[2], "w");
    if (!out) die("cannot write %s", argv[2]);
    fprintf(out, "t");
    for (int j = 0; j < n_cols; j++) fprintf(out, ",%s:%u", fmus[col_fmu[j]].name, (unsigned)fmus[col_fmu[j]].out_vr[col_slot[j]]);
    fputc('\n', out);
    record(out, 0.0);
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    double stepping = 0.0;
    for (long k = 0; k < steps; k++) {
        double t = k * h;
        set_all();
        for (int i = 0; i < n_fmus; i++) check(&fmus[i], "fmi2DoStep", fmus[i].doStep(fmus[i].c, t, h, fmi2True));
        get_all();
        clock_gettime(CLOCK_MONOTONIC, &t1);
        stepping += (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
        record(out, (k + 1) * h);
        clock_gettime(CLOCK_MONOTONIC, &t0);
    }
    fclose(out);
    for (int i = 0; i < n_fmus; i++) {
        check(&fmus[i], "fmi2Terminate", fmus[i].terminate(fmus[i].c));
        fmus[i].freeInstance(fmus[i].c);
    }
    /* the stepping loop's wall time (the CSV writing left out), for the docs' table */
    printf("stepping_s %.6f fmu_steps %ld\n", stepping, steps * n_fmus);
    return 0;
}
