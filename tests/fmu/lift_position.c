/* A P position controller of the lift cylinder as a co-simulation FMU: FMI 2.0, or FMI 3.0 with -DFMI3.

   tests/test_fmu.py compiles it with the headers of the fmpy package and packs it with modelDescription
   (lift_position_fmi2.xml / _fmi3.xml). Per communication step, from the position error e = x_ref - x [mm]:
   the DFCU state u = min(63, round(Kp |e|)); e > deadband extends (PA and BT at u), e < -deadband retracts
   (PB and AT at u), otherwise every valve is closed and the boom holds. p_ref, the supply pressure reference
   [MPa], is the parameter p_supply. The FMI functions this file does not define are generated as stubs that
   return an error (the test's build step). */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifdef FMI3
#include "fmi3Functions.h"
#define TOKEN "{5a1c0d52-lift-position-fmi3}"
#else
#include "fmi2Functions.h"
#define TOKEN "{5a1c0d52-lift-position-fmi2}"
#endif

/* value references (the modelDescription's) */
enum { VR_X, VR_X_REF, VR_KP, VR_DEADBAND, VR_P_SUPPLY, VR_U_PA, VR_U_AT, VR_U_PB, VR_U_BT, VR_P_REF, VR_ERROR };

typedef struct {
    double x, x_ref, kp, deadband, p_supply, p_ref, error;
    int u[4];                                   /* DFCU states PA, AT, PB, BT */
} Model;

static void reset(Model *m) {
    memset(m, 0, sizeof(*m));
    m->kp = 1.0;
    m->deadband = 0.5;
    m->p_supply = 10.0;
}

static void update(Model *m) {
    double e = m->x_ref - m->x;
    int u = (int)lround(fmin(63.0, m->kp * fabs(e)));
    memset(m->u, 0, sizeof(m->u));
    if (e > m->deadband) {
        m->u[0] = m->u[3] = u;
    } else if (e < -m->deadband) {
        m->u[2] = m->u[1] = u;
    }
    m->error = e;
    m->p_ref = m->p_supply;
}

static double *real_of(Model *m, unsigned vr) {
    switch (vr) {
    case VR_X: return &m->x;
    case VR_X_REF: return &m->x_ref;
    case VR_KP: return &m->kp;
    case VR_DEADBAND: return &m->deadband;
    case VR_P_SUPPLY: return &m->p_supply;
    case VR_P_REF: return &m->p_ref;
    case VR_ERROR: return &m->error;
    default: return NULL;
    }
}

static int *int_of(Model *m, unsigned vr) {
    return vr >= VR_U_PA && vr <= VR_U_BT ? &m->u[vr - VR_U_PA] : NULL;
}

/* 0 when every value reference is one of the type's */
static int get_reals(Model *m, const unsigned *vr, size_t n, double *v) {
    for (size_t i = 0; i < n; i++) { double *p = real_of(m, vr[i]); if (!p) return 1; v[i] = *p; }
    return 0;
}
static int set_reals(Model *m, const unsigned *vr, size_t n, const double *v) {
    for (size_t i = 0; i < n; i++) { double *p = real_of(m, vr[i]); if (!p) return 1; *p = v[i]; }
    return 0;
}
static int get_ints(Model *m, const unsigned *vr, size_t n, int *v) {
    for (size_t i = 0; i < n; i++) { int *p = int_of(m, vr[i]); if (!p) return 1; v[i] = *p; }
    return 0;
}

static Model *create(const char *token) {
    Model *m;
    if (!token || strcmp(token, TOKEN)) return NULL;
    m = calloc(1, sizeof(Model));
    if (m) reset(m);
    return m;
}

#ifdef FMI3
const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean on, size_t n, const fmi3String categories[]) {
    (void)c; (void)on; (void)n; (void)categories;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String resources,
        fmi3Boolean visible, fmi3Boolean logging, fmi3Boolean eventMode, fmi3Boolean earlyReturn,
        const fmi3ValueReference required[], size_t nRequired, fmi3InstanceEnvironment env,
        fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback intermediate) {
    (void)name; (void)resources; (void)visible; (void)logging; (void)eventMode; (void)earlyReturn;
    (void)required; (void)nRequired; (void)env; (void)log; (void)intermediate;
    return create(token);
}

void fmi3FreeInstance(fmi3Instance c) { free(c); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean tolDefined, fmi3Float64 tol, fmi3Float64 start,
        fmi3Boolean stopDefined, fmi3Float64 stop) {
    (void)c; (void)tolDefined; (void)tol; (void)start; (void)stopDefined; (void)stop;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) { update(c); return fmi3OK; }
fmi3Status fmi3Terminate(fmi3Instance c) { (void)c; return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance c) { reset(c); return fmi3OK; }

fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3Float64 v[], size_t nv) {
    return nv == n && !get_reals(c, vr, n, v) ? fmi3OK : fmi3Error;
}
fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n, const fmi3Float64 v[],
        size_t nv) {
    return nv == n && !set_reals(c, vr, n, v) ? fmi3OK : fmi3Error;
}
fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3Int32 v[], size_t nv) {
    return nv == n && !get_ints(c, vr, n, v) ? fmi3OK : fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
        fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
        fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    update(c);
    *eventHandlingNeeded = *terminateSimulation = *earlyReturn = fmi3False;
    *lastSuccessfulTime = t + h;
    return fmi3OK;
}
#else
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[]) {
    (void)c; (void)on; (void)n; (void)categories;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
        const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean logging) {
    (void)name; (void)resources; (void)functions; (void)visible; (void)logging;
    return type == fmi2CoSimulation ? create(guid) : NULL;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
        fmi2Boolean stopDefined, fmi2Real stop) {
    (void)c; (void)tolDefined; (void)tol; (void)start; (void)stopDefined; (void)stop;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { update(c); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { reset(c); return fmi2OK; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    return get_reals(c, vr, n, v) ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    return set_reals(c, vr, n, v) ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    return get_ints(c, vr, n, v) ? fmi2Error : fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)t; (void)h; (void)noSetFMUStatePriorToCurrentPoint;
    update(c);
    return fmi2OK;
}
#endif
