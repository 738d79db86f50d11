/* A small FMI 3.0 co-simulation host with no Python in it, the FMI 3.0 twin of fmi2_host.c:
   it runs a network of FMI 3.0 FMUs whose variables are arrays (bipcons export --fmi 3).
   bipcons.toolchains.run_c_host3 writes its plan from an exported archive.

   usage: fmi3_host PLAN OUT.csv

   PLAN, one item per line:
     step H | steps K
     fmu NAME DIR IDENT TOKEN          an instance: the unzipped FMU folder, its identifier
     out I VR SIZE                     an output array of instance I (read whole after a step)
     in I VR SIZE V1 .. VSIZE          an input array (set whole; its start values)
     connect I VR EL J VR EL           element EL (0-based) of output VR of I drives element EL of input VR of J
     record I VR EL                    a column of OUT.csv
   No parameter is set (the FMUs' start values). The order is libcosim's plain Jacobi, as
   fmi2_host.c: initialise (iterating the initial exchange), then per step set every input from
   the outputs at t, step all, read all. OUT.csv: "t" and the recorded columns, 17 digits.
   Exit status: 0, or 1 with a message on stderr naming the call that failed. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi3Functions.h"

#define MAX_FMUS 64
#define MAX_ARRAYS 64
#define MAX_VALUES 1024
#define MAX_LINKS 4096
#define MAX_COLS 1024

typedef struct {
    fmi3ValueReference vr[MAX_ARRAYS];
    size_t size[MAX_ARRAYS], offset[MAX_ARRAYS], n, total;
    double v[MAX_VALUES];
} Arrays;

typedef struct {
    char name[128], dir[1024], ident[256], token[128];
    void *lib;
    fmi3Instance c;
    fmi3InstantiateCoSimulationTYPE *instantiate;
    fmi3FreeInstanceTYPE *freeInstance;
    fmi3EnterInitializationModeTYPE *enterInit;
    fmi3ExitInitializationModeTYPE *exitInit;
    fmi3TerminateTYPE *terminate;
    fmi3GetFloat64TYPE *getFloat64;
    fmi3SetFloat64TYPE *setFloat64;
    fmi3DoStepTYPE *doStep;
    Arrays out, in;
} Fmu;

typedef struct { int src, dst; size_t src_at, dst_at; } Link;

static Fmu fmus[MAX_FMUS];
static int n_fmus = 0;
static Link links[MAX_LINKS];
static int n_links = 0;
static int col_fmu[MAX_COLS];
static size_t col_at[MAX_COLS];
static int n_cols = 0;

static void logger(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    fprintf(stderr, "[%s %d %s] %s\n", env ? (const char *)env : "?", (int)status, category ? category : "",
            message ? message : "");
}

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

static void add_array(Arrays *a, fmi3ValueReference vr, size_t size) {
    if (a->n == MAX_ARRAYS || a->total + size > MAX_VALUES) die("too many variables");
    a->vr[a->n] = vr;
    a->size[a->n] = size;
    a->offset[a->n] = a->total;
    a->n++;
    a->total += size;
}

/* the position of element ``el`` of array ``vr`` in the buffer */
static size_t at(Arrays *a, fmi3ValueReference vr, size_t el, const char *line) {
    for (size_t i = 0; i < a->n; i++)
        if (a->vr[i] == vr) {
            if (el >= a->size[i]) die("element %zu out of range: %s", el, line);
            return a->offset[i] + el;
        }
    die("value reference %u not declared: %s", (unsigned)vr, line);
    return 0;
}

static void check(Fmu *f, const char *what, fmi3Status st) {
    if (st > fmi3Warning) die("%s: %s returned status %d", f->name, what, (int)st);
}

static void get_all(void) {
    for (int i = 0; i < n_fmus; i++)
        if (fmus[i].out.n)
            check(&fmus[i], "fmi3GetFloat64", fmus[i].getFloat64(fmus[i].c, fmus[i].out.vr, fmus[i].out.n,
                                                                  fmus[i].out.v, fmus[i].out.total));
}

static void set_all(void) {
    for (int l = 0; l < n_links; l++)
        fmus[links[l].dst].in.v[links[l].dst_at] = fmus[links[l].src].out.v[links[l].src_at];
    for (int i = 0; i < n_fmus; i++)
        if (fmus[i].in.n)
            check(&fmus[i], "fmi3SetFloat64", fmus[i].setFloat64(fmus[i].c, fmus[i].in.vr, fmus[i].in.n,
                                                                  fmus[i].in.v, fmus[i].in.total));
}

static void record(FILE *out, double t) {
    fprintf(out, "%.17g", t);
    for (int j = 0; j < n_cols; j++) fprintf(out, ",%.17g", fmus[col_fmu[j]].out.v[col_at[j]]);
    fputc('\n', out);
}

int main(int argc, char **argv) {
    if (argc != 3) die("usage: %s PLAN OUT.csv", argv[0]);
    FILE *plan = fopen(argv[1], "r");
    if (!plan) die("cannot open %s", argv[1]);
    double h = 0.0;
    long steps = 0;
    static char line[65536];
    while (fgets(line, sizeof line, plan)) {
        int i, j, used;
        unsigned a, b;
        size_t e1, e2, size;
        if (sscanf(line, "step %lf", &h) == 1 || sscanf(line, "steps %ld", &steps) == 1) continue;
        if (!strncmp(line, "fmu ", 4)) {
            if (n_fmus == MAX_FMUS) die("too many FMUs");
            Fmu *f = &fmus[n_fmus++];
            if (sscanf(line, "fmu %127s %1023s %255s %127s", f->name, f->dir, f->ident, f->token) != 4)
                die("bad line: %s", line);
        } else if (sscanf(line, "out %d %u %zu", &i, &a, &size) == 3) {
            if (i < 0 || i >= n_fmus) die("bad line: %s", line);
            add_array(&fmus[i].out, a, size);
        } else if (sscanf(line, "in %d %u %zu%n", &i, &a, &size, &used) == 3) {
            if (i < 0 || i >= n_fmus) die("bad line: %s", line);
            Arrays *in = &fmus[i].in;
            add_array(in, a, size);
            const char *p = line + used;
            for (size_t k = 0; k < size; k++) {
                int n = 0;
                if (sscanf(p, "%lf%n", &in->v[in->offset[in->n - 1] + k], &n) != 1) die("bad line: %s", line);
                p += n;
            }
        } else if (sscanf(line, "connect %d %u %zu %d %u %zu", &i, &a, &e1, &j, &b, &e2) == 6) {
            if (n_links == MAX_LINKS || i < 0 || j < 0 || i >= n_fmus || j >= n_fmus) die("bad line: %s", line);
            links[n_links].src = i;
            links[n_links].dst = j;
            links[n_links].src_at = at(&fmus[i].out, a, e1, line);
            links[n_links].dst_at = at(&fmus[j].in, b, e2, line);
            n_links++;
        } else if (sscanf(line, "record %d %u %zu", &i, &a, &e1) == 3) {
            if (n_cols == MAX_COLS || i < 0 || i >= n_fmus) die("bad line: %s", line);
            col_fmu[n_cols] = i;
            col_at[n_cols++] = at(&fmus[i].out, a, e1, line);
        }
    }
    fclose(plan);
    if (h <= 0.0 || steps <= 0 || !n_fmus) die("the plan needs step, steps and fmu lines");

    for (int i = 0; i < n_fmus; i++) {
        Fmu *f = &fmus[i];
        char path[2048], resources[1100];
        snprintf(path, sizeof path, "%s/binaries/x86_64-linux/%s.so", f->dir, f->ident);
        f->lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
        if (!f->lib) die("%s: dlopen: %s", f->name, dlerror());
        f->instantiate = sym(f, "fmi3InstantiateCoSimulation");
        f->freeInstance = sym(f, "fmi3FreeInstance");
        f->enterInit = sym(f, "fmi3EnterInitializationMode");
        f->exitInit = sym(f, "fmi3ExitInitializationMode");
        f->terminate = sym(f, "fmi3Terminate");
        f->getFloat64 = sym(f, "fmi3GetFloat64");
        f->setFloat64 = sym(f, "fmi3SetFloat64");
        f->doStep = sym(f, "fmi3DoStep");
        snprintf(resources, sizeof resources, "%s/resources/", f->dir);
        f->c = f->instantiate(f->name, f->token, resources, fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                              f->name, logger, NULL);
        if (!f->c) die("%s: fmi3InstantiateCoSimulation returned NULL", f->name);
    }
    for (int i = 0; i < n_fmus; i++)
        check(&fmus[i], "fmi3EnterInitializationMode",
              fmus[i].enterInit(fmus[i].c, fmi3False, 0.0, 0.0, fmi3False, 0.0));
    for (int pass = 0; pass <= n_fmus; pass++) {   /* the initial exchange, to a fixed point */
        get_all();
        set_all();
    }
    for (int i = 0; i < n_fmus; i++) check(&fmus[i], "fmi3ExitInitializationMode", fmus[i].exitInit(fmus[i].c));
    get_all();

    FILE *out = fopen(argv[2], "w");
    if (!out) die("cannot write %s", argv[2]);
    fprintf(out, "t");
    for (int j = 0; j < n_cols; j++) fprintf(out, ",c%d", j);
    fputc('\n', out);
    record(out, 0.0);
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    double stepping = 0.0;
    fmi3Boolean event, stop, early;
    fmi3Float64 last;
    for (long k = 0; k < steps; k++) {
        double t = k * h;
        set_all();
        for (int i = 0; i < n_fmus; i++)
            check(&fmus[i], "fmi3DoStep", fmus[i].doStep(fmus[i].c, t, h, fmi3True, &event, &stop, &early, &last));
        get_all();
        clock_gettime(CLOCK_MONOTONIC, &t1);
        stepping += (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
        record(out, (k + 1) * h);
        clock_gettime(CLOCK_MONOTONIC, &t0);
    }
    fclose(out);
    for (int i = 0; i < n_fmus; i++) {
        check(&fmus[i], "fmi3Terminate", fmus[i].terminate(fmus[i].c));
        fmus[i].freeInstance(fmus[i].c);
    }
    printf("stepping_s %.6f fmu_steps %ld\n", stepping, steps * n_fmus);
    return 0;
}
