/* FMI 2.0 wrapper of usvx's FMUs: the plant (Co-Simulation and Model Exchange, usvx_model.h) or, with
 * USVX_CS_ONLY, the controller (Co-Simulation, usvx_controller.h). */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "usvx_config.h"
#include USVX_CORE_HEADER /* usvx_model.h (the plant) or usvx_controller.h */

typedef enum { INSTANTIATED, INITIALIZATION, RUNNING, TERMINATED } Phase;

typedef struct {
    UsvxModel m;
    Phase phase;
    fmi2Type type;
    fmi2Boolean logging;
    char *name;
    fmi2CallbackFunctions cb;
} Instance;

/* An FMU state: a copy of the model, tagged so that a foreign byte string is refused. */
#define STATE_MAGIC 0x75737678u /* "usvx" */
typedef struct {
    unsigned int magic;
    unsigned int size;
    Phase phase;
    UsvxModel m;
} State;

static void logmsg(Instance *c, fmi2Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (c == NULL || c->cb.logger == NULL) return;
    if (status == fmi2OK && !c->logging) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    {   /* the message as the format, '%' escaped: loggers that do not format varargs see the text itself */
        char esc[2 * sizeof(buf)];
        size_t i, j;
        for (i = 0, j = 0; buf[i] && j + 2 < sizeof(esc); i++) {
            if (buf[i] == '%') esc[j++] = '%';
            esc[j++] = buf[i];
        }
        esc[j] = '\0';
        c->cb.logger(c->cb.componentEnvironment, c->name, status, category, esc);
    }
}

static fmi2Status unsupported(fmi2Component c, const char *function) {
    logmsg((Instance *)c, fmi2Error, "logStatusError", "%s is not supported by this FMU", function);
    return fmi2Error;
}

static fmi2Status fail(Instance *c, const char *function, const char *msg) {
    logmsg(c, fmi2Error, "logStatusError", "%s: %s", function, msg);
    return fmi2Error;
}

/* Pass on what the model asked to log (the controller's warnings: bad inputs, fallbacks, a tracking error
 * outside error_max), each message once, with status fmi2Warning; returns status, or fmi2Warning instead of
 * fmi2OK if there was one (the call still gave valid, saturated values: a warning, not an error). */
static fmi2Status flush(Instance *c, fmi2Status status) {
#ifdef USVX_HAS_LOG
    const char *text;
    while (usvx_take_log(&c->m, &text)) {
        logmsg(c, fmi2Warning, "logStatusWarning", "%s", text);
        if (status == fmi2OK) status = fmi2Warning;
    }
#else
    (void)c;
#endif
    return status;
}

/* ------------------------------------------------------------------ common functions */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[]) {
    (void)nCategories; (void)categories;
    if (c == NULL) return fmi2Error;
    ((Instance *)c)->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance tmp, *c;
    (void)fmuResourceLocation; (void)visible;
    memset(&tmp, 0, sizeof(tmp));
    if (functions != NULL) tmp.cb = *functions;
    tmp.name = (char *)(instanceName ? instanceName : "");
    if (fmuGUID == NULL || strcmp(fmuGUID, USVX_TOKEN) != 0) {
        logmsg(&tmp, fmi2Error, "logStatusError", "fmi2Instantiate: wrong GUID %s, expected %s",
               fmuGUID ? fmuGUID : "(null)", USVX_TOKEN);
        return NULL;
    }
#ifdef USVX_CS_ONLY
    if (fmuType != fmi2CoSimulation) {
        logmsg(&tmp, fmi2Error, "logStatusError", "fmi2Instantiate: this FMU implements Co-Simulation only");
        return NULL;
    }
#endif
    c = (Instance *)(tmp.cb.allocateMemory ? tmp.cb.allocateMemory(1, sizeof(Instance)) : calloc(1, sizeof(Instance)));
    if (c == NULL) return NULL;
    memset(c, 0, sizeof(*c));
    c->cb = tmp.cb;
    c->name = (char *)(c->cb.allocateMemory ? c->cb.allocateMemory(strlen(tmp.name) + 1, 1) : calloc(strlen(tmp.name) + 1, 1));
    if (c->name) strcpy(c->name, tmp.name);
    c->type = fmuType;
    c->logging = loggingOn;
    c->phase = INSTANTIATED;
    usvx_reset(&c->m);
    return c;
}

static void release(Instance *c, void *p) {
    if (c->cb.freeMemory) c->cb.freeMemory(p); else free(p);
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *i = (Instance *)c;
    if (i == NULL) return;
    if (i->name) release(i, i->name);
    release(i, i);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (c == NULL) return fmi2Error;
    ((Instance *)c)->m.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    if (c == NULL) return fmi2Error;
    ((Instance *)c)->phase = INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *i = (Instance *)c;
    if (i == NULL) return fmi2Error;
    i->phase = RUNNING;
    i->m.initialized = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    if (c == NULL) return fmi2Error;
    ((Instance *)c)->phase = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *i = (Instance *)c;
    if (i == NULL) return fmi2Error;
    usvx_reset(&i->m);
    i->phase = INSTANTIATED;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *i = (Instance *)c;
    const char *msg = "";
    size_t k;
    if (i == NULL) return fmi2Error;
    for (k = 0; k < nvr; k++)
        if (usvx_get(&i->m, vr[k], &value[k], &msg)) return flush(i, fail(i, "fmi2GetReal", msg));
    return flush(i, fmi2OK);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *i = (Instance *)c;
    const char *msg = "";
    size_t k;
    if (i == NULL) return fmi2Error;
    for (k = 0; k < nvr; k++)
        if (usvx_set(&i->m, vr[k], value[k], &msg)) return fail(i, "fmi2SetReal", msg);
    return fmi2OK;
}

/* This FMU has Real variables only. */
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2GetInteger", "this FMU has no Integer variables");
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2GetBoolean", "this FMU has no Boolean variables");
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2GetString", "this FMU has no String variables");
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2SetInteger", "this FMU has no Integer variables");
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2SetBoolean", "this FMU has no Boolean variables");
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : fail((Instance *)c, "fmi2SetString", "this FMU has no String variables");
}

/* ------------------------------------------------------------------------ FMU state */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *i = (Instance *)c;
    State *s;
    if (i == NULL || FMUstate == NULL) return fmi2Error;
    s = (State *)*FMUstate;
    if (s == NULL) {
        s = (State *)(i->cb.allocateMemory ? i->cb.allocateMemory(1, sizeof(State)) : calloc(1, sizeof(State)));
        if (s == NULL) return fail(i, "fmi2GetFMUstate", "out of memory");
    }
    s->magic = STATE_MAGIC;
    s->size = (unsigned int)sizeof(State);
    s->phase = i->phase;
    s->m = i->m;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *i = (Instance *)c;
    const State *s = (const State *)FMUstate;
    if (i == NULL) return fmi2Error;
    if (s == NULL || s->magic != STATE_MAGIC || s->size != sizeof(State))
        return fail(i, "fmi2SetFMUstate", "not an FMU state of this FMU");
    i->phase = s->phase;
    i->m = s->m;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *i = (Instance *)c;
    if (i == NULL || FMUstate == NULL) return fmi2Error;
    if (*FMUstate) release(i, *FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)c; (void)FMUstate;
    *size = sizeof(State);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    if (FMUstate == NULL || size < sizeof(State)) return fail((Instance *)c, "fmi2SerializeFMUstate", "buffer too small");
    memcpy(serializedState, FMUstate, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *FMUstate) {
    State s;
    if (size != sizeof(State)) return fail((Instance *)c, "fmi2DeSerializeFMUstate", "wrong size of the serialized state");
    memcpy(&s, serializedState, sizeof(State));
    if (s.magic != STATE_MAGIC || s.size != sizeof(State))
        return fail((Instance *)c, "fmi2DeSerializeFMUstate", "not a serialized state of this FMU");
    *FMUstate = NULL;
    if (fmi2GetFMUstate(c, FMUstate) != fmi2OK) return fmi2Error;
    memcpy(*FMUstate, &s, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* ------------------------------------------------------------------- Model Exchange */
fmi2Status fmi2EnterEventMode(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    if (c == NULL || info == NULL) return fmi2Error;
    memset(info, 0, sizeof(*info));  /* no discrete states, no time events */
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    if (c == NULL) return fmi2Error;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    if (c == NULL) return fmi2Error;
    ((Instance *)c)->m.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    Instance *i = (Instance *)c;
    if (i == NULL) return fmi2Error;
#ifdef USVX_CS_ONLY
    (void)x; (void)nx;
    return unsupported(c, "fmi2SetContinuousStates (Co-Simulation only)");
#else
    if (nx != 3) return fail(i, "fmi2SetContinuousStates", "this FMU has 3 continuous states");
    memcpy(i->m.eta, x, 3 * sizeof(double));
#endif
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    Instance *i = (Instance *)c;
    if (i == NULL) return fmi2Error;
#ifdef USVX_CS_ONLY
    (void)derivatives; (void)nx;
    return unsupported(c, "fmi2GetDerivatives (Co-Simulation only)");
#else
    if (nx != 3) return fail(i, "fmi2GetDerivatives", "this FMU has 3 continuous states");
    usvx_derivatives(&i->m, derivatives);
#endif
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    return ni == 0 ? fmi2OK : fail((Instance *)c, "fmi2GetEventIndicators", "this FMU has no event indicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    Instance *i = (Instance *)c;
    if (i == NULL) return fmi2Error;
#ifdef USVX_CS_ONLY
    (void)x; (void)nx;
    return unsupported(c, "fmi2GetContinuousStates (Co-Simulation only)");
#else
    if (nx != 3) return fail(i, "fmi2GetContinuousStates", "this FMU has 3 continuous states");
    memcpy(x, i->m.eta, 3 * sizeof(double));
#endif
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    size_t k;
    if (c == NULL) return fmi2Error;
    for (k = 0; k < nx; k++) x_nominal[k] = 1.0;
    return fmi2OK;
}

/* --------------------------------------------------------------------- Co-Simulation */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives (inputs are held constant over a step)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *i = (Instance *)c;
    const char *msg = "";
    (void)noSetFMUStatePriorToCurrentPoint;
    if (i == NULL) return fmi2Error;
    if (i->phase != RUNNING) return fail(i, "fmi2DoStep", "call fmi2ExitInitializationMode first");
    if (usvx_do_step(&i->m, currentCommunicationPoint, communicationStepSize, &msg)) return flush(i, fail(i, "fmi2DoStep", msg));
    return flush(i, fmi2OK);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return unsupported(c, "fmi2CancelStep (fmi2DoStep never returns fmi2Pending)");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStatus (fmi2DoStep is synchronous)");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (c == NULL) return fmi2Error;
    if (s != fmi2LastSuccessfulTime) return unsupported(c, "fmi2GetRealStatus for this status kind");
    *value = ((Instance *)c)->m.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (c == NULL) return fmi2Error;
    if (s != fmi2Terminated) return unsupported(c, "fmi2GetBooleanStatus for this status kind");
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStringStatus");
}
