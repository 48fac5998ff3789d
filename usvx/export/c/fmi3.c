/* FMI 3.0 wrapper of usvx's FMUs: the plant (Co-Simulation and Model Exchange, usvx_model.h) or, with
 * USVX_CS_ONLY, the controller (Co-Simulation, usvx_controller.h). */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "usvx_config.h"
#include USVX_CORE_HEADER /* usvx_model.h (the plant) or usvx_controller.h */

typedef enum { INSTANTIATED, INITIALIZATION, RUNNING, TERMINATED } Phase;
typedef enum { ME, CS } Kind;

typedef struct {
    UsvxModel m;
    Phase phase;
    Kind kind;
    fmi3Boolean logging;
    char *name;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logger;
} Instance;

/* An FMU state: a copy of the model, tagged so that a foreign byte string is refused. */
#define STATE_MAGIC 0x75737678u /* "usvx" */
typedef struct {
    unsigned int magic;
    unsigned int size;
    Phase phase;
    UsvxModel m;
} State;

static void logmsg(Instance *c, fmi3Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (c == NULL || c->logger == NULL) return;
    if (status == fmi3OK && !c->logging) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    c->logger(c->env, status, category, buf);
}

static fmi3Status fail(Instance *c, const char *function, const char *msg) {
    logmsg(c, fmi3Error, "logStatusError", "%s: %s", function, msg);
    return fmi3Error;
}

/* Pass on what the model asked to log (the controller's warnings: bad inputs, fallbacks, a tracking error
 * outside error_max), each message once, with status fmi3Warning; returns status, or fmi3Warning instead of
 * fmi3OK if there was one (the call still gave valid, saturated values: a warning, not an error). */
static fmi3Status flush(Instance *c, fmi3Status status) {
#ifdef USVX_HAS_LOG
    const char *text;
    while (usvx_take_log(&c->m, &text)) {
        logmsg(c, fmi3Warning, "logStatusWarning", "%s", text);
        if (status == fmi3OK) status = fmi3Warning;
    }
#else
    (void)c;
#endif
    return status;
}

#define UNSUPPORTED(name) fail((Instance *)instance, name, "not supported by this FMU")

/* ------------------------------------------------------------------ common functions */
const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories, const fmi3String categories[]) {
    (void)nCategories; (void)categories;
    if (instance == NULL) return fmi3Error;
    ((Instance *)instance)->logging = loggingOn;
    return fmi3OK;
}

static fmi3Instance instantiate(Kind kind, fmi3String instanceName, fmi3String instantiationToken, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment env, fmi3LogMessageCallback logger) {
    Instance tmp, *c;
    memset(&tmp, 0, sizeof(tmp));
    tmp.env = env;
    tmp.logger = logger;
    if (instantiationToken == NULL || strcmp(instantiationToken, USVX_TOKEN) != 0) {
        logmsg(&tmp, fmi3Error, "logStatusError", "wrong instantiationToken %s, expected %s",
               instantiationToken ? instantiationToken : "(null)", USVX_TOKEN);
        return NULL;
    }
    c = (Instance *)calloc(1, sizeof(Instance));
    if (c == NULL) return NULL;
    c->env = env;
    c->logger = logger;
    c->kind = kind;
    c->logging = loggingOn;
    c->name = strdup(instanceName ? instanceName : "");
    c->phase = INSTANTIATED;
    usvx_reset(&c->m);
    return c;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                          fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath; (void)visible;
#ifdef USVX_CS_ONLY
    {
        Instance tmp;
        (void)instanceName; (void)instantiationToken; (void)loggingOn;
        memset(&tmp, 0, sizeof(tmp));
        tmp.env = instanceEnvironment;
        tmp.logger = logMessage;
        logmsg(&tmp, fmi3Error, "logStatusError", "fmi3InstantiateModelExchange: this FMU implements Co-Simulation only");
        return NULL;
    }
#else
    return instantiate(ME, instanceName, instantiationToken, loggingOn, instanceEnvironment, logMessage);
#endif
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                         fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)eventModeUsed; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    return instantiate(CS, instanceName, instantiationToken, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                               fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    Instance tmp;
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    memset(&tmp, 0, sizeof(tmp));
    tmp.env = instanceEnvironment;
    tmp.logger = logMessage;
    logmsg(&tmp, fmi3Error, "logStatusError", "fmi3InstantiateScheduledExecution: Scheduled Execution is not supported");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return;
    free(c->name);
    free(c);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Instance *c = (Instance *)instance;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (c == NULL) return fmi3Error;
    c->m.time = startTime;
    c->phase = INITIALIZATION;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return fmi3Error;
    c->phase = RUNNING;
    c->m.initialized = 1;
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) { return instance ? fmi3OK : fmi3Error; }

fmi3Status fmi3Terminate(fmi3Instance instance) {
    if (instance == NULL) return fmi3Error;
    ((Instance *)instance)->phase = TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return fmi3Error;
    usvx_reset(&c->m);
    c->phase = INSTANTIATED;
    return fmi3OK;
}

/* ---------------------------------------------------------------- getters and setters */
fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    Instance *c = (Instance *)instance;
    const char *msg = "";
    size_t k;
    if (c == NULL) return fmi3Error;
    if (nValues != nValueReferences) return fail(c, "fmi3GetFloat64", "all variables are scalars: nValues must equal nValueReferences");
    for (k = 0; k < nValueReferences; k++)
        if (usvx_get(&c->m, valueReferences[k], &values[k], &msg)) return flush(c, fail(c, "fmi3GetFloat64", msg));
    return flush(c, fmi3OK);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    Instance *c = (Instance *)instance;
    const char *msg = "";
    size_t k;
    if (c == NULL) return fmi3Error;
    if (nValues != nValueReferences) return fail(c, "fmi3SetFloat64", "all variables are scalars: nValues must equal nValueReferences");
    for (k = 0; k < nValueReferences; k++)
        if (usvx_set(&c->m, valueReferences[k], values[k], &msg)) return fail(c, "fmi3SetFloat64", msg);
    return fmi3OK;
}

/* This FMU has Float64 variables only: the other getters and setters accept empty requests. */
#define NO_VARIABLES(function, type, qualifier)                                                                  \
    fmi3Status function(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                        qualifier type values[], size_t nValues) {                                              \
        (void)valueReferences; (void)values; (void)nValues;                                                     \
        return nValueReferences == 0 ? fmi3OK : fail((Instance *)instance, #function, "no variable of this type"); \
    }
NO_VARIABLES(fmi3GetFloat32, fmi3Float32, )
NO_VARIABLES(fmi3GetInt8, fmi3Int8, )
NO_VARIABLES(fmi3GetUInt8, fmi3UInt8, )
NO_VARIABLES(fmi3GetInt16, fmi3Int16, )
NO_VARIABLES(fmi3GetUInt16, fmi3UInt16, )
NO_VARIABLES(fmi3GetInt32, fmi3Int32, )
NO_VARIABLES(fmi3GetUInt32, fmi3UInt32, )
NO_VARIABLES(fmi3GetInt64, fmi3Int64, )
NO_VARIABLES(fmi3GetUInt64, fmi3UInt64, )
NO_VARIABLES(fmi3GetBoolean, fmi3Boolean, )
NO_VARIABLES(fmi3GetString, fmi3String, )
NO_VARIABLES(fmi3SetFloat32, fmi3Float32, const)
NO_VARIABLES(fmi3SetInt8, fmi3Int8, const)
NO_VARIABLES(fmi3SetUInt8, fmi3UInt8, const)
NO_VARIABLES(fmi3SetInt16, fmi3Int16, const)
NO_VARIABLES(fmi3SetUInt16, fmi3UInt16, const)
NO_VARIABLES(fmi3SetInt32, fmi3Int32, const)
NO_VARIABLES(fmi3SetUInt32, fmi3UInt32, const)
NO_VARIABLES(fmi3SetInt64, fmi3Int64, const)
NO_VARIABLES(fmi3SetUInt64, fmi3UInt64, const)
NO_VARIABLES(fmi3SetBoolean, fmi3Boolean, const)
NO_VARIABLES(fmi3SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    return nValueReferences == 0 ? fmi3OK : fail((Instance *)instance, "fmi3GetBinary", "no variable of this type");
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    return nValueReferences == 0 ? fmi3OK : fail((Instance *)instance, "fmi3SetBinary", "no variable of this type");
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Clock values[]) {
    (void)valueReferences; (void)values;
    return nValueReferences == 0 ? fmi3OK : fail((Instance *)instance, "fmi3GetClock", "this FMU has no clocks");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Clock values[]) {
    (void)valueReferences; (void)values;
    return nValueReferences == 0 ? fmi3OK : fail((Instance *)instance, "fmi3SetClock", "this FMU has no clocks");
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference, size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    return UNSUPPORTED("fmi3GetNumberOfVariableDependencies (see ModelStructure)");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent, size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[], size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    return UNSUPPORTED("fmi3GetVariableDependencies (see ModelStructure)");
}

/* ------------------------------------------------------------------------ FMU state */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    Instance *c = (Instance *)instance;
    State *s;
    if (c == NULL || FMUState == NULL) return fmi3Error;
    s = (State *)*FMUState;
    if (s == NULL && (s = (State *)calloc(1, sizeof(State))) == NULL) return fail(c, "fmi3GetFMUState", "out of memory");
    s->magic = STATE_MAGIC;
    s->size = (unsigned int)sizeof(State);
    s->phase = c->phase;
    s->m = c->m;
    *FMUState = s;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    Instance *c = (Instance *)instance;
    const State *s = (const State *)FMUState;
    if (c == NULL) return fmi3Error;
    if (s == NULL || s->magic != STATE_MAGIC || s->size != sizeof(State))
        return fail(c, "fmi3SetFMUState", "not an FMU state of this FMU");
    c->phase = s->phase;
    c->m = s->m;
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    if (instance == NULL || FMUState == NULL) return fmi3Error;
    free(*FMUState);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)instance; (void)FMUState;
    *size = sizeof(State);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    if (FMUState == NULL || size < sizeof(State)) return fail((Instance *)instance, "fmi3SerializeFMUState", "buffer too small");
    memcpy(serializedState, FMUState, sizeof(State));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size, fmi3FMUState *FMUState) {
    State *s;
    if (size != sizeof(State)) return fail((Instance *)instance, "fmi3DeserializeFMUState", "wrong size of the serialized state");
    if ((s = (State *)malloc(sizeof(State))) == NULL) return fmi3Error;
    memcpy(s, serializedState, sizeof(State));
    if (s->magic != STATE_MAGIC || s->size != sizeof(State)) {
        free(s);
        return fail((Instance *)instance, "fmi3DeserializeFMUState", "not a serialized state of this FMU");
    }
    *FMUState = s;
    return fmi3OK;
}

/* ------------------------------------------------------------ unsupported capabilities */
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    return UNSUPPORTED("fmi3GetDirectionalDerivative");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    return UNSUPPORTED("fmi3GetAdjointDerivative");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { return UNSUPPORTED("fmi3EnterConfigurationMode (no structural parameters)"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { return UNSUPPORTED("fmi3ExitConfigurationMode (no structural parameters)"); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    return UNSUPPORTED("fmi3GetIntervalDecimal (no clocks)");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions; (void)qualifiers;
    return UNSUPPORTED("fmi3GetIntervalFraction (no clocks)");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                               fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return UNSUPPORTED("fmi3GetShiftDecimal (no clocks)");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return UNSUPPORTED("fmi3GetShiftFraction (no clocks)");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                  const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    return UNSUPPORTED("fmi3SetIntervalDecimal (no clocks)");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return UNSUPPORTED("fmi3SetIntervalFraction (no clocks)");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                               const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return UNSUPPORTED("fmi3SetShiftDecimal (no clocks)");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return UNSUPPORTED("fmi3SetShiftFraction (no clocks)");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return UNSUPPORTED("fmi3ActivateModelPartition (no Scheduled Execution)");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                                    const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    return UNSUPPORTED("fmi3GetOutputDerivatives (maxOutputDerivativeOrder = 0)");
}

/* ------------------------------------------------------------------ discrete states */
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { return instance ? fmi3OK : fmi3Error; }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate, fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged, fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    if (instance == NULL) return fmi3Error;
    *discreteStatesNeedUpdate = fmi3False;
    *terminateSimulation = fmi3False;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = fmi3False;
    *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return fmi3OK;
}

/* ------------------------------------------------------------------- Model Exchange */
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { return instance ? fmi3OK : fmi3Error; }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    if (instance == NULL) return fmi3Error;
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    if (instance == NULL) return fmi3Error;
    ((Instance *)instance)->m.time = time;
    return fmi3OK;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return fmi3Error;
#ifdef USVX_CS_ONLY
    (void)continuousStates; (void)nContinuousStates;
    return UNSUPPORTED("fmi3SetContinuousStates");
#else
    if (nContinuousStates != 3) return fail(c, "fmi3SetContinuousStates", "this FMU has 3 continuous states");
    memcpy(c->m.eta, continuousStates, 3 * sizeof(double));
#endif
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return fmi3Error;
#ifdef USVX_CS_ONLY
    (void)derivatives; (void)nContinuousStates;
    return UNSUPPORTED("fmi3GetContinuousStateDerivatives");
#else
    if (nContinuousStates != 3) return fail(c, "fmi3GetContinuousStateDerivatives", "this FMU has 3 continuous states");
    usvx_derivatives(&c->m, derivatives);
#endif
    return fmi3OK;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators;
    return nEventIndicators == 0 ? fmi3OK : fail((Instance *)instance, "fmi3GetEventIndicators", "this FMU has no event indicators");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return fmi3Error;
#ifdef USVX_CS_ONLY
    (void)continuousStates; (void)nContinuousStates;
    return UNSUPPORTED("fmi3GetContinuousStates");
#else
    if (nContinuousStates != 3) return fail(c, "fmi3GetContinuousStates", "this FMU has 3 continuous states");
    memcpy(continuousStates, c->m.eta, 3 * sizeof(double));
#endif
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    size_t k;
    if (instance == NULL) return fmi3Error;
    for (k = 0; k < nContinuousStates; k++) nominals[k] = 1.0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    if (instance == NULL) return fmi3Error;
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    if (instance == NULL) return fmi3Error;
#ifdef USVX_CS_ONLY
    *nContinuousStates = 0;
#else
    *nContinuousStates = 3;
#endif
    return fmi3OK;
}

/* --------------------------------------------------------------------- Co-Simulation */
fmi3Status fmi3EnterStepMode(fmi3Instance instance) { return instance ? fmi3OK : fmi3Error; }

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    Instance *c = (Instance *)instance;
    const char *msg = "";
    (void)noSetFMUStatePriorToCurrentPoint;
    if (c == NULL) return fmi3Error;
    if (c->kind != CS) return fail(c, "fmi3DoStep", "the instance was not instantiated for Co-Simulation");
    if (c->phase != RUNNING) return fail(c, "fmi3DoStep", "call fmi3ExitInitializationMode first");
    if (usvx_do_step(&c->m, currentCommunicationPoint, communicationStepSize, &msg)) return flush(c, fail(c, "fmi3DoStep", msg));
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = c->m.time;
    return flush(c, fmi3OK);
}
