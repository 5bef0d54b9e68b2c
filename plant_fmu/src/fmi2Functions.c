/* FMI 2.0 interface of the three-tank plant: Co-Simulation and Model Exchange.
 *
 * Calling protocol only: the state machine of the FMI 2.0 standard, value access by
 * reference and the two integrators' entry points. The physics lives in model.c.
 *
 * Model Exchange: the levels are the continuous states. A tank reaching hmax (or a level
 * overshooting 0 or hmax by the integrator's tolerance) is a step event signalled by
 * fmi2CompletedIntegratorStep; fmi2NewDiscreteStates then clips the levels and updates
 * the overflow flag, so the flag only changes at events as FMI requires.
 *
 * Co-Simulation: fmi2DoStep runs model_step() over the communication step with
 * nSubsteps RK4 sub-steps (the same scheme as daemon.model.step) and updates the flag.
 */
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

typedef enum {
    StartAndEnd = 1 << 0,
    Instantiated = 1 << 1,
    InitializationMode = 1 << 2,
    EventMode = 1 << 3,
    ContinuousTimeMode = 1 << 4,
    StepComplete = 1 << 5,
    Terminated = 1 << 6,
    Failed = 1 << 7
} ModelState;

#define ANY_STATE (Instantiated | InitializationMode | EventMode | ContinuousTimeMode | StepComplete | Terminated | Failed)
#define RUNNING (EventMode | ContinuousTimeMode | StepComplete)

/* What fmi2GetFMUstate saves: everything that evolves. */
typedef struct {
    ModelData data;
    double time;
    ModelState state;
    bool parametersChanged;
} Snapshot;

typedef struct {
    char *instanceName;
    fmi2Type type;
    fmi2CallbackFunctions cb;
    bool loggingOn;
    Snapshot s;
} ModelInstance;

static void logMessage(ModelInstance *m, fmi2Status status, const char *category, const char *fmt, ...) {
    if (m == NULL || m->cb.logger == NULL || (status < fmi2Error && !m->loggingOn)) return;
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    /* the message is passed as the format string: no conversion may remain in it */
    for (char *c = buf; *c; c++)
        if (*c == '%') *c = ' ';
    m->cb.logger(m->cb.componentEnvironment, m->instanceName, status, category, buf);
}

static fmi2Status fail(ModelInstance *m, const char *fmt, const char *detail) {
    logMessage(m, fmi2Error, "logStatusError", fmt, detail);
    return fmi2Error;
}

/* Guard every call: a NULL instance or a call in the wrong state is an error. */
static bool invalidState(ModelInstance *m, const char *function, int allowed) {
    if (m == NULL) return true;
    if (m->s.state & allowed) return false;
    logMessage(m, fmi2Error, "logStatusError", "%s must not be called in the current state", function);
    return true;
}

/* Re-check the parameters after one changed (PlantParams' rules). An invalid set puts
 * the instance in the error state: only getters, fmi2Reset and fmi2FreeInstance remain. */
static fmi2Status checkParameters(ModelInstance *m) {
    if (!m->s.parametersChanged) return fmi2OK;
    char msg[400];
    if (model_check_parameters(&m->s.data, msg, sizeof(msg)) != 0) {
        logMessage(m, fmi2Error, "logStatusError", "%s", msg);
        m->s.state = Failed;
        return fmi2Error;
    }
    m->s.parametersChanged = false;
    return fmi2OK;
}

/* Clip the levels and update the overflow flag; returns whether a level changed. */
static bool updateDiscreteState(ModelInstance *m) {
    ModelData *d = &m->s.data;
    const bool clipped = model_clip(&d->p, d->h);
    const bool overflow = model_overflowing(&d->p, d->h);
    if (overflow != d->overflow)
        logMessage(m, fmi2OK, "logEvents", "t=%g: overflow %s", m->s.time, overflow ? "begins" : "ends");
    d->overflow = overflow;
    return clipped;
}

/* ---------------------------------------------------------------- common functions */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetDebugLogging", ANY_STATE)) return fmi2Error;
    for (size_t i = 0; i < nCategories; i++) {
        if (strcmp(categories[i], "logStatusError") != 0 && strcmp(categories[i], "logEvents") != 0)
            return fail(m, "unknown log category '%s' (allowed: logStatusError, logEvents)", categories[i]);
    }
    m->loggingOn = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL) return NULL;
    const char *name = instanceName != NULL ? instanceName : "";
    ModelInstance *m = functions->allocateMemory(1, sizeof(ModelInstance));
    if (m == NULL) return NULL;
    m->instanceName = functions->allocateMemory(strlen(name) + 1, 1);
    if (m->instanceName == NULL) {
        functions->freeMemory(m);
        return NULL;
    }
    strcpy(m->instanceName, name);
    m->type = fmuType;
    m->cb = *functions;
    m->loggingOn = loggingOn;
    if (fmuGUID == NULL || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        fail(m, "wrong GUID '%s': the modelDescription.xml does not belong to this binary",
             fmuGUID != NULL ? fmuGUID : "(null)");
        functions->freeMemory(m->instanceName);
        functions->freeMemory(m);
        return NULL;
    }
    model_set_start_values(&m->s.data);
    m->s.time = 0.0;
    m->s.state = Instantiated;
    m->s.parametersChanged = true;
    return m;
}

void fmi2FreeInstance(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (m == NULL) return;
    fmi2CallbackFreeMemory freeMemory = m->cb.freeMemory;
    freeMemory(m->instanceName);
    freeMemory(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetupExperiment", Instantiated)) return fmi2Error;
    m->s.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2EnterInitializationMode", Instantiated)) return fmi2Error;
    m->s.state = InitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2ExitInitializationMode", InitializationMode)) return fmi2Error;
    m->s.parametersChanged = true;
    if (checkParameters(m) != fmi2OK) return fmi2Error;
    memcpy(m->s.data.h, m->s.data.h_start, sizeof(m->s.data.h));
    updateDiscreteState(m);
    m->s.state = m->type == fmi2ModelExchange ? EventMode : StepComplete;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2Terminate", RUNNING)) return fmi2Error;
    m->s.state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2Reset", ANY_STATE)) return fmi2Error;
    model_set_start_values(&m->s.data);
    m->s.time = 0.0;
    m->s.state = Instantiated;
    m->s.parametersChanged = true;
    return fmi2OK;
}

/* ---------------------------------------------------------------- variable access */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetReal", ANY_STATE)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (model_get_real(&m->s.data, m->s.time, vr[i], &value[i]) != MODEL_OK) {
            logMessage(m, fmi2Error, "logStatusError", "fmi2GetReal: no Real variable has value reference %u", vr[i]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetInteger", ANY_STATE)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        int v;
        if (model_get_integer(&m->s.data, vr[i], &v) != MODEL_OK) {
            logMessage(m, fmi2Error, "logStatusError", "fmi2GetInteger: no Integer variable has value reference %u", vr[i]);
            return fmi2Error;
        }
        value[i] = v;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetBoolean", ANY_STATE)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        bool v;
        if (model_get_boolean(&m->s.data, vr[i], &v) != MODEL_OK) {
            logMessage(m, fmi2Error, "logStatusError", "fmi2GetBoolean: no Boolean variable has value reference %u", vr[i]);
            return fmi2Error;
        }
        value[i] = v ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr;
    (void)value;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetString", ANY_STATE)) return fmi2Error;
    return nvr == 0 ? fmi2OK : fail(m, "%s", "fmi2GetString: the model has no String variables");
}

/* May vr be set now? Fixed parameters only before the end of initialisation; tunable
 * parameters not during continuous-time integration; the input always. */
static bool settableNow(ModelInstance *m, unsigned vr, const char *function) {
    if (vr == vr_u) return true;
    const int allowed = model_is_fixed(vr) ? (Instantiated | InitializationMode)
                                           : (Instantiated | InitializationMode | EventMode | StepComplete);
    if (m->s.state & allowed) return true;
    logMessage(m, fmi2Error, "logStatusError", "%s: value reference %u cannot be set in the current state (%s parameter)",
               function, vr, model_is_fixed(vr) ? "fixed" : "tunable");
    return false;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetReal", Instantiated | InitializationMode | RUNNING)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (!settableNow(m, vr[i], "fmi2SetReal")) return fmi2Error;
        switch (model_set_real(&m->s.data, vr[i], value[i])) {
            case MODEL_OK: break;
            case MODEL_NOT_SETTABLE:
                logMessage(m, fmi2Error, "logStatusError", "fmi2SetReal: value reference %u is computed by the model and cannot be set", vr[i]);
                return fmi2Error;
            default:
                logMessage(m, fmi2Error, "logStatusError", "fmi2SetReal: no Real variable has value reference %u", vr[i]);
                return fmi2Error;
        }
        if (vr[i] != vr_u) m->s.parametersChanged = true;
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetInteger", Instantiated | InitializationMode | RUNNING)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (!settableNow(m, vr[i], "fmi2SetInteger")) return fmi2Error;
        if (model_set_integer(&m->s.data, vr[i], value[i]) != MODEL_OK) {
            logMessage(m, fmi2Error, "logStatusError", "fmi2SetInteger: no Integer variable has value reference %u", vr[i]);
            return fmi2Error;
        }
        m->s.parametersChanged = true;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr;
    (void)value;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetBoolean", Instantiated | InitializationMode | RUNNING)) return fmi2Error;
    return nvr == 0 ? fmi2OK : fail(m, "%s", "fmi2SetBoolean: the only Boolean variable, overflow, is an output");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr;
    (void)value;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetString", Instantiated | InitializationMode | RUNNING)) return fmi2Error;
    return nvr == 0 ? fmi2OK : fail(m, "%s", "fmi2SetString: the model has no String variables");
}

/* ---------------------------------------------------------------- FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetFMUstate", ANY_STATE & ~Failed)) return fmi2Error;
    Snapshot *s = (Snapshot *)*FMUstate;
    if (s == NULL) {
        s = m->cb.allocateMemory(1, sizeof(Snapshot));
        if (s == NULL) return fail(m, "%s", "fmi2GetFMUstate: out of memory");
        *FMUstate = s;
    }
    *s = m->s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetFMUstate", ANY_STATE & ~Failed)) return fmi2Error;
    if (FMUstate == NULL) return fail(m, "%s", "fmi2SetFMUstate: the state is NULL");
    m->s = *(const Snapshot *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ModelInstance *m = (ModelInstance *)c;
    if (m == NULL) return fmi2Error;
    if (FMUstate != NULL && *FMUstate != NULL) {
        m->cb.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    (void)size;
    return fail((ModelInstance *)c, "%s", "FMU state serialization is not supported (canSerializeFMUstate=false)");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    (void)FMUstate;
    (void)serializedState;
    (void)size;
    return fail((ModelInstance *)c, "%s", "FMU state serialization is not supported (canSerializeFMUstate=false)");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    (void)serializedState;
    (void)size;
    (void)FMUstate;
    return fail((ModelInstance *)c, "%s", "FMU state serialization is not supported (canSerializeFMUstate=false)");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return fail((ModelInstance *)c, "%s", "directional derivatives are not provided (providesDirectionalDerivative=false)");
}

/* ---------------------------------------------------------------- Model Exchange */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2EnterEventMode", EventMode | ContinuousTimeMode)) return fmi2Error;
    m->s.state = EventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2NewDiscreteStates", EventMode)) return fmi2Error;
    if (checkParameters(m) != fmi2OK) return fmi2Error;
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = updateDiscreteState(m) ? fmi2True : fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2EnterContinuousTimeMode", EventMode)) return fmi2Error;
    m->s.state = ContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2CompletedIntegratorStep", ContinuousTimeMode)) return fmi2Error;
    const ModelData *d = &m->s.data;
    bool outside = false;
    for (int i = 0; i < NX; i++) outside = outside || d->h[i] < 0.0 || d->h[i] > d->p.hmax;
    *enterEventMode = (outside || model_overflowing(&d->p, d->h) != d->overflow) ? fmi2True : fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetTime", EventMode | ContinuousTimeMode)) return fmi2Error;
    m->s.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2SetContinuousStates", ContinuousTimeMode)) return fmi2Error;
    if (nx != NX) return fail(m, "%s", "fmi2SetContinuousStates: the model has 3 continuous states");
    memcpy(m->s.data.h, x, sizeof(m->s.data.h));
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetDerivatives", InitializationMode | EventMode | ContinuousTimeMode | Terminated))
        return fmi2Error;
    if (nx != NX) return fail(m, "%s", "fmi2GetDerivatives: the model has 3 continuous states");
    model_rhs(&m->s.data.p, m->s.data.h, m->s.data.u, derivatives);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetEventIndicators", InitializationMode | EventMode | ContinuousTimeMode | Terminated))
        return fmi2Error;
    return ni == NZ ? fmi2OK : fail(m, "%s", "fmi2GetEventIndicators: the model has no event indicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetContinuousStates", InitializationMode | EventMode | ContinuousTimeMode | Terminated))
        return fmi2Error;
    if (nx != NX) return fail(m, "%s", "fmi2GetContinuousStates: the model has 3 continuous states");
    memcpy(x, m->s.data.h, sizeof(m->s.data.h));
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetNominalsOfContinuousStates", ANY_STATE & ~Failed)) return fmi2Error;
    if (nx != NX) return fail(m, "%s", "fmi2GetNominalsOfContinuousStates: the model has 3 continuous states");
    for (size_t i = 0; i < nx; i++) x_nominal[i] = m->s.data.p.hmax; /* the natural scale of a level */
    return fmi2OK;
}

/* ---------------------------------------------------------------- Co-Simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail((ModelInstance *)c, "%s", "input derivatives are not supported (canInterpolateInputs=false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail((ModelInstance *)c, "%s", "output derivatives are not provided (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2DoStep", StepComplete)) return fmi2Error;
    if (!(communicationStepSize > 0)) {
        logMessage(m, fmi2Error, "logStatusError", "fmi2DoStep: the communication step size must be > 0, got %g",
                   communicationStepSize);
        return fmi2Error;
    }
    if (checkParameters(m) != fmi2OK) return fmi2Error;
    ModelData *d = &m->s.data;
    model_step(&d->p, d->h, d->u, communicationStepSize, d->nSubsteps);
    m->s.time = currentCommunicationPoint + communicationStepSize;
    updateDiscreteState(m);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return fail((ModelInstance *)c, "%s", "fmi2CancelStep: doStep always completes synchronously");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return fail((ModelInstance *)c, "%s", "fmi2GetStatus: doStep always completes synchronously");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetRealStatus", ANY_STATE)) return fmi2Error;
    if (s != fmi2LastSuccessfulTime) return fail(m, "%s", "fmi2GetRealStatus: only fmi2LastSuccessfulTime is available");
    *value = m->s.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return fail((ModelInstance *)c, "%s", "fmi2GetIntegerStatus: no integer status is defined");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ModelInstance *m = (ModelInstance *)c;
    if (invalidState(m, "fmi2GetBooleanStatus", ANY_STATE)) return fmi2Error;
    if (s != fmi2Terminated) return fail(m, "%s", "fmi2GetBooleanStatus: only fmi2Terminated is available");
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return fail((ModelInstance *)c, "%s", "fmi2GetStringStatus: no string status is defined");
}
