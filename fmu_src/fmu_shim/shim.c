/* FMI 2.0 co-simulation binary for a pythonfmu 0.7 FMU (shimmy-cbc; see docs/fmu-hosts.md).
 *
 * binaries/linux64/<model>.so is this file. The model is the Python class in the FMU's resources
 * (derived from pythonfmu.Fmi2Slave; the module named in resources/slavemodule.txt); this library
 * runs it through the Python C API itself. pythonfmu's own C++ binary is not shipped. Why:
 *
 *  1. pythonfmu's binary does not link libpython. In a Python host (fmpy) the interpreter is
 *     already there; in a C host it is not, and dlopen fails on Py_* symbols unless the user
 *     preloads libpython and sets PYTHONHOME/PYTHONPATH. This library finds the Python recorded at
 *     build time (resources/shimmy_python.txt; overridable with SHIMMY_CBC_PYTHON and
 *     SHIMMY_CBC_LIBPYTHON), loads libpython with RTLD_GLOBAL, names the executable to the
 *     interpreter (prefix, standard library, site-packages) and initialises it without signal
 *     handlers. No Python found: fmi2Instantiate logs what is missing and returns NULL.
 *  2. pythonfmu's binary double-releases a static at process exit (its finalizePythonInterpreter
 *     runs again from the library destructor after the C++ exit handlers destroyed the object),
 *     which corrupts the heap and aborts hosts at exit. Nothing of it is loaded any more.
 *  3. pythonfmu re-executes the entry script at every fmi2Instantiate and leaks references there
 *     (and one per logged message); an instance here costs nothing once freed: the slave module is
 *     imported once per process, the class is looked up once, and every Python object this library
 *     creates is released (the instance, its log queue, per-call arguments and results).
 *  4. pythonfmu can only return fmi2OK, fmi2Discard (do_step False) or fmi2Fatal (any Python
 *     exception). The Python slave refuses bad calls by logging with status error and changing
 *     nothing; this library reads the slave's log queue after every call and returns fmi2Error for
 *     a call that logged an error. It keeps the FMU states it handed out, so a stale or foreign
 *     pointer is refused instead of dereferenced, and a state the slave marks as
 *     {"__invalid__": reason} is reported as fmi2Error and freed. A Python exception escaping the
 *     slave gives fmi2Fatal (its traceback logged); later calls on that instance are refused and
 *     fmi2FreeInstance still releases it.
 *  5. FMI 2.0's state machine is kept by the slave (its _mode attribute, the standard's state names):
 *     it refuses a call out of order like a bad value. This library reads _mode where it must: a
 *     do_step that returned False is a failed step (fmi2Discard) only if it took the slave from
 *     stepComplete to stepFailed, otherwise a refusal (fmi2Error, nothing changed: out of order, also
 *     a doStep in stepFailed, or a refused step size); the status functions it
 *     answers itself (fmi2Get*Status) are refused outside stepComplete/stepFailed/terminated; after
 *     fmi2SetFMUstate the terminated flag follows the restored state.
 *
 * The Python C API is resolved at run time with dlsym (no Python headers at build time; only
 * functions of the stable C API are used), from the process's global scope.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <glob.h>
#include <limits.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <unistd.h>
#include <wchar.h>

#include "fmi2Functions.h"

#ifndef SHIM_MODEL
#define SHIM_MODEL "TyreCaster"
#endif
#ifndef SHIM_GUID
#define SHIM_GUID ""
#endif
#define PY_CONFIG "shimmy_python.txt"
#define SLAVE_MODULE_FILE "slavemodule.txt"   /* written by pythonfmu's builder: the entry module's name */
#define SLAVE_BASE "Fmi2Slave"
#define CAT_ERROR "logStatusError"

/* ---- the Python C API (resolved with dlsym) --------------------------------------------------- */
typedef struct PyObj PyObject;   /* opaque */
typedef ssize_t Py_ssize_t;

static struct {
    int (*IsInitialized)(void);
    void (*InitializeEx)(int);
    void *(*SaveThread)(void);
    void (*SetProgramName)(const wchar_t *);
    wchar_t *(*DecodeLocale)(const char *, size_t *);
    int (*GILEnsure)(void);
    void (*GILRelease)(int);
    void (*IncRef)(PyObject *);
    void (*DecRef)(PyObject *);
    PyObject *(*ImportModule)(const char *);
    PyObject *(*GetAttrString)(PyObject *, const char *);
    PyObject *(*CallMethod)(PyObject *, const char *, const char *, ...);
    PyObject *(*Call)(PyObject *, PyObject *, PyObject *);
    PyObject *(*Type)(PyObject *);
    int (*IsInstance)(PyObject *, PyObject *);
    int (*IsTrue)(PyObject *);
    PyObject *(*Str)(PyObject *);
    PyObject *(*DictNew)(void);
    int (*DictSetItemString)(PyObject *, const char *, PyObject *);
    PyObject *(*DictGetItemString)(PyObject *, const char *);      /* borrowed */
    int (*DictNext)(PyObject *, Py_ssize_t *, PyObject **, PyObject **);
    PyObject *(*ModuleGetDict)(PyObject *);                          /* borrowed */
    PyObject *(*TupleNew)(Py_ssize_t);
    PyObject *(*ListNew)(Py_ssize_t);
    int (*ListSetItem)(PyObject *, Py_ssize_t, PyObject *);          /* steals */
    int (*ListInsert)(PyObject *, Py_ssize_t, PyObject *);
    Py_ssize_t (*SequenceSize)(PyObject *);
    PyObject *(*SequenceGetItem)(PyObject *, Py_ssize_t);            /* new reference */
    PyObject *(*SequenceList)(PyObject *);
    int (*SequenceDelSlice)(PyObject *, Py_ssize_t, Py_ssize_t);
    int (*SequenceContains)(PyObject *, PyObject *);
    PyObject *(*FloatFromDouble)(double);
    double (*FloatAsDouble)(PyObject *);
    PyObject *(*LongFromLong)(long);
    PyObject *(*LongFromUnsignedLong)(unsigned long);
    long (*LongAsLong)(PyObject *);
    PyObject *(*BoolFromLong)(long);
    PyObject *(*UnicodeFromString)(const char *);
    const char *(*UnicodeAsUTF8)(PyObject *);
    PyObject *(*BytesFromStringAndSize)(const char *, Py_ssize_t);
    int (*BytesAsStringAndSize)(PyObject *, char **, Py_ssize_t *);
    PyObject *(*ErrOccurred)(void);
    void (*ErrFetch)(PyObject **, PyObject **, PyObject **);
    void (*ErrNormalize)(PyObject **, PyObject **, PyObject **);
    void (*ErrClear)(void);
    PyObject *None;        /* &_Py_NoneStruct */
    PyObject *TypeType;    /* &PyType_Type */
    int ready;             /* everything above resolved */
} P;

static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static int g_python_ok;            /* Python found and started (under g_lock) */
static PyObject *g_class;          /* the slave class, looked up once per process (under the GIL) */
static char g_module[256];         /* ... from this module */

static void xdecref(PyObject *o) {
    if (o != NULL) P.DecRef(o);
}

/* ---- one instance ---------------------------------------------------------------------------- */
typedef struct {
    PyObject *slave;              /* the Python slave instance (owned) */
    PyObject *queue;              /* its log queue, a list of pythonfmu LogMsg (owned) */
    PyObject *strings;            /* the str objects behind the last fmi2GetString's pointers (owned) */
    fmi2CallbackFunctions host;   /* the importer's callbacks (copied) */
    char *name;
    char *resources;              /* resources folder (a path), for the constructor and fmi2Reset */
    int visible;
    int logging;                  /* the importer's debug-logging switch and categories */
    size_t ncat;
    char **cats;
    int worst;                    /* worst status logged during the current call */
    int dead;                     /* a Python exception escaped the slave: calls are refused */
    double last_time;             /* fmi2LastSuccessfulTime */
    int terminated;               /* do_step returned False: fmi2Terminated */
} Shim;

static int category_on(const Shim *s, const char *category) {
    if (s->ncat == 0) return 1;
    for (size_t i = 0; i < s->ncat; i++)
        if (category && strcmp(s->cats[i], category) == 0) return 1;
    return 0;
}

/* a message for the importer: noted for the call's status; errors always reach the importer, the rest
   only with debug logging on (and a matching category). Forwarded as data ("%s"), never as a format. */
static void emit(Shim *s, fmi2Status status, const char *category, const char *message) {
    if ((int)status > s->worst) s->worst = (int)status;
    if (s->host.logger == NULL) return;
    if (status >= fmi2Error || (s->logging && category_on(s, category)))
        s->host.logger(s->host.componentEnvironment, s->name, status, category, "%s", message ? message : "");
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

/* this library's own messages (category logStatusError / logStatusFatal by status) */
static void slog(Shim *s, fmi2Status st, const char *fmt, ...) {
    char buf[12288];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    emit(s, st, st == fmi2Fatal ? "logStatusFatal" : st == fmi2Error ? CAT_ERROR : NULL, buf);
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
static void strlcpy0(char *dst, const char *src, size_t n) {  /* copy, truncated to n - 1 bytes */
    if (n == 0) return;
    size_t k = src ? strnlen(src, n - 1) : 0;
    if (k) memcpy(dst, src, k);
    dst[k] = 0;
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
    int ok = 1;
#define SYM(field, name)                                                  \
    *(void **)(&P.field) = dlsym(RTLD_DEFAULT, name);                     \
    if (P.field == NULL) ok = 0;
    SYM(IsInitialized, "Py_IsInitialized") SYM(InitializeEx, "Py_InitializeEx")
    SYM(SaveThread, "PyEval_SaveThread") SYM(GILEnsure, "PyGILState_Ensure")
    SYM(GILRelease, "PyGILState_Release") SYM(IncRef, "Py_IncRef") SYM(DecRef, "Py_DecRef")
    SYM(ImportModule, "PyImport_ImportModule") SYM(GetAttrString, "PyObject_GetAttrString")
    SYM(CallMethod, "PyObject_CallMethod") SYM(Call, "PyObject_Call") SYM(Type, "PyObject_Type")
    SYM(IsInstance, "PyObject_IsInstance") SYM(IsTrue, "PyObject_IsTrue") SYM(Str, "PyObject_Str")
    SYM(DictNew, "PyDict_New") SYM(DictSetItemString, "PyDict_SetItemString")
    SYM(DictGetItemString, "PyDict_GetItemString") SYM(DictNext, "PyDict_Next")
    SYM(ModuleGetDict, "PyModule_GetDict") SYM(TupleNew, "PyTuple_New") SYM(ListNew, "PyList_New")
    SYM(ListSetItem, "PyList_SetItem") SYM(ListInsert, "PyList_Insert") SYM(SequenceSize, "PySequence_Size")
    SYM(SequenceGetItem, "PySequence_GetItem") SYM(SequenceList, "PySequence_List")
    SYM(SequenceDelSlice, "PySequence_DelSlice")
    SYM(SequenceContains, "PySequence_Contains") SYM(FloatFromDouble, "PyFloat_FromDouble")
    SYM(FloatAsDouble, "PyFloat_AsDouble") SYM(LongFromLong, "PyLong_FromLong")
    SYM(LongFromUnsignedLong, "PyLong_FromUnsignedLong") SYM(LongAsLong, "PyLong_AsLong")
    SYM(BoolFromLong, "PyBool_FromLong") SYM(UnicodeFromString, "PyUnicode_FromString")
    SYM(UnicodeAsUTF8, "PyUnicode_AsUTF8") SYM(BytesFromStringAndSize, "PyBytes_FromStringAndSize")
    SYM(BytesAsStringAndSize, "PyBytes_AsStringAndSize") SYM(ErrOccurred, "PyErr_Occurred")
    SYM(ErrFetch, "PyErr_Fetch") SYM(ErrNormalize, "PyErr_NormalizeException") SYM(ErrClear, "PyErr_Clear")
    SYM(None, "_Py_NoneStruct") SYM(TypeType, "PyType_Type")
#undef SYM
    /* optional: only used to name the executable to an interpreter this library starts */
    *(void **)(&P.SetProgramName) = dlsym(RTLD_DEFAULT, "Py_SetProgramName");
    *(void **)(&P.DecodeLocale) = dlsym(RTLD_DEFAULT, "Py_DecodeLocale");
    P.ready = ok;
    return ok;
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
        char guess[PATH_MAX + 64] = "";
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
            snprintf(err, errn, "'%s' does not provide the Python C API this FMU uses", lib);
            return -1;
        }
        if (!P.IsInitialized()) {
            if (exe[0] && P.SetProgramName && P.DecodeLocale) {
                wchar_t *w = P.DecodeLocale(exe, NULL);  /* kept for the interpreter's lifetime */
                if (w) P.SetProgramName(w);
            }
            P.InitializeEx(0);          /* no signal handlers in a foreign host */
            P.SaveThread();             /* release the GIL: every FMI call takes it */
        }
        return 0;
    }
    if (!resolve_python_api()) {
        snprintf(err, errn, "the process has Py_IsInitialized but not the rest of the Python C API this FMU uses");
        return -1;
    }
    if (!P.IsInitialized()) {           /* host links libpython but did not start it */
        P.InitializeEx(0);
        P.SaveThread();
    }
    return 0;
}

static int ensure_python(const char *resources, char *err, size_t errn) {
    int rc = 0;
    pthread_mutex_lock(&g_lock);
    if (!g_python_ok) {
        rc = start_python(resources, err, errn);
        if (rc == 0) g_python_ok = 1;
    }
    pthread_mutex_unlock(&g_lock);
    return rc;
}

/* the pending Python exception as text (traceback if the traceback module can format it); clears it */
static void exception_text(char *out, size_t n) {
    PyObject *type = NULL, *value = NULL, *tb = NULL;
    snprintf(out, n, "unknown error");
    P.ErrFetch(&type, &value, &tb);
    if (type == NULL) return;
    P.ErrNormalize(&type, &value, &tb);
    PyObject *mod = P.ImportModule("traceback"), *lines = NULL, *sep = NULL, *text = NULL;
    if (mod != NULL)
        lines = P.CallMethod(mod, "format_exception", "(OOO)", type, value ? value : P.None, tb ? tb : P.None);
    if (lines != NULL) sep = P.UnicodeFromString("");
    if (sep != NULL) text = P.CallMethod(sep, "join", "(O)", lines);
    if (text == NULL) {
        P.ErrClear();
        text = P.Str(value ? value : type);
    }
    const char *u = text ? P.UnicodeAsUTF8(text) : NULL;
    if (u != NULL) {
        snprintf(out, n, "%s", u);
        size_t k = strlen(out);
        while (k > 0 && out[k - 1] == '\n') out[--k] = 0;
    }
    P.ErrClear();
    xdecref(text); xdecref(sep); xdecref(lines); xdecref(mod);
    xdecref(type); xdecref(value); xdecref(tb);
}

static void first_line(const char *path, char *out, size_t n) {
    out[0] = 0;
    FILE *f = fopen(path, "r");
    if (f == NULL) return;
    if (fgets(out, (int)n, f) == NULL) out[0] = 0;
    fclose(f);
    out[strcspn(out, "\r\n \t")] = 0;
}

/* add the resources folder to sys.path once (the slave module and its bundle are imported from it) */
static int put_on_path(const char *resources) {
    PyObject *sys = P.ImportModule("sys"), *path = NULL, *dir = NULL;
    int rc = -1;
    if (sys != NULL) path = P.GetAttrString(sys, "path");
    if (path != NULL) dir = P.UnicodeFromString(resources);
    if (dir != NULL) {
        int has = P.SequenceContains(path, dir);
        if (has == 0) rc = P.ListInsert(path, 0, dir);
        else if (has == 1) rc = 0;
    }
    xdecref(dir); xdecref(path); xdecref(sys);
    return rc;
}

/* The slave class (borrowed; kept for the process): of the classes in the entry module's namespace
   that derive from Fmi2Slave, the one that has Fmi2Slave deepest in its MRO (pythonfmu's rule).
   The module is imported once; later instances reuse the class. GIL held. */
static PyObject *slave_class(const char *resources, char *err, size_t errn) {
    char path[PATH_MAX + 64], module[sizeof g_module];
    snprintf(path, sizeof path, "%s/%s", resources, SLAVE_MODULE_FILE);
    first_line(path, module, sizeof module);
    if (module[0] == 0) {
        snprintf(err, errn, "cannot read the slave module's name from %s", path);
        return NULL;
    }
    if (put_on_path(resources) != 0) {
        exception_text(err, errn);
        return NULL;
    }
    if (g_class != NULL && strcmp(g_module, module) == 0) return g_class;
    PyObject *mod = P.ImportModule(module);
    if (mod == NULL) {
        char why[8192];
        exception_text(why, sizeof why);
        snprintf(err, errn, "importing the slave module %s failed: %s", module, why);
        return NULL;
    }
    PyObject *ns = P.ModuleGetDict(mod), *key, *value, *best = NULL;
    Py_ssize_t pos = 0, depth = 0;
    while (ns != NULL && P.DictNext(ns, &pos, &key, &value)) {
        if (P.IsInstance(value, P.TypeType) != 1) continue;
        PyObject *mro = P.GetAttrString(value, "__mro__");
        Py_ssize_t n = mro ? P.SequenceSize(mro) : -1;
        for (Py_ssize_t i = 1; i < n; i++) {
            PyObject *base = P.SequenceGetItem(mro, i), *name = base ? P.GetAttrString(base, "__name__") : NULL;
            const char *u = name ? P.UnicodeAsUTF8(name) : NULL;
            if (u != NULL && strcmp(u, SLAVE_BASE) == 0 && i > depth) {
                depth = i;
                best = value;
            }
            xdecref(name);
            xdecref(base);
        }
        xdecref(mro);
        P.ErrClear();
    }
    if (best == NULL) {
        snprintf(err, errn, "the slave module %s defines no class derived from %s", module, SLAVE_BASE);
        P.DecRef(mod);
        return NULL;
    }
    P.IncRef(best);       /* held for the process, like the module itself (sys.modules) */
    P.DecRef(mod);
    g_class = best;
    snprintf(g_module, sizeof g_module, "%s", module);
    return g_class;
}

/* hand the messages the slave queued to the importer, then empty the queue. GIL held. */
static void drain(Shim *s) {
    if (s->queue == NULL) return;
    Py_ssize_t n = P.SequenceSize(s->queue);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *m = P.SequenceGetItem(s->queue, i);
        PyObject *st = m ? P.GetAttrString(m, "status") : NULL;
        PyObject *cat = m ? P.GetAttrString(m, "category") : NULL;
        PyObject *msg = m ? P.GetAttrString(m, "msg") : NULL;
        PyObject *msgs = msg ? P.Str(msg) : NULL, *cats = (cat && cat != P.None) ? P.Str(cat) : NULL;
        long status = st ? P.LongAsLong(st) : (long)fmi2Error;
        if (status < fmi2OK || status > fmi2Fatal) status = fmi2Error;  /* also -1: not an int */
        const char *text = msgs ? P.UnicodeAsUTF8(msgs) : NULL, *category = cats ? P.UnicodeAsUTF8(cats) : NULL;
        P.ErrClear();
        emit(s, (fmi2Status)status, category && category[0] ? category : NULL,
             text ? text : "(a log message that is not text)");
        xdecref(cats); xdecref(msgs); xdecref(msg); xdecref(cat); xdecref(st); xdecref(m);
    }
    if (n > 0) P.SequenceDelSlice(s->queue, 0, n);
    P.ErrClear();
}

/* after a call into the slave (GIL held): r is its result (NULL: it raised). The slave's messages go
   to the importer first; an exception is logged with its traceback, the instance marked dead, and
   fmi2Fatal returned. */
static fmi2Status after_call(Shim *s, PyObject *r, const char *fn) {
    if (r == NULL || P.ErrOccurred() != NULL) {
        char why[8192];
        exception_text(why, sizeof why);
        drain(s);
        s->dead = 1;
        slog(s, fmi2Fatal, "%s: the Python slave raised an exception; this instance is unusable (free it and "
             "instantiate again):\n%s", fn, why);
        return fmi2Fatal;
    }
    drain(s);
    return fmi2OK;
}

/* the slave's FMI 2.0 state (its _mode attribute) into buf; "" if it has none (GIL held) */
static void slave_mode(Shim *s, char *buf, size_t n) {
    buf[0] = 0;
    PyObject *m = P.GetAttrString(s->slave, "_mode");
    const char *u = m ? P.UnicodeAsUTF8(m) : NULL;
    if (u != NULL) strlcpy0(buf, u, n);
    xdecref(m);
    P.ErrClear();
}

/* the status of a call: fmi2Error for a call that logged an error but otherwise succeeded */
static fmi2Status finish(Shim *s, fmi2Status st) {
    if ((st == fmi2OK || st == fmi2Warning) && s->worst >= fmi2Error) st = fmi2Error;  /* the slave refused */
    return st;
}

/* Release a slave object (GIL held). A pythonfmu slave is a reference cycle (register_variable stores
   getters and setters that close over the instance and over the variable itself), so dropping the last
   outside reference leaves it, and everything it holds (the plant with its arrays), to Python's cyclic
   garbage collector: freed only at some later full collection, and until then the process keeps the
   memory of every instance freed since the last one (RSS creeping up over hundreds of instances). So
   the cycles are cut first: the attributes of each registered variable (slave.vars) and of the slave
   are cleared, and reference counting frees it all here. Nothing outside uses them any more: the FMU
   states handed out are the slave's own copies. */
static void release_slave(PyObject *obj) {
    if (obj == NULL) return;
    PyObject *d = P.GetAttrString(obj, "__dict__");
    if (d != NULL) {
        PyObject *vars = P.DictGetItemString(d, "vars");   /* borrowed; NULL if d is not a dict */
        PyObject *view = vars ? P.CallMethod(vars, "values", NULL) : NULL;
        PyObject *list = view ? P.SequenceList(view) : NULL;
        Py_ssize_t n = list ? P.SequenceSize(list) : 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *v = P.SequenceGetItem(list, i), *vd = v ? P.GetAttrString(v, "__dict__") : NULL;
            PyObject *r = vd ? P.CallMethod(vd, "clear", NULL) : NULL;
            xdecref(r); xdecref(vd); xdecref(v);
        }
        xdecref(list);
        xdecref(view);
        P.ErrClear();
        PyObject *r = P.CallMethod(d, "clear", NULL);
        xdecref(r);
        P.DecRef(d);
    }
    P.ErrClear();
    P.DecRef(obj);
}

/* a new slave object for s (GIL held); the old one, if any, is released */
static int make_slave(Shim *s, PyObject *cls, char *err, size_t errn) {
    PyObject *args = P.TupleNew(0), *kw = P.DictNew(), *name = P.UnicodeFromString(s->name);
    PyObject *res = P.UnicodeFromString(s->resources), *vis = P.LongFromLong(s->visible ? 1 : 0);
    PyObject *obj = NULL, *queue = NULL;
    if (args && kw && name && res && vis && P.DictSetItemString(kw, "instance_name", name) == 0
        && P.DictSetItemString(kw, "resources", res) == 0 && P.DictSetItemString(kw, "visible", vis) == 0
        && P.DictSetItemString(kw, "logger", P.None) == 0)
        obj = P.Call(cls, args, kw);
    if (obj != NULL) queue = P.CallMethod(obj, "_get_log_queue", NULL);
    xdecref(vis); xdecref(res); xdecref(name); xdecref(kw); xdecref(args);
    if (queue == NULL) {
        char why[8192];
        exception_text(why, sizeof why);
        snprintf(err, errn, "creating the Python slave failed: %s", why);
        xdecref(obj);
        return -1;
    }
    xdecref(s->queue);
    release_slave(s->slave);
    s->slave = obj;
    s->queue = queue;
    return 0;
}

static void free_shim(Shim *s) {
    for (size_t i = 0; i < s->ncat; i++) free(s->cats[i]);
    free(s->cats);
    free(s->resources);
    free(s->name);
    free(s);
}

/* ---- call helpers ---------------------------------------------------------------------------- */
#define BEGIN(fn)                                                                  \
    Shim *s = (Shim *)c;                                                           \
    if (s == NULL) return fmi2Error;                                               \
    s->worst = fmi2OK;                                                             \
    if (s->dead) {                                                                 \
        slog(s, fmi2Error, "%s: instance is unusable after a fatal error", fn);    \
        return fmi2Error;                                                          \
    }                                                                              \
    if (!P.IsInitialized()) {                                                      \
        slog(s, fmi2Error, "%s: the Python interpreter has been finalised", fn);   \
        return fmi2Error;                                                          \
    }

#define CHECK_ARRAYS(fn)                                                           \
    if (nvr > 0 && (vr == NULL || value == NULL)) {                                \
        slog(s, fmi2Error, "%s: NULL array with nvr=%zu", fn, nvr);                \
        return fmi2Error;                                                          \
    }

#define GIL_TAKE int gil_ = P.GILEnsure();
#define GIL_DROP P.GILRelease(gil_);

/* ---- FMI 2.0 functions ----------------------------------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    char err[10240] = "", resources[PATH_MAX];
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
    if (ensure_python(resources, err, sizeof err) != 0) {
        log_to(functions, name, fmi2Error, "fmi2Instantiate: %s", err);
        return NULL;
    }
    Shim *s = calloc(1, sizeof *s);
    if (s == NULL) return NULL;
    if (functions) s->host = *functions;
    s->name = strdup(name);
    s->resources = strdup(resources);
    s->visible = visible == fmi2True;
    s->logging = loggingOn;
    s->last_time = NAN;
    if (s->name == NULL || s->resources == NULL) {
        free_shim(s);
        return NULL;
    }
    GIL_TAKE
    PyObject *cls = slave_class(resources, err, sizeof err);
    int rc = cls != NULL ? make_slave(s, cls, err, sizeof err) : -1;
    if (rc == 0) drain(s);  /* what the constructor logged */
    GIL_DROP
    if (rc != 0) {
        log_to(functions, name, fmi2Fatal, "fmi2Instantiate: %s", err);
        free_shim(s);
        return NULL;
    }
    return s;
}

void fmi2FreeInstance(fmi2Component c) {
    Shim *s = (Shim *)c;
    if (s == NULL) return;
    if (P.IsInitialized()) {  /* (after Py_Finalize the objects are gone with the interpreter) */
        GIL_TAKE
        xdecref(s->strings);
        xdecref(s->queue);
        release_slave(s->slave);
        GIL_DROP
    }
    free_shim(s);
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
    return fmi2OK;  /* the slave keeps queueing everything; the filter is here */
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment")
    GIL_TAKE
    PyObject *stop = stopTimeDefined ? P.FloatFromDouble(stopTime) : (P.IncRef(P.None), P.None);
    PyObject *tol = toleranceDefined ? P.FloatFromDouble(tolerance) : (P.IncRef(P.None), P.None);
    PyObject *r = stop && tol ? P.CallMethod(s->slave, "setup_experiment", "(dOO)", startTime, stop, tol) : NULL;
    xdecref(stop);
    xdecref(tol);
    fmi2Status st = after_call(s, r, "fmi2SetupExperiment");
    xdecref(r);
    GIL_DROP
    return finish(s, st);
}

/* a slave method without arguments whose result is ignored */
static fmi2Status call_noargs(Shim *s, const char *method, const char *fn) {
    GIL_TAKE
    PyObject *r = P.CallMethod(s->slave, method, NULL);
    fmi2Status st = after_call(s, r, fn);
    xdecref(r);
    GIL_DROP
    return finish(s, st);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode")
    return call_noargs(s, "enter_initialization_mode", "fmi2EnterInitializationMode");
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN("fmi2ExitInitializationMode")
    return call_noargs(s, "exit_initialization_mode", "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate")
    return call_noargs(s, "terminate", "fmi2Terminate");
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset")
    char err[10240] = "";
    GIL_TAKE
    PyObject *cls = P.Type(s->slave);  /* a new object of the same class, as at fmi2Instantiate */
    int rc = cls != NULL ? make_slave(s, cls, err, sizeof err) : -1;
    if (cls == NULL) exception_text(err, sizeof err);
    xdecref(cls);
    if (rc == 0) drain(s);
    GIL_DROP
    if (rc != 0) {
        s->dead = 1;
        slog(s, fmi2Fatal, "fmi2Reset: %s; this instance is unusable", err);
        return fmi2Fatal;
    }
    s->last_time = NAN;
    s->terminated = 0;
    return finish(s, fmi2OK);
}

/* a Python list of nvr value references */
static PyObject *vr_list(const fmi2ValueReference vr[], size_t nvr) {
    PyObject *l = P.ListNew((Py_ssize_t)nvr);
    for (size_t i = 0; l != NULL && i < nvr; i++) {
        PyObject *v = P.LongFromUnsignedLong(vr[i]);
        if (v == NULL || P.ListSetItem(l, (Py_ssize_t)i, v) != 0) {
            P.DecRef(l);
            l = NULL;
        }
    }
    return l;
}

/* call the slave's getter; r: its result, a sequence of nvr values (checked) */
static fmi2Status get_values(Shim *s, const char *fn, const char *method, const fmi2ValueReference vr[],
                             size_t nvr, PyObject **out) {
    PyObject *vrs = vr_list(vr, nvr);
    PyObject *r = vrs ? P.CallMethod(s->slave, method, "(O)", vrs) : NULL;
    xdecref(vrs);
    fmi2Status st = after_call(s, r, fn);
    if (st != fmi2OK) {
        xdecref(r);
        return st;
    }
    Py_ssize_t n = P.SequenceSize(r);
    if (n != (Py_ssize_t)nvr) {
        P.ErrClear();
        P.DecRef(r);
        slog(s, fmi2Error, "%s: the slave's %s returned %zd values for %zu value references", fn, method, n, nvr);
        return fmi2Error;
    }
    *out = r;
    return fmi2OK;
}

/* value i of a getter's result as the FMI type (kind: 'r', 'i', 'b'); -1 if it is not one */
static int convert(PyObject *r, size_t i, char kind, void *dst) {
    PyObject *v = P.SequenceGetItem(r, (Py_ssize_t)i);
    int ok = 0;
    if (v != NULL) {
        if (kind == 'r') {
            double d = P.FloatAsDouble(v);
            ok = !(d == -1.0 && P.ErrOccurred());
            ((fmi2Real *)dst)[i] = d;
        } else if (kind == 'i') {
            long l = P.LongAsLong(v);
            ok = !(l == -1 && P.ErrOccurred());
            ((fmi2Integer *)dst)[i] = (fmi2Integer)l;
        } else {
            int t = P.IsTrue(v);
            ok = t >= 0;
            ((fmi2Boolean *)dst)[i] = t > 0 ? fmi2True : fmi2False;
        }
        P.DecRef(v);
    }
    P.ErrClear();
    return ok ? 0 : -1;
}

#define GETTER(T, fn, method, kind)                                                                       \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, T value[]) {                \
        BEGIN(#fn) CHECK_ARRAYS(#fn) if (nvr == 0) return fmi2OK;                                         \
        PyObject *r = NULL;                                                                               \
        int bad = -1;                                                                                     \
        GIL_TAKE                                                                                          \
        fmi2Status st = get_values(s, #fn, method, vr, nvr, &r);                                          \
        if (st == fmi2OK) {                                                                               \
            for (size_t i = 0; i < nvr; i++)                                                              \
                if (convert(r, i, kind, value) != 0 && bad < 0) bad = (int)i;                             \
            P.DecRef(r);                                                                                  \
        }                                                                                                 \
        GIL_DROP                                                                                          \
        if (bad >= 0) {                                                                                   \
            slog(s, fmi2Error, "%s: the value of valueReference %u is not a %s", #fn, vr[bad], #T);       \
            return fmi2Error;                                                                             \
        }                                                                                                 \
        return finish(s, st);                                                                             \
    }
GETTER(fmi2Real, fmi2GetReal, "get_real", 'r')
GETTER(fmi2Integer, fmi2GetInteger, "get_integer", 'i')
GETTER(fmi2Boolean, fmi2GetBoolean, "get_boolean", 'b')

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    BEGIN("fmi2GetString") CHECK_ARRAYS("fmi2GetString") if (nvr == 0) return fmi2OK;
    PyObject *r = NULL, *strs = NULL;
    int bad = -1;
    GIL_TAKE
    fmi2Status st = get_values(s, "fmi2GetString", "get_string", vr, nvr, &r);
    if (st == fmi2OK) {
        strs = P.ListNew((Py_ssize_t)nvr);  /* keeps the strings alive until the next fmi2GetString */
        for (size_t i = 0; strs != NULL && i < nvr; i++) {
            PyObject *v = P.SequenceGetItem(r, (Py_ssize_t)i), *t = v ? P.Str(v) : NULL;
            const char *u = t ? P.UnicodeAsUTF8(t) : NULL;
            if (u == NULL && bad < 0) bad = (int)i;
            value[i] = u ? u : "";
            xdecref(v);
            if (t == NULL || P.ListSetItem(strs, (Py_ssize_t)i, t) != 0) bad = bad < 0 ? (int)i : bad;
        }
        P.ErrClear();
        P.DecRef(r);
        if (strs == NULL) bad = 0;
        xdecref(s->strings);
        s->strings = strs;
    }
    GIL_DROP
    if (bad >= 0) {
        slog(s, fmi2Error, "fmi2GetString: the value of valueReference %u is not text", vr[bad]);
        return fmi2Error;
    }
    return finish(s, st);
}

/* call the slave's setter with a list of values made by mk(i); NULL from mk: refused (no call) */
#define SETTER(T, fn, method, MAKE)                                                                       \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const T value[]) {          \
        BEGIN(#fn) CHECK_ARRAYS(#fn) if (nvr == 0) return fmi2OK;                                         \
        fmi2Status st = fmi2Error;                                                                        \
        int bad = -1;                                                                                     \
        GIL_TAKE                                                                                          \
        PyObject *vrs = vr_list(vr, nvr), *vals = P.ListNew((Py_ssize_t)nvr);                             \
        for (size_t i = 0; vals != NULL && i < nvr; i++) {                                                \
            PyObject *v = MAKE;                                                                           \
            if (v == NULL || P.ListSetItem(vals, (Py_ssize_t)i, v) != 0) {                                \
                bad = (int)i;                                                                             \
                break;                                                                                    \
            }                                                                                             \
        }                                                                                                 \
        P.ErrClear();                                                                                     \
        if (vrs != NULL && vals != NULL && bad < 0) {                                                     \
            PyObject *r = P.CallMethod(s->slave, method, "(OO)", vrs, vals);                              \
            st = after_call(s, r, #fn);                                                                   \
            xdecref(r);                                                                                   \
        } else if (bad < 0) {                                                                             \
            bad = 0;                                                                                      \
        }                                                                                                 \
        xdecref(vals);                                                                                    \
        xdecref(vrs);                                                                                     \
        GIL_DROP                                                                                          \
        if (bad >= 0) {                                                                                   \
            slog(s, fmi2Error, "%s: cannot pass the value for valueReference %u to Python", #fn, vr[bad]); \
            return fmi2Error;                                                                             \
        }                                                                                                 \
        return finish(s, st);                                                                             \
    }
SETTER(fmi2Real, fmi2SetReal, "set_real", P.FloatFromDouble(value[i]))
SETTER(fmi2Integer, fmi2SetInteger, "set_integer", P.LongFromLong(value[i]))
SETTER(fmi2Boolean, fmi2SetBoolean, "set_boolean", P.BoolFromLong(value[i] != fmi2False))
SETTER(fmi2String, fmi2SetString, "set_string",
       value[i] ? P.UnicodeFromString(value[i]) : (P.IncRef(P.None), P.None))

/* ---- FMU states: the slave's state objects themselves, handed out as pointers ----------------- */
/* the slave marks a state it could not make or read as {"__invalid__": reason}: report it. GIL held. */
static int state_invalid(Shim *s, PyObject *st, const char *fn) {
    PyObject *v = P.DictGetItemString(st, "__invalid__");  /* borrowed; NULL for a non-dict too */
    if (v == NULL) {
        P.ErrClear();
        return 0;
    }
    PyObject *t = P.Str(v);
    const char *m = t ? P.UnicodeAsUTF8(t) : NULL;
    slog(s, fmi2Error, "%s: %s", fn, m ? m : "invalid FMU state");
    xdecref(t);
    P.ErrClear();
    return 1;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate")
    if (FMUstate == NULL) {
        slog(s, fmi2Error, "fmi2GetFMUstate: NULL pointer");
        return fmi2Error;
    }
    GIL_TAKE
    PyObject *fresh = P.CallMethod(s->slave, "_get_fmu_state", NULL);
    fmi2Status st = after_call(s, fresh, "fmi2GetFMUstate");
    if (st == fmi2OK && state_invalid(s, fresh, "fmi2GetFMUstate")) st = fmi2Error;
    if (st != fmi2OK) {
        xdecref(fresh);
        fresh = NULL;
    }
    GIL_DROP
    if (fresh == NULL) return st;
    if (*FMUstate != NULL && state_known(*FMUstate, 1)) {  /* "update in place": replace the old copy */
        GIL_TAKE
        P.DecRef((PyObject *)*FMUstate);
        GIL_DROP
    }
    state_add(fresh);
    *FMUstate = fresh;
    return finish(s, st);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate")
    if (FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SetFMUstate: not an FMU state of this FMU (never handed out, or already freed)");
        return fmi2Error;
    }
    char mode[64] = "";
    GIL_TAKE
    PyObject *r = P.CallMethod(s->slave, "_set_fmu_state", "(O)", (PyObject *)FMUstate);
    fmi2Status st = after_call(s, r, "fmi2SetFMUstate");
    xdecref(r);
    if (st == fmi2OK && s->worst < fmi2Error) slave_mode(s, mode, sizeof mode);
    GIL_DROP
    if (mode[0] != 0) s->terminated = strcmp(mode, "stepFailed") == 0;  /* restored: the state's flag */
    return finish(s, st);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate")
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    if (!state_known(*FMUstate, 1)) {
        slog(s, fmi2Error, "fmi2FreeFMUstate: not an FMU state of this FMU (never handed out, or already freed)");
        return fmi2Error;
    }
    GIL_TAKE
    P.DecRef((PyObject *)*FMUstate);
    GIL_DROP
    *FMUstate = NULL;
    return fmi2OK;
}

/* the slave class's _fmu_state_to_bytes(state): a new bytes object, or NULL (status in *st). GIL held. */
static PyObject *state_bytes(Shim *s, fmi2FMUstate state, const char *fn, fmi2Status *st, char **buf,
                             Py_ssize_t *len) {
    PyObject *cls = P.Type(s->slave);
    PyObject *b = cls ? P.CallMethod(cls, "_fmu_state_to_bytes", "(O)", (PyObject *)state) : NULL;
    xdecref(cls);
    *st = after_call(s, b, fn);
    if (*st != fmi2OK) {
        xdecref(b);
        return NULL;
    }
    if (P.BytesAsStringAndSize(b, buf, len) != 0) {
        P.ErrClear();
        P.DecRef(b);
        slog(s, fmi2Error, "%s: the slave's _fmu_state_to_bytes did not return bytes", fn);
        *st = fmi2Error;
        return NULL;
    }
    return b;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize")
    if (size == NULL || FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SerializedFMUstateSize: unknown FMU state or NULL size pointer");
        return fmi2Error;
    }
    fmi2Status st;
    char *buf;
    Py_ssize_t len = 0;
    GIL_TAKE
    PyObject *b = state_bytes(s, FMUstate, "fmi2SerializedFMUstateSize", &st, &buf, &len);
    xdecref(b);
    GIL_DROP
    if (b != NULL) *size = (size_t)len;
    return finish(s, st);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    BEGIN("fmi2SerializeFMUstate")
    if (serializedState == NULL || FMUstate == NULL || !state_known(FMUstate, 0)) {
        slog(s, fmi2Error, "fmi2SerializeFMUstate: unknown FMU state or NULL buffer");
        return fmi2Error;
    }
    fmi2Status st;
    char *buf;
    Py_ssize_t len = 0;
    int small = 0;
    GIL_TAKE
    PyObject *b = state_bytes(s, FMUstate, "fmi2SerializeFMUstate", &st, &buf, &len);
    if (b != NULL) {
        if (size < (size_t)len) small = 1;  /* pythonfmu would have written a truncated state */
        else memcpy(serializedState, buf, (size_t)len);
        P.DecRef(b);
    }
    GIL_DROP
    if (small) {
        slog(s, fmi2Error, "fmi2SerializeFMUstate: buffer of %zu bytes, the state needs %zd", size, len);
        return fmi2Error;
    }
    return finish(s, st);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate")
    if (FMUstate == NULL || serializedState == NULL || size == 0) {
        slog(s, fmi2Error, "fmi2DeSerializeFMUstate: no bytes (NULL or size 0) or NULL state pointer");
        return fmi2Error;
    }
    GIL_TAKE
    PyObject *cls = P.Type(s->slave), *b = P.BytesFromStringAndSize(serializedState, (Py_ssize_t)size);
    PyObject *fresh = cls && b ? P.CallMethod(cls, "_fmu_state_from_bytes", "(O)", b) : NULL;
    xdecref(b);
    xdecref(cls);
    fmi2Status st = after_call(s, fresh, "fmi2DeSerializeFMUstate");
    if (st == fmi2OK && state_invalid(s, fresh, "fmi2DeSerializeFMUstate")) st = fmi2Error;
    if (st != fmi2OK) {
        xdecref(fresh);
        fresh = NULL;
    }
    GIL_DROP
    if (fresh == NULL) return st;
    state_add(fresh);
    *FMUstate = fresh;
    return finish(s, st);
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

/* the status functions this library answers itself: FMI 2.0 allows them in stepComplete,
   stepInProgress, stepFailed and terminated. 0: allowed; else the refusal is logged. */
static int status_refused(Shim *s, const char *fn) {
    char mode[64];
    GIL_TAKE
    slave_mode(s, mode, sizeof mode);
    GIL_DROP
    if (mode[0] == 0 || strcmp(mode, "stepComplete") == 0 || strcmp(mode, "stepFailed") == 0
        || strcmp(mode, "terminated") == 0)
        return 0;
    slog(s, fmi2Error, "%s is not allowed in state %s (FMI 2.0 allows it in stepComplete, stepFailed, terminated)",
         fn, mode);
    return 1;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep")
    (void)noSetFMUStatePriorToCurrentPoint;
    char before[64] = "", mode[64] = "";
    GIL_TAKE
    slave_mode(s, before, sizeof before);  /* a step can fail only from stepComplete */
    PyObject *r = P.CallMethod(s->slave, "do_step", "(dd)", currentCommunicationPoint, communicationStepSize);
    int ok = r != NULL ? P.IsTrue(r) : 0;
    fmi2Status st = after_call(s, ok < 0 ? NULL : r, "fmi2DoStep");
    xdecref(r);
    if (st == fmi2OK && !ok) slave_mode(s, mode, sizeof mode);
    GIL_DROP
    if (st != fmi2OK) return st;
    if (ok) {
        s->last_time = currentCommunicationPoint + communicationStepSize;
        return finish(s, fmi2OK);
    }
    if (mode[0] != 0 && !(strcmp(before, "stepComplete") == 0 && strcmp(mode, "stepFailed") == 0)) {
        /* refused (out of order, also in stepFailed; bad step size): */
        if (s->worst < fmi2Error) slog(s, fmi2Error, "fmi2DoStep: refused by the slave");  /* nothing changed */
        return fmi2Error;
    }
    s->last_time = currentCommunicationPoint;  /* the step failed: Discard, terminated */
    s->terminated = 1;
    return fmi2Discard;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN("fmi2CancelStep")
    slog(s, fmi2Error, "fmi2CancelStep is not supported (doStep is synchronous)");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *value) {
    BEGIN("fmi2GetStatus")
    (void)k; (void)value;
    if (status_refused(s, "fmi2GetStatus")) return fmi2Error;
    return fmi2Discard;  /* no asynchronous doStep: nothing pending */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *value) {
    BEGIN("fmi2GetRealStatus")
    if (value == NULL) return fmi2Error;
    if (status_refused(s, "fmi2GetRealStatus")) return fmi2Error;
    if (k != fmi2LastSuccessfulTime) {
        emit(s, fmi2Discard, NULL, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is available");
        return fmi2Discard;
    }
    *value = s->last_time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *value) {
    BEGIN("fmi2GetIntegerStatus")
    (void)k; (void)value;
    if (status_refused(s, "fmi2GetIntegerStatus")) return fmi2Error;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *value) {
    BEGIN("fmi2GetBooleanStatus")
    if (value == NULL) return fmi2Error;
    if (status_refused(s, "fmi2GetBooleanStatus")) return fmi2Error;
    if (k != fmi2Terminated) {
        emit(s, fmi2Discard, NULL, "fmi2GetBooleanStatus: only fmi2Terminated is available");
        return fmi2Discard;
    }
    *value = s->terminated ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *value) {
    BEGIN("fmi2GetStringStatus")
    (void)k; (void)value;
    if (status_refused(s, "fmi2GetStringStatus")) return fmi2Error;
    return fmi2Discard;
}

/* pythonfmu's export, for hosts that call it as a workaround for pythonfmu's exit crash (cbc_master
   does): nothing to do here, since no pythonfmu binary is loaded */
__attribute__((visibility("default"))) void finalizePythonInterpreter(void) {}
