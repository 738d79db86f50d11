/* libcosim's C library (libcosimc.so, shipped in the libcosimpy wheel) called from C, with no
   Python in the process: what libcosim's own `cosim` program does. tests/test_hosts.py compiles
   it against the wheel's library and runs it on an exported archive.

   usage: cosim_host SSP_DIR STEPS STEP_NS OUT.csv COMPONENT:VARIABLE...

   Loads the unzipped archive (cosim_ssp_fixed_step_execution_create), steps it STEPS times one
   step at a time and writes, after every step, the given variables (a last-value observer) to
   OUT.csv: "step" then the columns, 17 significant digits. libcosim initialises on its first step,
   so the first row is step 1. The declarations are those of libcosimc's cosim.h. */

#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define NAME_MAX_SIZE 1024

typedef struct cosim_execution_s cosim_execution;
typedef struct cosim_observer_s cosim_observer;
typedef struct { char name[NAME_MAX_SIZE]; int index; } cosim_slave_info;
typedef struct {
    char name[NAME_MAX_SIZE];
    uint32_t reference;
    int type, causality, variability;
} cosim_variable_description;

cosim_execution *cosim_ssp_fixed_step_execution_create(const char *sspDir, bool startTimeDefined,
                                                       int64_t startTime, int64_t stepSize);
int cosim_execution_destroy(cosim_execution *execution);
int cosim_execution_step(cosim_execution *execution, int64_t numSteps);
int cosim_execution_get_num_slaves(cosim_execution *execution);
int cosim_execution_get_slave_infos(cosim_execution *execution, cosim_slave_info infos[], size_t num);
int cosim_slave_get_num_variables(cosim_execution *execution, int slave);
int cosim_slave_get_variables(cosim_execution *execution, int slave, cosim_variable_description v[], size_t n);
cosim_observer *cosim_last_value_observer_create(void);
int cosim_execution_add_observer(cosim_execution *execution, cosim_observer *observer);
int cosim_observer_slave_get_real(cosim_observer *observer, int slave, const uint32_t vr[], size_t nv,
                                  double values[]);
int cosim_observer_destroy(cosim_observer *observer);
void cosim_log_set_output_level(int level);
const char *cosim_last_error_message(void);

static void die(const char *what) {
    fprintf(stderr, "%s: %s\n", what, cosim_last_error_message());
    exit(1);
}

int main(int argc, char **argv) {
    if (argc < 6) {
        fprintf(stderr, "usage: %s SSP_DIR STEPS STEP_NS OUT.csv COMPONENT:VARIABLE...\n", argv[0]);
        return 1;
    }
    long steps = atol(argv[2]);
    int64_t step_ns = atoll(argv[3]);
    int ncols = argc - 5;
    cosim_log_set_output_level(4);                     /* errors only */
    cosim_execution *ex = cosim_ssp_fixed_step_execution_create(argv[1], true, 0, step_ns);
    if (!ex) die("cosim_ssp_fixed_step_execution_create");
    cosim_observer *obs = cosim_last_value_observer_create();
    if (!obs || cosim_execution_add_observer(ex, obs) != 0) die("observer");

    int nslaves = cosim_execution_get_num_slaves(ex);
    cosim_slave_info *infos = calloc((size_t)nslaves, sizeof *infos);
    if (cosim_execution_get_slave_infos(ex, infos, (size_t)nslaves) != 0) die("slave infos");
    int *col_slave = calloc((size_t)ncols, sizeof(int));
    uint32_t *col_vr = calloc((size_t)ncols, sizeof(uint32_t));
    for (int j = 0; j < ncols; j++) {
        char comp[NAME_MAX_SIZE];
        const char *colon = strchr(argv[5 + j], ':');
        if (!colon) { fprintf(stderr, "bad column %s\n", argv[5 + j]); return 1; }
        snprintf(comp, sizeof comp, "%.*s", (int)(colon - argv[5 + j]), argv[5 + j]);
        col_slave[j] = -1;
        for (int s = 0; s < nslaves; s++)
            if (!strcmp(infos[s].name, comp)) col_slave[j] = infos[s].index;
        if (col_slave[j] < 0) { fprintf(stderr, "no component %s\n", comp); return 1; }
        int nv = cosim_slave_get_num_variables(ex, col_slave[j]);
        cosim_variable_description *vars = calloc((size_t)nv, sizeof *vars);
        cosim_slave_get_variables(ex, col_slave[j], vars, (size_t)nv);
        int found = 0;
        for (int v = 0; v < nv; v++)
            if (!strcmp(vars[v].name, colon + 1)) { col_vr[j] = vars[v].reference; found = 1; }
        free(vars);
        if (!found) { fprintf(stderr, "no variable %s\n", argv[5 + j]); return 1; }
    }
    FILE *out = fopen(argv[4], "w");
    if (!out) { fprintf(stderr, "cannot write %s\n", argv[4]); return 1; }
    fprintf(out, "step");
    for (int j = 0; j < ncols; j++) fprintf(out, ",%s", argv[5 + j]);
    fputc('\n', out);
    double stepping = 0.0;
    struct timespec t0, t1;
    for (long k = 1; k <= steps; k++) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
        if (cosim_execution_step(ex, 1) != 0) die("cosim_execution_step");
        clock_gettime(CLOCK_MONOTONIC, &t1);
        stepping += (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
        fprintf(out, "%ld", k);
        for (int j = 0; j < ncols; j++) {
            double v;
            if (cosim_observer_slave_get_real(obs, col_slave[j], &col_vr[j], 1, &v) != 0) die("get_real");
            fprintf(out, ",%.17g", v);
        }
        fputc('\n', out);
    }
    fclose(out);
    cosim_execution_destroy(ex);
    cosim_observer_destroy(obs);
    printf("stepping_s %.6f fmu_steps %ld\n", stepping, steps * nslaves);
    return 0;
}
