/*
 * c_oscillator_fmi3.c - the plain-C oscillator of c_oscillator.c as an FMI 3.0 co-simulation FMU.
 *
 * The model code is not repeated here: this file defines COSC_MODEL_ONLY and includes c_oscillator.c,
 * which then compiles only the variable table (c_oscillator_vars.h), value_ok, rhs and integrate. The
 * FMI 3.0 build therefore takes exactly the steps of the FMI 2.0 build (same equations, same RK4
 * sub-steps); what is here is the FMI 3.0 interface:
 *
 *   - co-simulation only (fmi3InstantiateModelExchange and fmi3InstantiateScheduledExecution make no
 *     instance), no event mode (hasEventMode="false": eventModeUsed=true is refused at instantiation),
 *     no early return (fmi3DoStep always completes the step it is asked for, earlyReturn = false);
 *   - the FMI 3.0 state machine (Instantiated, Initialization Mode, Step Mode, Terminated), every call
 *     checked against it; fmi3SetFloat64 checks the standard's causality/variability/initial table for
 *     the current state; rejected calls return fmi3Error, log the reason under "logStatusError" and
 *     leave the instance unchanged;
 *   - Float64 variables only (the table of c_oscillator.c, value reference = position) plus the
 *     independent variable `time` (value reference COSC_N_VARS); every other fmi3Get/Set type accepts
 *     only empty requests;
 *   - FMU state get/set/free/serialize (canGetAndSetFMUState, canSerializeFMUState).
 * No global mutable state; instance memory from calloc/free (FMI 3.0 has no allocator callbacks).
 */
#define COSC_MODEL_ONLY 1
#include "c_oscillator.c"

#include "fmi3Functions.h"

#define VR_time ((fmi3ValueReference)COSC_N_VARS) /* the independent variable */
#define FMI3_VARIANT_TAG 0x300u                  /* or-ed into the serialized variant word */

typedef enum {
    MODE_INSTANTIATED = 1,
    MODE_INIT = 2,
    MODE_STEP = 4,
    MODE_TERMINATED = 8,
    MODE_ERROR = 16
} Mode;

#define ANY_MODE (MODE_INSTANTIATED | MODE_INIT | MODE_STEP | MODE_TERMINATED | MODE_ERROR)

/* the states in which each function may be called (FMI 3.0, co-simulation state machine) */
#define MASK_SetDebugLogging ANY_MODE
#define MASK_EnterInit       MODE_INSTANTIATED
#define MASK_ExitInit        MODE_INIT
#define MASK_Terminate       MODE_STEP
#define MASK_Reset           ANY_MODE
#define MASK_Get             (MODE_INIT | MODE_STEP | MODE_TERMINATED | MODE_ERROR)
#define MASK_Set             (MODE_INSTANTIATED | MODE_INIT | MODE_STEP)
#define MASK_FMUState        ANY_MODE
#define MASK_DoStep          MODE_STEP

enum { CAT_ERROR = 0, N_CATEGORIES = 1 };
static const char *const CATEGORY_NAMES[N_CATEGORIES] = {"logStatusError"};

typedef struct {
    uint32_t magic;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logMessage;
    Mode mode;
    int logCategory[N_CATEGORIES];
    double time;
    double startTime;
    double stopTime;
    int stopTimeDefined;
    double r[COSC_N_VARS];
} Instance;

typedef struct {
    uint32_t magic;
    uint32_t variant;
    Mode mode;
    double time;
    double startTime;
    double stopTime;
    int stopTimeDefined;
    double r[COSC_N_VARS];
} Snapshot;

/* ---------------------------------------------------------------------------------------------- */
/* helpers                                                                                          */
/* ---------------------------------------------------------------------------------------------- */

static void vlog_message(fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage, int on, fmi3Status status,
                         const char *fmt, va_list ap) {
    char buf[512];
    size_t i;
    if (!logMessage || !on) return;
    vsnprintf(buf, sizeof buf, fmt, ap);
    for (i = 0; buf[i] != '\0'; i++) {
        if (buf[i] == '%' || buf[i] == '#') buf[i] = '?';
    }
    logMessage(env, status, CATEGORY_NAMES[CAT_ERROR], buf);
}

static fmi3Status log_error(const Instance *S, const char *fmt, ...) {
    va_list ap;
    if (!S) return fmi3Error;
    va_start(ap, fmt);
    vlog_message(S->env, S->logMessage, S->logCategory[CAT_ERROR], fmi3Error, fmt, ap);
    va_end(ap);
    return fmi3Error;
}

/* before an instance exists */
static void log_early(fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog_message(env, logMessage, 1, fmi3Error, fmt, ap);
    va_end(ap);
}

static const char *mode_name(Mode m) {
    switch (m) {
    case MODE_INSTANTIATED: return "Instantiated";
    case MODE_INIT: return "Initialization Mode";
    case MODE_STEP: return "Step Mode";
    case MODE_TERMINATED: return "Terminated";
    case MODE_ERROR: return "error";
    }
    return "unknown";
}

static Instance *as_instance(fmi3Instance c) {
    Instance *S = (Instance *)c;
    if (!S || S->magic != INSTANCE_MAGIC) return NULL;
    return S;
}

static Instance *enter(fmi3Instance c, int mask, const char *fn) {
    Instance *S = as_instance(c);
    if (!S) return NULL;
    if (!((int)S->mode & mask)) {
        log_error(S, "%s: illegal call sequence (not allowed in state %s)", fn, mode_name(S->mode));
        return NULL;
    }
    return S;
}

static int is_tunable(const CoscVar *v) {
    return v->variability == COSC_VAR_TUNABLE && COSC_TUNABLE;
}

static const char *variability_name(const CoscVar *v) {
    if (v->variability == COSC_VAR_CONTINUOUS) return "continuous";
    return is_tunable(v) ? "tunable" : "fixed";
}

/* the FMI 3.0 table for fmi3Set{VariableType}; NULL when allowed, otherwise the reason */
static const char *set_forbidden(const Instance *S, const CoscVar *v) {
    switch (S->mode) {
    case MODE_INSTANTIATED:
        if (v->causality == COSC_CAUS_INPUT || v->initial == COSC_INIT_EXACT || v->initial == COSC_INIT_APPROX) return NULL;
        return "only variables with initial exact or approx and inputs may be set in Instantiated";
    case MODE_INIT:
        if (v->causality == COSC_CAUS_INPUT || v->initial == COSC_INIT_EXACT) return NULL;
        return "only variables with initial exact and inputs may be set in Initialization Mode";
    case MODE_STEP:
        if (v->causality == COSC_CAUS_INPUT) return NULL;
        if (v->causality == COSC_CAUS_PARAMETER && is_tunable(v)) return NULL;
        if (v->causality == COSC_CAUS_PARAMETER) return "a fixed parameter cannot be set after initialisation";
        return "an output cannot be set after initialisation";
    default:
        return "not settable in this state";
    }
}

static void set_start_values(Instance *S) {
    int i;
    for (i = 0; i < COSC_N_VARS; i++) S->r[i] = COSC_VARS[i].start;
    S->time = 0.0;
    S->startTime = 0.0;
    S->stopTime = 0.0;
    S->stopTimeDefined = 0;
}

static int check_vr_array(const Instance *S, const char *fn, const fmi3ValueReference vr[], size_t nvr,
                          const void *value, size_t nValues, int allow_time) {
    size_t i;
    if (nvr != nValues) {
        log_error(S, "%s: nValues=%lu, expected %lu (scalar variables)", fn, (unsigned long)nValues,
                  (unsigned long)nvr);
        return -1;
    }
    if (nvr == 0) return 0;
    if (!vr || !value) {
        log_error(S, "%s: argument valueReferences or values is NULL", fn);
        return -1;
    }
    for (i = 0; i < nvr; i++) {
        if (allow_time && vr[i] == VR_time) continue;
        if (vr[i] >= (fmi3ValueReference)COSC_N_VARS) {
            log_error(S, "%s: %s value reference %u", fn, vr[i] == VR_time ? "cannot set the independent variable time,"
                      : "unknown", (unsigned)vr[i]);
            return -1;
        }
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------- */
/* common functions                                                                                 */
/* ---------------------------------------------------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    Instance *S = enter(instance, MASK_SetDebugLogging, "fmi3SetDebugLogging");
    size_t i;
    if (!S) return fmi3Error;
    if (nCategories == 0) {
        S->logCategory[CAT_ERROR] = loggingOn ? 1 : 0;
        return fmi3OK;
    }
    if (!categories) return log_error(S, "fmi3SetDebugLogging: argument categories is NULL");
    for (i = 0; i < nCategories; i++) {
        if (!categories[i] || strcmp(categories[i], CATEGORY_NAMES[CAT_ERROR]) != 0)
            return log_error(S, "fmi3SetDebugLogging: unknown log category '%s'", categories[i] ? categories[i] : "(null)");
    }
    S->logCategory[CAT_ERROR] = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    log_early(instanceEnvironment, logMessage, "fmi3InstantiateModelExchange: %s supports co-simulation only",
              COSC_MODEL_IDENTIFIER);
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    log_early(instanceEnvironment, logMessage, "fmi3InstantiateScheduledExecution: %s supports co-simulation only",
              COSC_MODEL_IDENTIFIER);
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance *S;
    (void)resourcePath; /* no resources */
    (void)visible;
    (void)loggingOn; /* errors are always logged; there are no debug-only messages */
    (void)earlyReturnAllowed; /* never returns early */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* providesIntermediateUpdate="false" */
    if (!instanceName || instanceName[0] == '\0') {
        log_early(instanceEnvironment, logMessage, "fmi3InstantiateCoSimulation: instanceName must be a non-empty string");
        return NULL;
    }
    if (!instantiationToken || strcmp(instantiationToken, COSC_GUID) != 0) {
        log_early(instanceEnvironment, logMessage,
                  "fmi3InstantiateCoSimulation: instantiationToken '%s' does not match this binary (%s, %s)",
                  instantiationToken ? instantiationToken : "(null)", COSC_MODEL_IDENTIFIER, COSC_GUID);
        return NULL;
    }
    if (eventModeUsed) {
        log_early(instanceEnvironment, logMessage,
                  "fmi3InstantiateCoSimulation: eventModeUsed=true, but %s has no event mode (hasEventMode=false)",
                  COSC_MODEL_IDENTIFIER);
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        log_early(instanceEnvironment, logMessage,
                  "fmi3InstantiateCoSimulation: %lu required intermediate variables, but %s provides no intermediate "
                  "update", (unsigned long)nRequiredIntermediateVariables, COSC_MODEL_IDENTIFIER);
        return NULL;
    }
    S = (Instance *)calloc(1, sizeof(Instance));
    if (!S) {
        log_early(instanceEnvironment, logMessage, "fmi3InstantiateCoSimulation: out of memory");
        return NULL;
    }
    S->env = instanceEnvironment;
    S->logMessage = logMessage;
    S->logCategory[CAT_ERROR] = 1;
    S->mode = MODE_INSTANTIATED;
    set_start_values(S);
    S->magic = INSTANCE_MAGIC;
    return (fmi3Instance)S;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *S = as_instance(instance);
    if (!S) return;
    S->magic = 0;
    free(S);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Instance *S = enter(instance, MASK_EnterInit, "fmi3EnterInitializationMode");
    (void)toleranceDefined; /* fixed-step integrator: the tolerance is not used */
    (void)tolerance;
    if (!S) return fmi3Error;
    if (!isfinite(startTime))
        return log_error(S, "fmi3EnterInitializationMode: startTime=%g must be finite", startTime);
    if (stopTimeDefined && !(isfinite(stopTime) && stopTime >= startTime))
        return log_error(S, "fmi3EnterInitializationMode: stopTime=%g must be finite and >= startTime=%g", stopTime,
                         startTime);
    S->startTime = startTime;
    S->time = startTime;
    S->stopTimeDefined = stopTimeDefined ? 1 : 0;
    S->stopTime = stopTimeDefined ? stopTime : 0.0;
    S->mode = MODE_INIT;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Instance *S = enter(instance, MASK_ExitInit, "fmi3ExitInitializationMode");
    if (!S) return fmi3Error;
    if (S->r[VR_omega0] * S->r[VR_h_int] > MAX_OMEGA_H) {
        S->mode = MODE_ERROR;
        return log_error(S, "fmi3ExitInitializationMode: omega0*h_int = %g > %g: the internal RK4 step h_int=%g "
                         "does not resolve the oscillation (omega0=%g); instance is in state error (reset or free it)",
                         S->r[VR_omega0] * S->r[VR_h_int], MAX_OMEGA_H, S->r[VR_h_int], S->r[VR_omega0]);
    }
    S->mode = MODE_STEP; /* eventModeUsed=false: straight to Step Mode */
    S->time = S->startTime;
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    Instance *S = as_instance(instance);
    if (!S) return fmi3Error;
    return log_error(S, "fmi3EnterEventMode: illegal call sequence (hasEventMode=false, instantiated with "
                     "eventModeUsed=false)");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    Instance *S = enter(instance, MASK_Terminate, "fmi3Terminate");
    if (!S) return fmi3Error;
    S->mode = MODE_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    Instance *S = enter(instance, MASK_Reset, "fmi3Reset");
    if (!S) return fmi3Error;
    set_start_values(S);
    S->mode = MODE_INSTANTIATED;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* getting and setting values                                                                       */
/* ---------------------------------------------------------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    Instance *S = enter(instance, MASK_Get, "fmi3GetFloat64");
    size_t i;
    if (!S) return fmi3Error;
    if (check_vr_array(S, "fmi3GetFloat64", valueReferences, nValueReferences, values, nValues, 1)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++)
        values[i] = valueReferences[i] == VR_time ? S->time : S->r[valueReferences[i]];
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    Instance *S = enter(instance, MASK_Set, "fmi3SetFloat64");
    size_t i;
    if (!S) return fmi3Error;
    if (check_vr_array(S, "fmi3SetFloat64", valueReferences, nValueReferences, values, nValues, 0)) return fmi3Error;
    /* all values are checked before any is applied: a rejected call changes nothing */
    for (i = 0; i < nValueReferences; i++) {
        const CoscVar *v = &COSC_VARS[valueReferences[i]];
        const char *why = set_forbidden(S, v);
        if (why)
            return log_error(S, "fmi3SetFloat64: cannot set %s (causality %s, variability %s) in state %s: %s", v->name,
                             COSC_CAUSALITY_NAMES[v->causality], variability_name(v), mode_name(S->mode), why);
        if (!value_ok(v, values[i]))
            return log_error(S, "fmi3SetFloat64: %s=%g rejected: must be finite and in [%g, %g]; value kept at %g",
                             v->name, values[i], v->min, v->max, S->r[valueReferences[i]]);
    }
    for (i = 0; i < nValueReferences; i++) S->r[valueReferences[i]] = values[i];
    return fmi3OK;
}

/* no variables of the other types: only empty requests succeed */
static fmi3Status no_such_variables(fmi3Instance c, int mask, const char *fn, const fmi3ValueReference vr[],
                                    size_t nvr) {
    Instance *S = enter(c, mask, fn);
    if (!S) return fmi3Error;
    if (nvr == 0) return fmi3OK;
    if (!vr) return log_error(S, "%s: argument valueReferences is NULL", fn);
    return log_error(S, "%s: unknown value reference %u (this FMU has Float64 variables only)", fn, (unsigned)vr[0]);
}

#define NO_GET(NAME, TYPE)                                                                                      \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                    TYPE values[], size_t nValues) {                                                            \
        (void)values;                                                                                           \
        (void)nValues;                                                                                          \
        return no_such_variables(instance, MASK_Get, #NAME, valueReferences, nValueReferences);                 \
    }
#define NO_SET(NAME, TYPE)                                                                                      \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                    const TYPE values[], size_t nValues) {                                                      \
        (void)values;                                                                                           \
        (void)nValues;                                                                                          \
        return no_such_variables(instance, MASK_Set, #NAME, valueReferences, nValueReferences);                 \
    }

NO_GET(fmi3GetFloat32, fmi3Float32)
NO_GET(fmi3GetInt8, fmi3Int8)
NO_GET(fmi3GetUInt8, fmi3UInt8)
NO_GET(fmi3GetInt16, fmi3Int16)
NO_GET(fmi3GetUInt16, fmi3UInt16)
NO_GET(fmi3GetInt32, fmi3Int32)
NO_GET(fmi3GetUInt32, fmi3UInt32)
NO_GET(fmi3GetInt64, fmi3Int64)
NO_GET(fmi3GetUInt64, fmi3UInt64)
NO_GET(fmi3GetBoolean, fmi3Boolean)
NO_GET(fmi3GetString, fmi3String)
NO_SET(fmi3SetFloat32, fmi3Float32)
NO_SET(fmi3SetInt8, fmi3Int8)
NO_SET(fmi3SetUInt8, fmi3UInt8)
NO_SET(fmi3SetInt16, fmi3Int16)
NO_SET(fmi3SetUInt16, fmi3UInt16)
NO_SET(fmi3SetInt32, fmi3Int32)
NO_SET(fmi3SetUInt32, fmi3UInt32)
NO_SET(fmi3SetInt64, fmi3Int64)
NO_SET(fmi3SetUInt64, fmi3UInt64)
NO_SET(fmi3SetBoolean, fmi3Boolean)
NO_SET(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return no_such_variables(instance, MASK_Get, "fmi3GetBinary", valueReferences, nValueReferences);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return no_such_variables(instance, MASK_Set, "fmi3SetBinary", valueReferences, nValueReferences);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)values;
    return no_such_variables(instance, MASK_Get, "fmi3GetClock", valueReferences, nValueReferences);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)values;
    return no_such_variables(instance, MASK_Set, "fmi3SetClock", valueReferences, nValueReferences);
}

/* ---------------------------------------------------------------------------------------------- */
/* not supported: each logs why and returns fmi3Error                                               */
/* ---------------------------------------------------------------------------------------------- */

static fmi3Status unsupported(fmi3Instance instance, const char *fn, const char *why) {
    Instance *S = as_instance(instance);
    if (!S) return fmi3Error;
    return log_error(S, "%s: not supported (%s)", fn, why);
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies", "providesPerElementDependencies=false");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies", "providesPerElementDependencies=false");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative", "providesDirectionalDerivatives=false");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative", "providesAdjointDerivatives=false");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterConfigurationMode", "no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3ExitConfigurationMode", "no structural parameters");
}

#define NO_CLOCKS "no clocks"

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal", NO_CLOCKS);
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction", NO_CLOCKS);
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal", NO_CLOCKS);
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction", NO_CLOCKS);
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal", NO_CLOCKS);
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction", NO_CLOCKS);
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal", NO_CLOCKS);
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction", NO_CLOCKS);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    return unsupported(instance, "fmi3EvaluateDiscreteStates", "providesEvaluateDiscreteStates=false");
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate;
    (void)terminateSimulation;
    (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged;
    (void)nextEventTimeDefined;
    (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates", "no event mode");
}

#define ME_ONLY "model exchange only; this FMU is co-simulation only"

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterContinuousTimeMode", ME_ONLY);
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep", ME_ONLY);
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return unsupported(instance, "fmi3SetTime", ME_ONLY);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates", ME_ONLY);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives", ME_ONLY);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators;
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators", ME_ONLY);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates", ME_ONLY);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    (void)nominals;
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates", ME_ONLY);
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetNumberOfEventIndicators", ME_ONLY);
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNumberOfContinuousStates", ME_ONLY);
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    Instance *S = as_instance(instance);
    if (!S) return fmi3Error;
    return log_error(S, "fmi3EnterStepMode: illegal call sequence (Step Mode follows fmi3ExitInitializationMode "
                     "directly: no event mode)");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder=0");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference;
    (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition", "scheduled execution; this FMU is co-simulation only");
}

/* ---------------------------------------------------------------------------------------------- */
/* FMU state                                                                                        */
/* ---------------------------------------------------------------------------------------------- */

static Snapshot *as_snapshot(fmi3FMUState s) {
    Snapshot *p = (Snapshot *)s;
    if (!p || p->magic != SNAPSHOT_MAGIC) return NULL;
    return p;
}

static uint32_t this_variant(void) { return (uint32_t)COSC_TUNABLE | FMI3_VARIANT_TAG; }

static int snapshot_invalid(const Snapshot *p, char *why, size_t n) {
    int i;
    if (p->variant != this_variant()) {
        snprintf(why, n, "it was made by another build of this FMU (variant %u)", (unsigned)p->variant);
        return -1;
    }
    if (p->mode != MODE_INSTANTIATED && p->mode != MODE_INIT && p->mode != MODE_STEP && p->mode != MODE_TERMINATED &&
        p->mode != MODE_ERROR) {
        snprintf(why, n, "invalid state-machine mode %d", (int)p->mode);
        return -1;
    }
    if (!isfinite(p->time) || !isfinite(p->startTime) || !isfinite(p->stopTime)) {
        snprintf(why, n, "non-finite time");
        return -1;
    }
    if (p->stopTimeDefined != 0 && p->stopTimeDefined != 1) {
        snprintf(why, n, "invalid stopTimeDefined flag");
        return -1;
    }
    for (i = 0; i < COSC_N_VARS; i++) {
        if (!value_ok(&COSC_VARS[i], p->r[i])) {
            snprintf(why, n, "%s=%g is non-finite or outside [%g, %g]", COSC_VARS[i].name, p->r[i], COSC_VARS[i].min,
                     COSC_VARS[i].max);
            return -1;
        }
    }
    return 0;
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3GetFMUState");
    Snapshot *p;
    if (!S) return fmi3Error;
    if (!FMUState) return log_error(S, "fmi3GetFMUState: argument FMUState is NULL");
    if (*FMUState) { /* a state returned earlier: reuse its memory */
        p = as_snapshot(*FMUState);
        if (!p) return log_error(S, "fmi3GetFMUState: *FMUState is neither NULL nor a state of this FMU");
    } else {
        p = (Snapshot *)calloc(1, sizeof(Snapshot));
        if (!p) return log_error(S, "fmi3GetFMUState: out of memory");
    }
    p->magic = SNAPSHOT_MAGIC;
    p->variant = this_variant();
    p->mode = S->mode;
    p->time = S->time;
    p->startTime = S->startTime;
    p->stopTime = S->stopTime;
    p->stopTimeDefined = S->stopTimeDefined;
    memcpy(p->r, S->r, sizeof p->r);
    *FMUState = (fmi3FMUState)p;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3SetFMUState");
    const Snapshot *p;
    char why[200];
    if (!S) return fmi3Error;
    p = as_snapshot(FMUState);
    if (!p) return log_error(S, "fmi3SetFMUState: argument is not a state of this FMU");
    if (snapshot_invalid(p, why, sizeof why)) return log_error(S, "fmi3SetFMUState: state rejected: %s", why);
    S->mode = p->mode;
    S->time = p->time;
    S->startTime = p->startTime;
    S->stopTime = p->stopTime;
    S->stopTimeDefined = p->stopTimeDefined;
    memcpy(S->r, p->r, sizeof S->r);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3FreeFMUState");
    Snapshot *p;
    if (!S) return fmi3Error;
    if (!FMUState) return log_error(S, "fmi3FreeFMUState: argument FMUState is NULL");
    if (!*FMUState) return fmi3OK;
    p = as_snapshot(*FMUState);
    if (!p) return log_error(S, "fmi3FreeFMUState: argument is not a state of this FMU");
    p->magic = 0;
    free(p);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3SerializedFMUStateSize");
    if (!S) return fmi3Error;
    if (!size) return log_error(S, "fmi3SerializedFMUStateSize: argument size is NULL");
    if (!as_snapshot(FMUState)) return log_error(S, "fmi3SerializedFMUStateSize: argument is not a state of this FMU");
    *size = SERIAL_SIZE;
    return fmi3OK;
}

static void put_u32(fmi3Byte *buf, size_t *at, uint32_t x) {
    memcpy(buf + *at, &x, 4);
    *at += 4;
}

static void put_f64(fmi3Byte *buf, size_t *at, double x) {
    memcpy(buf + *at, &x, 8);
    *at += 8;
}

static uint32_t get_u32(const fmi3Byte *buf, size_t *at) {
    uint32_t x;
    memcpy(&x, buf + *at, 4);
    *at += 4;
    return x;
}

static double get_f64(const fmi3Byte *buf, size_t *at) {
    double x;
    memcpy(&x, buf + *at, 8);
    *at += 8;
    return x;
}

/* the layout of c_oscillator.c (SERIAL_*), with the FMI 3.0 tag in the variant word */
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3SerializeFMUState");
    const Snapshot *p;
    size_t at = 0;
    int i;
    if (!S) return fmi3Error;
    p = as_snapshot(FMUState);
    if (!p) return log_error(S, "fmi3SerializeFMUState: argument is not a state of this FMU");
    if (!serializedState) return log_error(S, "fmi3SerializeFMUState: argument serializedState is NULL");
    if (size != SERIAL_SIZE)
        return log_error(S, "fmi3SerializeFMUState: size=%lu, expected %lu (fmi3SerializedFMUStateSize)",
                         (unsigned long)size, (unsigned long)SERIAL_SIZE);
    put_u32(serializedState, &at, SERIAL_MAGIC);
    put_u32(serializedState, &at, SERIAL_VERSION);
    put_u32(serializedState, &at, (uint32_t)SERIAL_SIZE);
    put_u32(serializedState, &at, p->variant);
    put_u32(serializedState, &at, (uint32_t)p->mode);
    put_u32(serializedState, &at, (uint32_t)p->stopTimeDefined);
    put_f64(serializedState, &at, p->time);
    put_f64(serializedState, &at, p->startTime);
    put_f64(serializedState, &at, p->stopTime);
    for (i = 0; i < COSC_N_VARS; i++) put_f64(serializedState, &at, p->r[i]);
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    Instance *S = enter(instance, MASK_FMUState, "fmi3DeserializeFMUState");
    Snapshot tmp, *p;
    size_t at = 0;
    uint32_t magic, version, declared, m, f;
    char why[200];
    int i;
    if (!S) return fmi3Error;
    if (!FMUState) return log_error(S, "fmi3DeserializeFMUState: argument FMUState is NULL");
    if (!serializedState && size > 0) return log_error(S, "fmi3DeserializeFMUState: argument serializedState is NULL");
    if (size != SERIAL_SIZE)
        return log_error(S, "fmi3DeserializeFMUState: size=%lu, expected %lu", (unsigned long)size,
                         (unsigned long)SERIAL_SIZE);
    magic = get_u32(serializedState, &at);
    version = get_u32(serializedState, &at);
    declared = get_u32(serializedState, &at);
    if (magic != SERIAL_MAGIC) return log_error(S, "fmi3DeserializeFMUState: not a state of this FMU (bad magic number)");
    if (version != SERIAL_VERSION)
        return log_error(S, "fmi3DeserializeFMUState: format version %u, this binary reads version %u", (unsigned)version,
                         (unsigned)SERIAL_VERSION);
    if (declared != (uint32_t)SERIAL_SIZE)
        return log_error(S, "fmi3DeserializeFMUState: declared size %u, expected %lu", (unsigned)declared,
                         (unsigned long)SERIAL_SIZE);
    memset(&tmp, 0, sizeof tmp);
    tmp.magic = SNAPSHOT_MAGIC;
    tmp.variant = get_u32(serializedState, &at);
    m = get_u32(serializedState, &at);
    f = get_u32(serializedState, &at);
    if (m != MODE_INSTANTIATED && m != MODE_INIT && m != MODE_STEP && m != MODE_TERMINATED && m != MODE_ERROR)
        return log_error(S, "fmi3DeserializeFMUState: invalid state-machine mode %u", (unsigned)m);
    if (f > 1u) return log_error(S, "fmi3DeserializeFMUState: invalid stopTimeDefined flag %u", (unsigned)f);
    tmp.mode = (Mode)m;
    tmp.stopTimeDefined = (int)f;
    tmp.time = get_f64(serializedState, &at);
    tmp.startTime = get_f64(serializedState, &at);
    tmp.stopTime = get_f64(serializedState, &at);
    for (i = 0; i < COSC_N_VARS; i++) tmp.r[i] = get_f64(serializedState, &at);
    if (snapshot_invalid(&tmp, why, sizeof why))
        return log_error(S, "fmi3DeserializeFMUState: state rejected: %s", why);
    if (*FMUState) {
        p = as_snapshot(*FMUState);
        if (!p) return log_error(S, "fmi3DeserializeFMUState: *FMUState is neither NULL nor a state of this FMU");
    } else {
        p = (Snapshot *)calloc(1, sizeof(Snapshot));
        if (!p) return log_error(S, "fmi3DeserializeFMUState: out of memory");
    }
    *p = tmp;
    *FMUState = (fmi3FMUState)p;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* co-simulation                                                                                    */
/* ---------------------------------------------------------------------------------------------- */

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Instance *S = enter(instance, MASK_DoStep, "fmi3DoStep");
    const double t = currentCommunicationPoint, h = communicationStepSize;
    double x, v;
    (void)noSetFMUStatePriorToCurrentPoint; /* snapshots are self-contained: nothing to discard */
    if (!S) return fmi3Error;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime)
        return log_error(S, "fmi3DoStep: an output argument (eventHandlingNeeded, terminateSimulation, earlyReturn, "
                         "lastSuccessfulTime) is NULL");
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = S->time;
    if (!(isfinite(h) && h > 0.0))
        return log_error(S, "fmi3DoStep: communicationStepSize=%g must be finite and > 0", h);
    if (!isfinite(t) || fabs(t - S->time) > TIME_EPS * (1.0 + fabs(S->time)))
        return log_error(S, "fmi3DoStep: currentCommunicationPoint=%.17g differs from the FMU's time %.17g", t, S->time);
    if (S->stopTimeDefined && t + h > S->stopTime + TIME_EPS * (1.0 + fabs(S->stopTime)))
        return log_error(S, "fmi3DoStep: step to %.17g goes past stopTime=%.17g", t + h, S->stopTime);
    x = S->r[VR_pos];
    v = S->r[VR_vel];
    if (integrate(S->r, h, &x, &v) != 0)
        return log_error(S, "fmi3DoStep: the state became non-finite in the step from t=%.17g (h=%g, F=%g, eps=%g); "
                         "step rejected, the instance keeps the state at t=%.17g (pos=%g, vel=%g)",
                         t, h, S->r[VR_F], S->r[VR_eps], S->time, S->r[VR_pos], S->r[VR_vel]);
    S->r[VR_pos] = x;
    S->r[VR_vel] = v;
    S->time = t + h;
    *lastSuccessfulTime = S->time;
    return fmi3OK;
}
