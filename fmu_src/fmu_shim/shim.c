/* FMI 2.0 forwarding shim for a pythonfmu 0.7 FMU (shimmy-cbc; see docs/fmu-hosts.md).
 *
 * binaries/linux64/<model>.so is this file; pythonfmu's own binary is shipped beside it as
 * <model>_pythonfmu.so and every fmi2* call is forwarded to it. Why a shim:
 *
 *  1. pythonfmu's binary does not link libpython. In a Python host (fmpy) the interpreter is
 *     already there; in a C host it is not, and dlopen fails on Py_* symbols unless the user
 *     preloads libpython and sets PYTHONHOME/PYTHONPATH. The shim finds the Python recorded at
 *     build time (resources/shimmy_python.txt; overridable with SHIMMY_CBC_PYTHON and
 *     SHIMMY_CBC_LIBPYTHON), loads libpython with RTLD_GLOBAL, names the executable to the
 *     interpreter (prefix, standard library, site-packages) and initialises it without signal
 *     handlers. No Python found: fmi2Instantiate logs what is missing and returns NULL.
 *  2. pythonfmu's exported finalizePythonInterpreter() also runs from the library destructor at
 *     unload, after the C++ exit handlers already destroyed the static shared_ptr it resets: a
 *     double release that corrupts the heap and aborts hosts at exit. The shim calls it from an
 *     exit hook registered after the wrapper is loaded, i.e. before the static destructor runs,
 *     which leaves nothing for the two later calls to release.
 *  3. pythonfmu returns fmi2OK, fmi2Discard (do_step False) or fmi2Fatal (any Python exception,
 *     after which the instance's Python objects are released). The Python slave refuses bad calls
 *     by logging with status error and changing nothing; the shim sees every message (it asks
 *     pythonfmu for all of them and filters for the host itself) and returns fmi2Error for a call
 *     that logged an error. It also keeps the FMU states it handed out, so a stale or foreign
 *     pointer is refused instead of dereferenced, and a state that failed deserialization (the
 *     slave returns {"__invalid__": reason}) is reported as fmi2Error and freed.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <glob.h>
#include <limits.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <wchar.h>

#include "fmi2Functions.h"

#ifndef SHIM_MODEL
#define SHIM_MODEL "TyreCaster"
#endif
#ifndef SHIM_GUID
#define SHIM_GUID ""
#endif
#define WRAPPED_SUFFIX "_pythonfmu.so"
#define PY_CONFIG "shimmy_python.txt"
#define CAT_ERROR "logStatusError"

/* ---- the wrapped pythonfmu binary ------------------------------------------------------------ */
static struct {
    void *handle;
    fmi2SetDebugLoggingTYPE *SetDebugLogging;
    fmi2InstantiateTYPE *Instantiate;
    fmi2FreeInstanceTYPE *FreeInstance;
    fmi2SetupExperimentTYPE *SetupExperiment;
    fmi2EnterInitializationModeTYPE *EnterInitializationMode;
    fmi2ExitInitializationModeTYPE *ExitInitializationMode;
    fmi2TerminateTYPE *Terminate;
    fmi2ResetTYPE *Reset;
    fmi2GetRealTYPE *GetReal;
    fmi2GetIntegerTYPE *GetInteger;
    fmi2GetBooleanTYPE *GetBoolean;
    fmi2GetStringTYPE *GetString;
    fmi2SetRealTYPE *SetReal;
    fmi2SetIntegerTYPE *SetInteger;
    fmi2SetBooleanTYPE *SetBoolean;
    fmi2SetStringTYPE *SetString;
    fmi2GetFMUstateTYPE *GetFMUstate;
    fmi2SetFMUstateTYPE *SetFMUstate;
    fmi2FreeFMUstateTYPE *FreeFMUstate;
    fmi2SerializedFMUstateSizeTYPE *SerializedFMUstateSize;
    fmi2SerializeFMUstateTYPE *SerializeFMUstate;
    fmi2DeSerializeFMUstateTYPE *DeSerializeFMUstate;
    fmi2DoStepTYPE *DoStep;
    fmi2GetRealStatusTYPE *GetRealStatus;
    fmi2GetBooleanStatusTYPE *GetBooleanStatus;
    void (*finalize)(void);
} W;

/* Python C API used by the shim itself (resolved from the process's global scope) */
static struct {
    int (*IsInitialized)(void);
    void (*InitializeEx)(int);
    void *(*SaveThread)(void);
    void (*SetProgramName)(const wchar_t *);
    wchar_t *(*DecodeLocale)(const char *, size_t *);
    int (*GILEnsure)(void);
    void (*GILRelease)(int);
    void *(*DictGetItemString)(void *, const char *);
    const char *(*UnicodeAsUTF8)(void *);
    void (*ErrClear)(void);
} P;

static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;

/* ---- one instance ---------------------------------------------------------------------------- */
typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;   /* the importer's callbacks (copied) */
    fmi2CallbackFunctions mine;   /* what pythonfmu gets: our logger, our instance as environment */
    char *name;
    int logging;                  /* the importer's debug-logging switch and categories */
    size_t ncat;
    char **cats;
    int worst;                    /* worst status logged during the current call */
    int dead;                     /* pythonfmu returned fmi2Fatal: its instance is released */
} Shim;

static int category_on(const Shim *s, const char *category) {
    if (s->ncat == 0) return 1;
    for (size_t i = 0; i < s->ncat; i++)
        if (category && strcmp(s->cats[i], category) == 0) return 1;
    return 0;
}

static void shim_logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                        fmi2String message, ...) {
    Shim *s = (Shim *)env;
    if (s == NULL) return;
    if ((int)status > s->worst) s->worst = (int)status;
    if (s->host.logger == NULL) return;
    /* errors always reach the importer; the rest only with debug logging on (and a matching category).
       pythonfmu passes its message as a printf format: forward it as data ("%s"). */
    if (status >= fmi2Error || (s->logging && category_on(s, category)))
        s->host.logger(s->host.componentEnvironment, name, status, category, "%s", message ? message : "");
}

static void vlog_to(const fmi2CallbackFunctions *f, const char *name, fmi2Status st, const char *fmt, va_list ap) {
    char buf[4096];
    vsnprintf(buf, sizeof buf, fmt, ap);
    if (f != NULL && f->logger != NULL)
        f->logger(f->componentEnvironment, name ? name : SHIM_MODEL, st, CAT_ERROR, "%s", buf);
    else
        fprintf(stderr, "%s: %s\n", name ? name : SHIM_MODEL, buf);
}

static void log_to(const fmi2CallbackFunctions *f, const char *name, fmi2Status st, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog_to(f, name, st, fmt, ap);
    va_end(ap);
}

static void slog(Shim *s, fmi2Status st, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog_to(&s->host, s->name, st, fmt, ap);
    va_end(ap);
}

/* ---- FMU states handed out (a stale or foreign pointer is refused, never dereferenced) --------- */
static void **g_states;
static size_t g_nstates, g_capstates;

static void state_add(void *p) {
    pthread_mutex_lock(&g_lock);
    if (g_nstates == g_capstates) {
        size_t cap = g_capstates ? 2 * g_capstates : 64;
        void **n = realloc(g_states, cap * sizeof *n);
        if (n == NULL) { pthread_mutex_unlock(&g_lock); return; }
        g_states = n;
        g_capstates = cap;
    }
    g_states[g_nstates++] = p;
    pthread_mutex_unlock(&g_lock);
}

static int state_known(void *p, int remove) {
    int found = 0;
    pthread_mutex_lock(&g_lock);
    for (size_t i = g_nstates; i-- > 0;) {
        if (g_states[i] == p) {
            found = 1;
            if (remove) g_states[i] = g_states[--g_nstates];
            break;
        }
    }
    pthread_mutex_unlock(&g_lock);
    return found;
}

/* ---- finding and starting Python ------------------------------------------------------------- */
static void strlcpy0(char *dst, const char *src, size_t n) {
    if (n == 0) return;
    snprintf(dst, n, "%s", src ? src : "");
}

static void uri_to_path(const char *uri, char *out, size_t n) {
    const char *p = uri;
    if (strncmp(p, "file://localhost/", 17) == 0) p += 16;
    else if (strncmp(p, "file:///", 8) == 0) p += 7;
    else if (strncmp(p, "file:/", 6) == 0) p += 5;
    size_t k = 0;
    while (*p && k + 1 < n) {
        if (p[0] == '%' && p[1] && p[2]) {
            char hex[3] = {p[1], p[2], 0};
            char *end;
            long v = strtol(hex, &end, 16);
            if (*end == 0) { out[k++] = (char)v; p += 3; continue; }
        }
        out[k++] = *p++;
    }
    out[k] = 0;
    while (k > 1 && out[k - 1] == '/') out[--k] = 0;
}

static void read_config(const char *resources, char *exe, char *lib, size_t n) {
    char path[PATH_MAX + 64];
    snprintf(path, sizeof path, "%s/%s", resources, PY_CONFIG);
    FILE *f = fopen(path, "r");
    if (f == NULL) return;
    char line[PATH_MAX + 64];
    while (fgets(line, sizeof line, f)) {
        line[strcspn(line, "\r\n")] = 0;
        if (strncmp(line, "executable=", 11) == 0) strlcpy0(exe, line + 11, n);
        else if (strncmp(line, "libpython=", 10) == 0) strlcpy0(lib, line + 10, n);
    }
    fclose(f);
}

static int resolve_python_api(void) {
#define SYM(field, name) *(void **)(&P.field) = dlsym(RTLD_DEFAULT, name)
    SYM(IsInitialized, "Py_IsInitialized");
    SYM(InitializeEx, "Py_InitializeEx");
    SYM(SaveThread, "PyEval_SaveThread");
    SYM(SetProgramName, "Py_SetProgramName");
    SYM(DecodeLocale, "Py_DecodeLocale");
    SYM(GILEnsure, "PyGILState_Ensure");
    SYM(GILRelease, "PyGILState_Release");
    SYM(DictGetItemString, "PyDict_GetItemString");
    SYM(UnicodeAsUTF8, "PyUnicode_AsUTF8");
    SYM(ErrClear, "PyErr_Clear");
#undef SYM
    return P.IsInitialized != NULL && P.InitializeEx != NULL && P.SaveThread != NULL;
}

/* the standard library of the Python whose (real) executable is exe: <prefix>/lib/python3.*\/os.py */
static int has_stdlib(const char *exe) {
    char real[PATH_MAX], pat[PATH_MAX + 32];
    if (realpath(exe, real) == NULL) return 0;
    char *slash = strrchr(real, '/');
    if (slash) *slash = 0;            /* .../bin */
    slash = strrchr(real, '/');
    if (slash) *slash = 0;            /* prefix */
    snprintf(pat, sizeof pat, "%s/lib/python3*/os.py", real);
    glob_t g;
    int ok = glob(pat, 0, NULL, &g) == 0 && g.gl_pathc > 0;
    globfree(&g);
    return ok;
}

static int start_python(const char *resources, char *err, size_t errn) {
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") == NULL) {   /* not a Python host: load libpython */
        char exe[PATH_MAX] = "", lib[PATH_MAX] = "", tried[3 * PATH_MAX + 64] = "";
        read_config(resources, exe, lib, sizeof exe);
        const char *e = getenv("SHIMMY_CBC_PYTHON"), *l = getenv("SHIMMY_CBC_LIBPYTHON");
        char guess[PATH_MAX] = "";
        if (e && *e) {
            strlcpy0(exe, e, sizeof exe);
            char real[PATH_MAX];
            const char *base = lib[0] ? strrchr(lib, '/') : NULL;
            if (realpath(exe, real) != NULL && base != NULL) {     /* <prefix>/lib/<recorded soname> */
                char *s = strrchr(real, '/');
                if (s) *s = 0;
                s = strrchr(real, '/');
                if (s) *s = 0;
                snprintf(guess, sizeof guess, "%s/lib%s", real, base);
            }
        }
        if (l && *l) strlcpy0(lib, l, sizeof lib);
        else if (guess[0]) strlcpy0(lib, guess, sizeof lib);
        const char *dlerr = "no libpython recorded in resources/" PY_CONFIG;
        void *h = NULL;
        if (lib[0]) {
            h = dlopen(lib, RTLD_NOW | RTLD_GLOBAL);
            if (h == NULL) dlerr = dlerror();
            snprintf(tried, sizeof tried, "%s", lib);
        }
        if (h == NULL) {
            snprintf(err, errn,
                     "no Python found for this FMU: could not load libpython (tried '%s': %s). The model runs in "
                     "Python 3 with numpy and numba; install that Python, or set SHIMMY_CBC_PYTHON to its executable "
                     "(and SHIMMY_CBC_LIBPYTHON to its libpython3.X.so if that is not in <prefix>/lib), or rebuild "
                     "the FMU with build_fmu.py using the Python that should run it",
                     tried[0] ? tried : "-", dlerr ? dlerr : "?");
            return -1;
        }
        if (exe[0] && access(exe, X_OK) != 0) {
            snprintf(err, errn, "the Python executable '%s' recorded for this FMU does not exist; set "
                     "SHIMMY_CBC_PYTHON to the executable of the Python that has numpy and numba", exe);
            return -1;
        }
        if (exe[0] && !has_stdlib(exe)) {
            snprintf(err, errn, "Python '%s': no standard library found at <prefix>/lib/python3.*/ (an interpreter "
                     "started without it aborts the process); set SHIMMY_CBC_PYTHON to a complete Python", exe);
            return -1;
        }
        if (!resolve_python_api()) {
            snprintf(err, errn, "'%s' does not provide the Python C API (Py_InitializeEx)", lib);
            return -1;
        }
        if (!P.IsInitialized()) {
            if (exe[0] && P.SetProgramName && P.DecodeLocale) {
                wchar_t *w = P.DecodeLocale(exe, NULL);  /* kept for the interpreter's lifetime */
                if (w) P.SetProgramName(w);
            }
            P.InitializeEx(0);          /* no signal handlers in a foreign host */
            P.SaveThread();             /* release the GIL: pythonfmu takes it per call */
        }
        return 0;
    }
    resolve_python_api();
    if (P.IsInitialized == NULL || P.InitializeEx == NULL || P.SaveThread == NULL) {
        snprintf(err, errn, "the process has Py_IsInitialized but not the rest of the Python C API");
        return -1;
    }
    if (!P.IsInitialized()) {           /* host links libpython but did not start it */
        P.InitializeEx(0);
        P.SaveThread();
    }
    return 0;
}

static void shim_exit(void) {
    /* before the wrapper's C++ static destructor: see point 2 at the top */
    if (W.finalize) W.finalize();
}

static int load_wrapper(char *err, size_t errn) {
    Dl_info info;
    char path[PATH_MAX + 64];
    if (dladdr((void *)&fmi2Instantiate, &info) == 0 || info.dli_fname == NULL) {
        snprintf(err, errn, "cannot locate the shim's own file");
        return -1;
    }
    strlcpy0(path, info.dli_fname, sizeof path);
    char *slash = strrchr(path, '/');
    size_t dir = slash ? (size_t)(slash - path + 1) : 0;
    snprintf(path + dir, sizeof path - dir, "%s%s", SHIM_MODEL, WRAPPED_SUFFIX);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (h == NULL) {
        snprintf(err, errn, "cannot load the pythonfmu binary: %s", dlerror());
        return -1;
    }
#define GET(field, name)                                                           \
    *(void **)(&W.field) = dlsym(h, name);                                         \
    if (W.field == NULL) {                                                         \
        snprintf(err, errn, "the pythonfmu binary lacks %s", name);                \
        return -1;                                                                 \
    }
    GET(SetDebugLogging, "fmi2SetDebugLogging") GET(Instantiate, "fmi2Instantiate")
    GET(FreeInstance, "fmi2FreeInstance") GET(SetupExperiment, "fmi2SetupExperiment")
    GET(EnterInitializationMode, "fmi2EnterInitializationMode")
    GET(ExitInitializationMode, "fmi2ExitInitializationMode") GET(Terminate, "fmi2Terminate")
    GET(Reset, "fmi2Reset") GET(GetReal, "fmi2GetReal") GET(GetInteger, "fmi2GetInteger")
    GET(GetBoolean, "fmi2GetBoolean") GET(GetString, "fmi2GetString") GET(SetReal, "fmi2SetReal")
    GET(SetInteger, "fmi2SetInteger") GET(SetBoolean, "fmi2SetBoolean") GET(SetString, "fmi2SetString")
    GET(GetFMUstate, "fmi2GetFMUstate") GET(SetFMUstate, "fmi2SetFMUstate") GET(FreeFMUstate, "fmi2FreeFMUstate")
    GET(SerializedFMUstateSize, "fmi2SerializedFMUstateSize") GET(SerializeFMUstate, "fmi2SerializeFMUstate")
    GET(DeSerializeFMUstate, "fmi2DeSerializeFMUstate") GET(DoStep, "fmi2DoStep")
    GET(GetRealStatus, "fmi2GetRealStatus") GET(GetBooleanStatus, "fmi2GetBooleanStatus")
#undef GET
    *(void **)(&W.finalize) = dlsym(h, "finalizePythonInterpreter");
    W.handle = h;       /* never unloaded: unloading pythonfmu while Python holds its objects is unsafe */
    atexit(shim_exit);  /* registered after the wrapper's static constructors: runs before their destructors */
    return 0;
}

static int ensure_loaded(const char *resources, char *err, size_t errn) {
    int rc = 0;
    pthread_mutex_lock(&g_lock);
    if (W.handle == NULL) {
        rc = start_python(resources, err, errn);
        if (rc == 0) rc = load_wrapper(err, errn);
        if (rc != 0) memset(&W, 0, sizeof W);
    }
    pthread_mutex_unlock(&g_lock);
    return rc;
}

/* ---- call helpers ---------------------------------------------------------------------------- */
static fmi2Status finish(Shim *s, fmi2Status st) {
    if (st == fmi2Fatal) {
        s->dead = 1;
        slog(s, fmi2Error, "the Python slave raised: this instance is unusable (free it and instantiate again)");
    } else if ((st == fmi2OK || st == fmi2Warning) && s->worst >= fmi2Error) {
        st = fmi2Error;  /* the slave refused the call and said why */
    }
    return st;
}

#define BEGIN(fn)                                                                  \
    Shim *s = (Shim *)c;                                                           \
    if (s == NULL) return fmi2Error;                                               \
    if (s->dead) {                                                                 \
        slog(s, fmi2Error, "%s: instance is unusable after a fatal error", fn);    \
        return fmi2Error;                                                          \
    }                                                                              \
    s->worst = fmi2OK;

#define CHECK_ARRAYS(fn)                                                           \
    if (nvr > 0 && (vr == NULL || value == NULL)) {                                \
        slog(s, fmi2Error, "%s: NULL array with nvr=%zu", fn, nvr);                \
        return fmi2Error;                                                          \
    }

/* ---- FMI 2.0 functions ----------------------------------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    char err[2048] = "", resources[PATH_MAX], uri[PATH_MAX + 16];
    const char *name = instanceName ? instanceName : SHIM_MODEL;
    if (fmuType != fmi2CoSimulation) {
        log_to(functions, name, fmi2Error, "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    if (SHIM_GUID[0] && (fmuGUID == NULL || strcmp(fmuGUID, SHIM_GUID) != 0)) {
        log_to(functions, name, fmi2Error, "fmi2Instantiate: GUID %s does not match this FMU's %s",
               fmuGUID ? fmuGUID : "(null)", SHIM_GUID);
        return NULL;
    }
    if (fmuResourceLocation == NULL) {
        log_to(functions, name, fmi2Error, "fmi2Instantiate: no resource location given");
        return NULL;
    }
    uri_to_path(fmuResourceLocation, resources, sizeof resources);
    if (ensure_loaded(resources, err, sizeof err) != 0) {
        log_to(functions, name, fmi2Error, "fmi2Instantiate: %s", err);
        return NULL;
    }
    Shim *s = calloc(1, sizeof *s);
    if (s == NULL) return NULL;
    if (functions) s->host = *functions;
    s->mine = s->host;
    s->mine.logger = shim_logger;
    s->mine.componentEnvironment = s;
    s->name = strdup(name);
    s->logging = loggingOn;
    snprintf(uri, sizeof uri, "file://%s", resources);  /* pythonfmu only understands file:// + %20 */
    s->inner = W.Instantiate(name, fmuType, fmuGUID, uri, &s->mine, visible, fmi2True);
    if (s->inner == NULL) {
        free(s->name);
        free(s);
        return NULL;
    }
    return s;
}

void fmi2FreeInstance(fmi2Component c) {
    Shim *s = (Shim *)c;
    if (s == NULL) return;
    if (!s->dead) W.FreeInstance(s->inner);  /* a dead one is leaked: pythonfmu would release it twice */
    for (size_t i = 0; i < s->ncat; i++) free(s->cats[i]);
    free(s->cats);
    free(s->name);
    free(s);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN("fmi2SetDebugLogging")
    if (nCategories > 0 && categories == NULL) {
        slog(s, fmi2Error, "fmi2SetDebugLogging: NULL categories with nCategories=%zu", nCategories);
        return fmi2Error;
    }
    for (size_t i = 0; i < s->ncat; i++) free(s->cats[i]);
    free(s->cats);
    s->cats = NULL;
    s->ncat = 0;
    if (nCategories > 0) {
        s->cats = calloc(nCategories, sizeof *s->cats);
        if (s->cats == NULL) return fmi2Error;
        for (size_t i = 0; i < nCategories; i++) s->cats[i] = strdup(categories[i] ? categories[i] : "");
        s->ncat = nCategories;
    }
    s->logging = loggingOn;
    return fmi2OK;  /* pythonfmu keeps sending everything; the shim filters */
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment")
    return finish(s, W.SetupExperiment(s->inner, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime));
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode")
    return finish(s, W.EnterInitializationMode(s->inner));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN("fmi2ExitInitializationMode")
    return finish(s, W.ExitInitializationMode(s->inner));
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate")
    return finish(s, W.Terminate(s->inner));
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset")
    return finish(s, W.Reset(s->inner));
}

#define GETTER(T, fn, field)                                                                              \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, T value[]) {                \
        BEGIN(#fn) CHECK_ARRAYS(#fn) if (nvr == 0) return fmi2OK;                                         \
        return finish(s, W.field(s->inner, vr, nvr, value));                                              \
    }
#define SETTER(T, fn, field)                                                                              \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const T value[]) {          \
        BEGIN(#fn) CHECK_ARRAYS(#fn) if (nvr == 0) return fmi2OK;                                         \
        return finish(s, W.field(s->inner, vr, nvr, value));                                              \
    }
GETTER(fmi2Real, fmi2GetReal, GetReal)
GETTER(fmi2Integer, fmi2GetInteger, GetInteger)
GETTER(fmi2Boolean, fmi2GetBoolean, GetBoolean)
GETTER(fmi2String, fmi2GetString, GetString)
SETTER(fmi2Real, fmi2SetReal, SetReal)
SETTER(fmi2Integer, fmi2SetInteger, SetInteger)
SETTER(fmi2Boolean, fmi2SetBoolean, SetBoolean)
SETTER(fmi2String, fmi2SetString, SetString)

/* the slave marks a state it could not make or read as {"__invalid__": reason}: report and free it */
static int state_invalid(Shim *s, fmi2FMUstate st, const char *fn) {
    if (st == NULL || P.GILEnsure == NULL || P.GILRelease == NULL || P.DictGetItemString == NULL) return 0;
    char why[1024] = "";
    int g = P.GILEnsure();
    void *v = P.DictGetItemString(st, "__invalid__");
    if (v != NULL) {
        const char *m = P.UnicodeAsUTF8 ? P.UnicodeAsUTF8(v) : NULL;
        strlcpy0(why, m ? m : "invalid FMU state", sizeof why);
    }
    if (P.ErrClear) P.ErrClear();
    P.GILRelease(g);
    if (v == NULL) return 0;
    slog(s, fmi2Error, "%s: %s", fn, why);
    return 1;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate")
    if (FMUstate == NULL) {
        slog(s, fmi2Error, "fmi2GetFMUstate: NULL pointer");
        return fmi2Error;
    }
    fmi2FMUstate fresh = NULL;
    fmi2Status st = finish(s, W.GetFMUstate(s->inner, &fresh));
    if (st > fmi2Warning || fresh == NULL || state_invalid(s, fresh, "fmi2GetFMUstate")) {
        if (fresh != NULL && st != fmi2Fatal) W.FreeFMUstate(s->inner, &fresh);
        return st > fmi2Error ? st : fmi2Error;
    }
    if (*FMUstate != NULL && state_known(*FMUstate, 1)) {  /* "update in place": replace the old copy */
        fmi2FMUstate old = *FMUstate;
        W.FreeFMUstate(s->inner, &old);
    }
    state_add(fresh);
    *FMUstate = fresh;
    return st;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate")
    if (FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SetFMUstate: not an FMU state of this FMU (never handed out, or already freed)");
        return fmi2Error;
    }
    return finish(s, W.SetFMUstate(s->inner, FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate")
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    if (!state_known(*FMUstate, 1)) {
        slog(s, fmi2Error, "fmi2FreeFMUstate: not an FMU state of this FMU (never handed out, or already freed)");
        return fmi2Error;
    }
    fmi2Status st = finish(s, W.FreeFMUstate(s->inner, FMUstate));
    *FMUstate = NULL;
    return st;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize")
    if (size == NULL || FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SerializedFMUstateSize: unknown FMU state or NULL size pointer");
        return fmi2Error;
    }
    return finish(s, W.SerializedFMUstateSize(s->inner, FMUstate, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    BEGIN("fmi2SerializeFMUstate")
    size_t need = 0;
    if (serializedState == NULL || FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SerializeFMUstate: unknown FMU state or NULL buffer");
        return fmi2Error;
    }
    fmi2Status st = finish(s, W.SerializedFMUstateSize(s->inner, FMUstate, &need));
    if (st > fmi2Warning) return st;
    if (size < need) {  /* pythonfmu would write `size` bytes of a longer string: a truncated state */
        slog(s, fmi2Error, "fmi2SerializeFMUstate: buffer of %zu bytes, the state needs %zu", size, need);
        return fmi2Error;
    }
    s->worst = fmi2OK;
    return finish(s, W.SerializeFMUstate(s->inner, FMUstate, serializedState, need));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate")
    if (FMUstate == NULL || serializedState == NULL || size == 0) {
        slog(s, fmi2Error, "fmi2DeSerializeFMUstate: no bytes (NULL or size 0) or NULL state pointer");
        return fmi2Error;
    }
    fmi2FMUstate fresh = NULL;
    fmi2Status st = finish(s, W.DeSerializeFMUstate(s->inner, serializedState, size, &fresh));
    if (st > fmi2Warning || fresh == NULL || state_invalid(s, fresh, "fmi2DeSerializeFMUstate")) {
        if (fresh != NULL && st != fmi2Fatal) W.FreeFMUstate(s->inner, &fresh);
        return st > fmi2Error ? st : fmi2Error;
    }
    state_add(fresh);
    *FMUstate = fresh;
    return st;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    BEGIN("fmi2GetDirectionalDerivative")
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    slog(s, fmi2Error, "fmi2GetDirectionalDerivative is not supported (providesDirectionalDerivative=false)");
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN("fmi2SetRealInputDerivatives")
    (void)vr; (void)nvr; (void)order; (void)value;
    slog(s, fmi2Error, "fmi2SetRealInputDerivatives is not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN("fmi2GetRealOutputDerivatives")
    (void)vr; (void)nvr; (void)order; (void)value;
    slog(s, fmi2Error, "fmi2GetRealOutputDerivatives is not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep")
    return finish(s, W.DoStep(s->inner, currentCommunicationPoint, communicationStepSize,
                              noSetFMUStatePriorToCurrentPoint));
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN("fmi2CancelStep")
    slog(s, fmi2Error, "fmi2CancelStep is not supported (doStep is synchronous)");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *value) {
    BEGIN("fmi2GetStatus")
    (void)k; (void)value;
    return fmi2Discard;  /* no asynchronous doStep: nothing pending */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus")
    if (value == NULL) return fmi2Error;
    return W.GetRealStatus(s->inner, k, value);
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus")
    (void)k; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus")
    if (value == NULL) return fmi2Error;
    return W.GetBooleanStatus(s->inner, k, value);
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *value) {
    BEGIN("fmi2GetStringStatus")
    (void)k; (void)value;
    return fmi2Discard;
}

/* pythonfmu's export, for hosts that call it as a workaround (cbc_master does): harmless, idempotent */
__attribute__((visibility("default"))) void finalizePythonInterpreter(void) {
    if (W.finalize) W.finalize();
}
