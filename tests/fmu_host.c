/* A minimal non-Python FMI 2.0 co-simulation host for tests/test_fmu_hosts.py.
 *
 *   fmu_host <unzipped FMU dir> <model identifier> <GUID> <vr V> <vr M_ctrl> <vr Omega0> <vr psi> <vr Omega> <steps>
 *            [<cycles>]
 *
 * dlopens binaries/linux64/<model>.so, instantiates, sets Omega0 and V, initialises, steps with a
 * sinusoidal torque printing "step psi Omega" (%.17g), takes an FMU state half way, checks that
 * rollback and serialize/deserialize reproduce the second half bit for bit, checks that a refused
 * value returns fmi2Error, frees everything, dlcloses and exits 0. Exit codes: 2 no library /
 * function, 3 fmi2Instantiate failed (its log is on stderr), 4 an FMI call failed, 5 mismatch.
 *
 * With <cycles>, it first runs 50 warm-up and then <cycles> instantiate / set V / initialise / step /
 * refused set / state get-serialize-deserialize-free / terminate / free cycles, printing
 * "rss <kB after warm-up> <kB after half> <kB after all>" (VmRSS) before the run above.
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    (void)env;
    char buf[8192];
    va_list ap;
    va_start(ap, message);
    vsnprintf(buf, sizeof buf, message, ap);
    va_end(ap);
    fprintf(stderr, "[%d] %s %s: %s\n", (int)status, name ? name : "", category ? category : "", buf);
}

static void *lib;
static void *sym(const char *name) {
    void *p = dlsym(lib, name);
    if (p == NULL) {
        fprintf(stderr, "missing %s\n", name);
        exit(2);
    }
    return p;
}

static long rss_kb(void) {
    FILE *f = fopen("/proc/self/status", "r");
    char line[256];
    long kb = -1;
    while (f && fgets(line, sizeof line, f))
        if (strncmp(line, "VmRSS:", 6) == 0) kb = atol(line + 6);
    if (f) fclose(f);
    return kb;
}

#define CHECK(call)                                                       \
    do {                                                                  \
        fmi2Status st_ = (call);                                          \
        if (st_ > fmi2Warning) {                                          \
            fprintf(stderr, "%s returned %d\n", #call, (int)st_);         \
            exit(4);                                                      \
        }                                                                 \
    } while (0)

int main(int argc, char **argv) {
    if (argc != 10 && argc != 11) {
        fprintf(stderr, "usage: %s dir model guid vrV vrM vrOmega0 vrPsi vrOmega steps [cycles]\n", argv[0]);
        return 1;
    }
    const char *dir = argv[1], *model = argv[2], *guid = argv[3];
    fmi2ValueReference vrV = (fmi2ValueReference)atoi(argv[4]), vrM = (fmi2ValueReference)atoi(argv[5]),
                       vrOm0 = (fmi2ValueReference)atoi(argv[6]);
    fmi2ValueReference out[2] = {(fmi2ValueReference)atoi(argv[7]), (fmi2ValueReference)atoi(argv[8])};
    int steps = atoi(argv[9]);
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, model);
    lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (lib == NULL) {
        fprintf(stderr, "dlopen: %s\n", dlerror());
        return 2;
    }
    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)sym("fmi2Instantiate");
    fmi2FreeInstanceTYPE *freeInstance = (fmi2FreeInstanceTYPE *)sym("fmi2FreeInstance");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)sym("fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)sym("fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exitInit = (fmi2ExitInitializationModeTYPE *)sym("fmi2ExitInitializationMode");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)sym("fmi2Terminate");
    fmi2SetRealTYPE *setReal = (fmi2SetRealTYPE *)sym("fmi2SetReal");
    fmi2GetRealTYPE *getReal = (fmi2GetRealTYPE *)sym("fmi2GetReal");
    fmi2DoStepTYPE *doStep = (fmi2DoStepTYPE *)sym("fmi2DoStep");
    fmi2GetFMUstateTYPE *getState = (fmi2GetFMUstateTYPE *)sym("fmi2GetFMUstate");
    fmi2SetFMUstateTYPE *setState = (fmi2SetFMUstateTYPE *)sym("fmi2SetFMUstate");
    fmi2FreeFMUstateTYPE *freeState = (fmi2FreeFMUstateTYPE *)sym("fmi2FreeFMUstate");
    fmi2SerializedFMUstateSizeTYPE *serSize = (fmi2SerializedFMUstateSizeTYPE *)sym("fmi2SerializedFMUstateSize");
    fmi2SerializeFMUstateTYPE *ser = (fmi2SerializeFMUstateTYPE *)sym("fmi2SerializeFMUstate");
    fmi2DeSerializeFMUstateTYPE *deser = (fmi2DeSerializeFMUstateTYPE *)sym("fmi2DeSerializeFMUstate");

    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2CallbackFunctions quiet = {NULL, calloc, free, NULL, NULL};  /* the cycles' refusals are expected */
    snprintf(uri, sizeof uri, "file://%s/resources", dir);
    int cycles = argc == 11 ? atoi(argv[10]) : 0;
    long marks[3] = {0, 0, 0};
    for (int k = 0; k < (cycles > 0 ? 50 + cycles : 0); k++) {
        if (k == 50) marks[0] = rss_kb();
        if (k == 50 + cycles / 2) marks[1] = rss_kb();
        fmi2Component m = instantiate("cycle", fmi2CoSimulation, guid, uri, &quiet, fmi2False, fmi2False);
        if (m == NULL) return 3;
        fmi2Real v = 1.6, neg = -1.0;
        fmi2FMUstate st = NULL, st2 = NULL;
        size_t n = 0;
        CHECK(setReal(m, &vrV, 1, &v));
        CHECK(setup(m, fmi2False, 0.0, 0.0, fmi2False, 0.0));
        CHECK(enter(m));
        CHECK(exitInit(m));
        CHECK(doStep(m, 0.0, 0.005, fmi2True));
        if (setReal(m, &vrV, 1, &neg) != fmi2Error) return 4;
        CHECK(getState(m, &st));
        CHECK(serSize(m, st, &n));
        fmi2Byte *b = malloc(n);
        CHECK(ser(m, st, b, n));
        CHECK(deser(m, b, n, &st2));
        free(b);
        CHECK(freeState(m, &st));
        CHECK(freeState(m, &st2));
        CHECK(terminate(m));
        freeInstance(m);
    }
    if (cycles > 0) {
        marks[2] = rss_kb();
        fprintf(stderr, "rss %ld %ld %ld\n", marks[0], marks[1], marks[2]);
    }
    fmi2Component c = instantiate("chost", fmi2CoSimulation, guid, uri, &cb, fmi2False, fmi2False);
    if (c == NULL) return 3;
    fmi2Real om0 = 5.0, V = 1.6, bad = -1.0, got;
    CHECK(setReal(c, &vrOm0, 1, &om0));
    CHECK(setReal(c, &vrV, 1, &V));
    CHECK(setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    CHECK(enter(c));
    CHECK(exitInit(c));
    const double dt = 0.005;
    int half = steps / 2;
    double *tail = calloc((size_t)(steps - half) * 2, sizeof(double));
    fmi2FMUstate state = NULL;
    for (int i = 0; i < steps; i++) {
        if (i == half) CHECK(getState(c, &state));
        fmi2Real m = 0.5 * sin(0.1 * i), y[2];
        CHECK(setReal(c, &vrM, 1, &m));
        CHECK(doStep(c, i * dt, dt, fmi2True));
        CHECK(getReal(c, out, 2, y));
        printf("%d %.17g %.17g\n", i, y[0], y[1]);
        if (i >= half) {
            tail[2 * (i - half)] = y[0];
            tail[2 * (i - half) + 1] = y[1];
        }
    }
    /* rollback, then serialize -> deserialize, each replaying the second half */
    size_t size = 0;
    CHECK(serSize(c, state, &size));
    fmi2Byte *bytes = malloc(size);
    CHECK(ser(c, state, bytes, size));
    fmi2FMUstate copy = NULL;
    CHECK(deser(c, bytes, size, &copy));
    fmi2FMUstate starts[2] = {state, copy};
    for (int k = 0; k < 2; k++) {
        CHECK(setState(c, starts[k]));
        for (int i = half; i < steps; i++) {
            fmi2Real m = 0.5 * sin(0.1 * i), y[2];
            CHECK(setReal(c, &vrM, 1, &m));
            CHECK(doStep(c, i * dt, dt, fmi2True));
            CHECK(getReal(c, out, 2, y));
            if (y[0] != tail[2 * (i - half)] || y[1] != tail[2 * (i - half) + 1]) {
                fprintf(stderr, "replay %d differs at step %d\n", k, i);
                return 5;
            }
        }
    }
    printf("replay ok\n");
    fmi2Status refused = setReal(c, &vrV, 1, &bad);
    CHECK(getReal(c, &vrV, 1, &got));
    printf("refused V=-1: status %d, V still %.17g\n", (int)refused, got);
    CHECK(freeState(c, &state));
    CHECK(freeState(c, &copy));
    free(bytes);
    free(tail);
    CHECK(terminate(c));
    freeInstance(c);
    dlclose(lib);
    return 0;
}
