/* resEMS digital twin: an FMI 2.0 Co-Simulation FMU (DESIGN.md §3).
 *
 * Per zone an air node and a mass node; inter-zone conductances between air nodes; H_air split
 * between the nodes; ground to the mass node; plug/process, occupant and server heat to the air
 * node; ventilation on the air node; sun split between the nodes; heating and cooling clipped to
 * the zone limits; a battery with charge/discharge efficiency and energy limits; seeded Gaussian
 * sensor noise on the measured (air node) temperature. Time inside the physics is in hours,
 * capacities in kWh/K, powers in kW. Inputs are held constant over a communication step, which
 * is integrated with fixed RK4 steps no longer than max_internal_step_s.
 *
 * Every parameter comes from the building description through modelDescription.xml (written at
 * run time by services/twin/fmu_model.py), so a changed description needs no recompilation.
 * All state lives in TwinState (plain data, no pointers): get/set/serialize FMU state copy it.
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "twin_layout.h"

#define MAXZ TWIN_MAX_ZONES

enum { TWIN_STATE_MAGIC = 0x54574e31 }; /* "TWN1" */

#define ENUM_ENTRY(cname, vr, name, unit, desc) cname,
enum GlobalParam { TWIN_GLOBAL_PARAMS(ENUM_ENTRY) N_GLOBAL_PARAMS };
enum GlobalInput { TWIN_GLOBAL_INPUTS(ENUM_ENTRY) N_GLOBAL_INPUTS };
enum GlobalOutput { TWIN_GLOBAL_OUTPUTS(ENUM_ENTRY) N_GLOBAL_OUTPUTS };
enum ZoneParam { TWIN_ZONE_PARAMS(ENUM_ENTRY) N_ZONE_PARAMS };
enum ZoneInput { TWIN_ZONE_INPUTS(ENUM_ENTRY) N_ZONE_INPUTS };
enum ZoneOutput { TWIN_ZONE_OUTPUTS(ENUM_ENTRY) N_ZONE_OUTPUTS };
enum IntParam { TWIN_INT_PARAMS(ENUM_ENTRY) N_INT_PARAMS };
enum BoolParam { TWIN_BOOL_PARAMS(ENUM_ENTRY) N_BOOL_PARAMS };
#undef ENUM_ENTRY

#define VR_ENTRY(cname, vr, name, unit, desc) vr,
static const fmi2ValueReference GLOBAL_PARAM_VR[] = { TWIN_GLOBAL_PARAMS(VR_ENTRY) };
static const fmi2ValueReference GLOBAL_INPUT_VR[] = { TWIN_GLOBAL_INPUTS(VR_ENTRY) };
static const fmi2ValueReference GLOBAL_OUTPUT_VR[] = { TWIN_GLOBAL_OUTPUTS(VR_ENTRY) };
static const fmi2ValueReference ZONE_PARAM_OFF[] = { TWIN_ZONE_PARAMS(VR_ENTRY) };
static const fmi2ValueReference ZONE_INPUT_OFF[] = { TWIN_ZONE_INPUTS(VR_ENTRY) };
static const fmi2ValueReference ZONE_OUTPUT_OFF[] = { TWIN_ZONE_OUTPUTS(VR_ENTRY) };
static const fmi2ValueReference INT_PARAM_VR[] = { TWIN_INT_PARAMS(VR_ENTRY) };
static const fmi2ValueReference BOOL_PARAM_VR[] = { TWIN_BOOL_PARAMS(VR_ENTRY) };
#undef VR_ENTRY

typedef enum { MODE_INSTANTIATED, MODE_INIT, MODE_STEP, MODE_TERMINATED, MODE_ERROR } Mode;

/* Everything that defines the FMU's behaviour from now on: parameters, inputs, states,
 * last outputs, the noise generator. Plain data, so a memcpy is a complete snapshot. */
typedef struct {
    uint32_t magic;
    uint32_t size;
    int32_t mode;
    int32_t int_param[N_INT_PARAMS];
    int32_t bool_param[N_BOOL_PARAMS];
    int32_t is_server[MAXZ];
    double time_s;
    double gp[N_GLOBAL_PARAMS];
    double gi[N_GLOBAL_INPUTS];
    double go[N_GLOBAL_OUTPUTS];
    double zp[MAXZ][N_ZONE_PARAMS];
    double zi[MAXZ][N_ZONE_INPUTS];
    double zo[MAXZ][N_ZONE_OUTPUTS];
    double beta[MAXZ][MAXZ];
    double theta_air[MAXZ];
    double theta_mass[MAXZ];
    double noise_k[MAXZ];
    double e_bat_kwh;
    uint64_t rng;
} TwinState;

typedef struct {
    fmi2CallbackFunctions cb;
    char *instance_name;
    int logging_on;
    TwinState s;
} Twin;

/* ---------------------------------------------------------------- logging & helpers ---- */

static void twin_log(Twin *t, fmi2Status status, const char *category, const char *fmt, ...) {
    char msg[512];
    va_list ap;
    if (t == NULL || t->cb.logger == NULL) return;
    if (!t->logging_on && status == fmi2OK) return;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    t->cb.logger(t->cb.componentEnvironment, t->instance_name, status, category, "%s", msg);
}

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

static int n_zones(const TwinState *s) { return s->int_param[IP_N_ZONES]; }

/* splitmix64: a small, well-mixed generator whose whole state is one integer. */
static uint64_t rng_next(uint64_t *state) {
    uint64_t z = (*state += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static double rng_uniform_open(uint64_t *state) { /* (0, 1) */
    return ((double)(rng_next(state) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
}

static double rng_gauss(uint64_t *state) { /* Box–Muller, one draw per call */
    const double two_pi = 6.283185307179586;
    double u1 = rng_uniform_open(state), u2 = rng_uniform_open(state);
    return sqrt(-2.0 * log(u1)) * cos(two_pi * u2);
}

static void draw_noise(TwinState *s) {
    int i;
    for (i = 0; i < n_zones(s); i++) {
        s->noise_k[i] = s->gp[P_NOISE_SIGMA_K] > 0 ? s->gp[P_NOISE_SIGMA_K] * rng_gauss(&s->rng) : 0.0;
    }
}

/* ------------------------------------------------------------------------ physics ---- */

/* Heat flows that are constant over a communication step (they depend on inputs only). */
typedef struct {
    double q_heat[MAXZ], q_cool[MAXZ];           /* delivered [kW] */
    double q_internal[MAXZ];                     /* plug + occupants + servers on the air node */
    double q_plug[MAXZ], q_occ[MAXZ], q_server[MAXZ];
    double q_sun_air[MAXZ], q_sun_mass[MAXZ];    /* solar gain split [kW] */
    double h_vent[MAXZ];                         /* ventilation conductance [kW/K] */
    double q_ground_const[MAXZ];                 /* gray-box constant ground loss [kW] */
    double q_chp, q_rad, q_dump, p_chp;
} Forcing;

static void actuators(const TwinState *s, Forcing *f) {
    int i, n = n_zones(s);
    double q_heat_sum = 0.0, available, scale = 1.0;
    f->p_chp = clamp(s->gi[I_P_CHP_KW], 0.0, s->gp[P_P_CHP_MAX_KW]);
    f->q_chp = f->p_chp / s->gp[P_C_CUR];
    for (i = 0; i < n; i++) {
        double hmax = s->is_server[i] ? 0.0 : s->zp[i][ZP_Q_HEAT_MAX];
        f->q_heat[i] = clamp(s->zi[i][ZI_Q_HEAT], 0.0, hmax);
        f->q_cool[i] = clamp(s->zi[i][ZI_Q_COOL], -s->zp[i][ZP_Q_COOL_MAX], 0.0);
        q_heat_sum += f->q_heat[i];
    }
    /* The boilers make up what the CHP does not deliver; beyond their limit heating is cut
     * back in proportion. */
    available = f->q_chp + s->gp[P_Q_RAD_MAX_KW];
    if (q_heat_sum > available && q_heat_sum > 0) {
        scale = available / q_heat_sum;
        for (i = 0; i < n; i++) f->q_heat[i] *= scale;
        q_heat_sum = available;
    }
    /* CHP heat beyond the demand goes to the emergency cooler (Q_heat = Q_rad + Q_chp − Q_dump);
     * beyond the cooler's capacity the CHP is turned down. */
    if (f->q_chp - q_heat_sum > s->gp[P_Q_DUMP_MAX_KW]) {
        f->q_chp = q_heat_sum + s->gp[P_Q_DUMP_MAX_KW];
        f->p_chp = f->q_chp * s->gp[P_C_CUR];
    }
    f->q_rad = q_heat_sum - f->q_chp > 0 ? q_heat_sum - f->q_chp : 0.0;
    f->q_dump = f->q_chp - q_heat_sum > 0 ? f->q_chp - q_heat_sum : 0.0;
}

static void forcing(const TwinState *s, Forcing *f) {
    int i, n = n_zones(s);
    double p_server_sum = 0.0, floor_sum = 0.0, non_server_kw, occ;
    actuators(s, f);
    occ = clamp(s->gi[I_OCCUPANCY], 0.0, 1.0);
    for (i = 0; i < n; i++) {
        if (s->is_server[i]) p_server_sum += -s->zi[i][ZI_P_SERVER] > 0 ? -s->zi[i][ZI_P_SERVER] : 0.0;
        else floor_sum += s->zp[i][ZP_FLOOR];
    }
    non_server_kw = -s->gi[I_P_DEM_KW] - p_server_sum;
    if (non_server_kw < 0) non_server_kw = 0;
    for (i = 0; i < n; i++) {
        double sun = s->zp[i][ZP_WINDOWS] * s->gp[P_WINDOW_G_VALUE]
                     * (s->zi[i][ZI_IRR_FACADE] > 0 ? s->zi[i][ZI_IRR_FACADE] : 0.0) / 1000.0;
        double share_air = s->bool_param[BP_MASS_NODE] ? s->gp[P_SUN_SHARE_AIR] : 1.0;
        f->q_sun_air[i] = share_air * sun;
        f->q_sun_mass[i] = (1.0 - share_air) * sun;
        f->q_plug[i] = f->q_occ[i] = f->q_server[i] = 0.0;
        f->h_vent[i] = 0.0;
        if (s->is_server[i]) {
            f->q_server[i] = s->bool_param[BP_SERVER_METERED]
                                 ? (-s->zi[i][ZI_P_SERVER] > 0 ? -s->zi[i][ZI_P_SERVER] : 0.0)
                                 : s->zp[i][ZP_SERVER_MEAN];
        } else {
            if (floor_sum > 0)
                f->q_plug[i] = s->gp[P_PLUG_HEAT_FRACTION] * non_server_kw * s->zp[i][ZP_FLOOR] / floor_sum;
            f->q_occ[i] = s->gp[P_PERSON_SENSIBLE_KW] * s->zp[i][ZP_PERSONS_PER_M2] * s->zp[i][ZP_FLOOR] * occ;
            f->h_vent[i] = s->gp[P_VENTILATION_FACTOR] * s->zp[i][ZP_H_AIR] * occ;
        }
        f->q_internal[i] = f->q_plug[i] + f->q_occ[i] + f->q_server[i];
        f->q_ground_const[i] = s->zp[i][ZP_H_GROUND]
                               * (s->gp[P_THETA_GROUND_MEAN_DEGC] - s->gp[P_THETA_SET_DEGC]);
    }
}

static double ground_flow(const TwinState *s, const Forcing *f, int i, double theta_node) {
    if (!s->bool_param[BP_GROUND_SEASONAL]) return f->q_ground_const[i];
    return s->zp[i][ZP_H_GROUND] * (s->gi[I_THETA_GROUND_DEGC] - theta_node);
}

/* d(theta)/dt [K/h] for air (ta) and mass (tm) temperatures. */
static void derivatives(const TwinState *s, const Forcing *f, const double *ta, const double *tm,
                        double *dta, double *dtm) {
    int i, j, n = n_zones(s);
    int two_nodes = s->bool_param[BP_MASS_NODE];
    double theta_amb = s->gi[I_THETA_AIR_DEGC];
    double share = s->gp[P_H_AIR_SHARE_AIR];
    for (i = 0; i < n; i++) {
        double c = s->zp[i][ZP_C_TH], h_air = s->zp[i][ZP_H_AIR];
        /* heating, cooling and the servers' heat reach air and mass by the same share, so a
         * server room's cooling and its servers' heat meet in the same node */
        double q_hvac = f->q_heat[i] + f->q_cool[i] + f->q_server[i];
        double hvac_air = two_nodes ? s->gp[P_HVAC_SHARE_AIR] : 1.0;
        double q_air = hvac_air * q_hvac + f->q_plug[i] + f->q_occ[i] + f->q_sun_air[i]
                       + f->h_vent[i] * (theta_amb - ta[i]);
        for (j = 0; j < n; j++) {
            if (j != i) q_air += s->beta[i][j] * (ta[j] - ta[i]);
        }
        if (two_nodes) {
            double alpha = s->zp[i][ZP_AIR_FRACTION];
            double c_air = alpha * c, c_mass = (1.0 - alpha) * c;
            double h_am = c_air * c_mass / (c * s->gp[P_AIR_MASS_TAU_H]);
            double q_mass = (1.0 - share) * h_air * (theta_amb - tm[i])
                            + ground_flow(s, f, i, tm[i]) + f->q_sun_mass[i]
                            + (1.0 - hvac_air) * q_hvac;
            q_air += share * h_air * (theta_amb - ta[i]) + h_am * (tm[i] - ta[i]);
            q_mass += h_am * (ta[i] - tm[i]);
            dta[i] = q_air / c_air;
            dtm[i] = q_mass / c_mass;
        } else {
            q_air += h_air * (theta_amb - ta[i]) + ground_flow(s, f, i, ta[i]) + f->q_sun_mass[i];
            dta[i] = q_air / c;
            dtm[i] = dta[i];
        }
    }
}

static void rk4_step(const TwinState *s, const Forcing *f, double *ta, double *tm, double h_h) {
    int i, n = n_zones(s);
    double k1a[MAXZ], k1m[MAXZ], k2a[MAXZ], k2m[MAXZ], k3a[MAXZ], k3m[MAXZ], k4a[MAXZ], k4m[MAXZ];
    double xa[MAXZ], xm[MAXZ];
    derivatives(s, f, ta, tm, k1a, k1m);
    for (i = 0; i < n; i++) { xa[i] = ta[i] + 0.5 * h_h * k1a[i]; xm[i] = tm[i] + 0.5 * h_h * k1m[i]; }
    derivatives(s, f, xa, xm, k2a, k2m);
    for (i = 0; i < n; i++) { xa[i] = ta[i] + 0.5 * h_h * k2a[i]; xm[i] = tm[i] + 0.5 * h_h * k2m[i]; }
    derivatives(s, f, xa, xm, k3a, k3m);
    for (i = 0; i < n; i++) { xa[i] = ta[i] + h_h * k3a[i]; xm[i] = tm[i] + h_h * k3m[i]; }
    derivatives(s, f, xa, xm, k4a, k4m);
    for (i = 0; i < n; i++) {
        ta[i] += h_h / 6.0 * (k1a[i] + 2.0 * k2a[i] + 2.0 * k3a[i] + k4a[i]);
        tm[i] += h_h / 6.0 * (k1m[i] + 2.0 * k2m[i] + 2.0 * k3m[i] + k4m[i]);
    }
}

/* Battery over a step of dt_h hours: power clipped to ±p_bat_max, energy to [E_min, E_max]
 * (the power is reduced so that the energy lands on the limit). Returns the delivered power. */
static double battery_step(TwinState *s, double dt_h) {
    double p = clamp(s->gi[I_P_BAT_KW], -s->gp[P_P_BAT_MAX_KW], s->gp[P_P_BAT_MAX_KW]);
    double e = s->e_bat_kwh, eta_c = s->gp[P_ETA_BAT_CHARGE], eta_d = s->gp[P_ETA_BAT_DISCHARGE];
    double e_max = s->gp[P_E_BAT_MAX_KWH], e_min = s->gp[P_E_BAT_MIN_KWH];
    if (dt_h <= 0) return 0.0;
    if (p > 0) {
        if (e + eta_c * p * dt_h > e_max) p = (e_max - e) / (eta_c * dt_h);
        if (p < 0) p = 0;
        s->e_bat_kwh = e + eta_c * p * dt_h;
    } else if (p < 0) {
        if (e + p * dt_h / eta_d < e_min) p = (e_min - e) * eta_d / dt_h;
        if (p > 0) p = 0;
        s->e_bat_kwh = e + p * dt_h / eta_d;
    }
    return p;
}

static void write_outputs(TwinState *s, const Forcing *f, double p_bat) {
    int i, n = n_zones(s);
    double q_heat = 0, q_cool = 0, q_plug = 0, q_occ = 0, q_sun = 0, q_ground = 0, q_server = 0;
    for (i = 0; i < n; i++) {
        double qg = 0.0;
        if (f != NULL) {
            qg = ground_flow(s, f, i, s->bool_param[BP_MASS_NODE] ? s->theta_mass[i] : s->theta_air[i]);
            s->zo[i][ZO_Q_HEAT] = f->q_heat[i];
            s->zo[i][ZO_Q_COOL] = f->q_cool[i];
            s->zo[i][ZO_Q_INTERNAL] = f->q_internal[i];
            s->zo[i][ZO_Q_SUN] = f->q_sun_air[i] + f->q_sun_mass[i];
            q_heat += f->q_heat[i]; q_cool += f->q_cool[i]; q_plug += f->q_plug[i];
            q_occ += f->q_occ[i]; q_sun += f->q_sun_air[i] + f->q_sun_mass[i];
            q_server += f->q_server[i];
        } else {
            s->zo[i][ZO_Q_HEAT] = s->zo[i][ZO_Q_COOL] = s->zo[i][ZO_Q_INTERNAL] = s->zo[i][ZO_Q_SUN] = 0.0;
        }
        s->zo[i][ZO_Q_GROUND] = qg;
        q_ground += qg;
        s->zo[i][ZO_THETA_AIR] = s->theta_air[i];
        s->zo[i][ZO_THETA_MASS] = s->theta_mass[i];
        s->zo[i][ZO_THETA_MEAS] = s->theta_air[i] + s->noise_k[i];
    }
    s->go[O_E_BAT_KWH] = s->e_bat_kwh;
    s->go[O_P_BAT_KW] = p_bat;
    s->go[O_P_CHP_KW] = f ? f->p_chp : 0.0;
    s->go[O_Q_CHP_KW] = f ? f->q_chp : 0.0;
    s->go[O_Q_RAD_KW] = f ? f->q_rad : 0.0;
    s->go[O_Q_DUMP_KW] = f ? f->q_dump : 0.0;
    s->go[O_Q_HEAT_TOTAL_KW] = q_heat;
    s->go[O_Q_COOL_TOTAL_KW] = q_cool;
    s->go[O_Q_PLUG_TOTAL_KW] = q_plug;
    s->go[O_Q_OCCUPANTS_TOTAL_KW] = q_occ;
    s->go[O_Q_SUN_TOTAL_KW] = q_sun;
    s->go[O_Q_GROUND_TOTAL_KW] = q_ground;
    s->go[O_Q_SERVER_TOTAL_KW] = q_server;
    /* DESIGN §2.2 balance: 0 = P_grid − P_bat + P_chp + Q_cool/ε_c + P_dem + P_pv */
    s->go[O_P_GRID_KW] = f ? p_bat - f->p_chp - q_cool / s->gp[P_EER_COOLING]
                                 - s->gi[I_P_DEM_KW] - s->gi[I_P_PV_KW]
                           : 0.0;
}

/* ------------------------------------------------------------ value references ---- */

typedef enum { SLOT_NONE, SLOT_PARAM, SLOT_INPUT, SLOT_OUTPUT } SlotKind;

static double *real_slot(TwinState *s, fmi2ValueReference vr, SlotKind *kind) {
    int k;
    *kind = SLOT_NONE;
    for (k = 0; k < N_GLOBAL_PARAMS; k++) if (GLOBAL_PARAM_VR[k] == vr) { *kind = SLOT_PARAM; return &s->gp[k]; }
    for (k = 0; k < N_GLOBAL_INPUTS; k++) if (GLOBAL_INPUT_VR[k] == vr) { *kind = SLOT_INPUT; return &s->gi[k]; }
    for (k = 0; k < N_GLOBAL_OUTPUTS; k++) if (GLOBAL_OUTPUT_VR[k] == vr) { *kind = SLOT_OUTPUT; return &s->go[k]; }
    if (vr >= TWIN_VR_BETA_BASE && vr < TWIN_VR_BETA_BASE + MAXZ * MAXZ) {
        unsigned idx = vr - TWIN_VR_BETA_BASE;
        *kind = SLOT_PARAM;
        return &s->beta[idx / MAXZ][idx % MAXZ];
    }
    if (vr >= TWIN_VR_ZONE_BASE && vr < TWIN_VR_ZONE_BASE + MAXZ * TWIN_VR_ZONE_STRIDE) {
        unsigned zone = (vr - TWIN_VR_ZONE_BASE) / TWIN_VR_ZONE_STRIDE;
        unsigned off = (vr - TWIN_VR_ZONE_BASE) % TWIN_VR_ZONE_STRIDE;
        for (k = 0; k < N_ZONE_PARAMS; k++) if (ZONE_PARAM_OFF[k] == off) { *kind = SLOT_PARAM; return &s->zp[zone][k]; }
        for (k = 0; k < N_ZONE_INPUTS; k++) if (ZONE_INPUT_OFF[k] == off) { *kind = SLOT_INPUT; return &s->zi[zone][k]; }
        for (k = 0; k < N_ZONE_OUTPUTS; k++) if (ZONE_OUTPUT_OFF[k] == off) { *kind = SLOT_OUTPUT; return &s->zo[zone][k]; }
    }
    return NULL;
}

static int32_t *int_slot(TwinState *s, fmi2ValueReference vr) {
    int k;
    for (k = 0; k < N_INT_PARAMS; k++) if (INT_PARAM_VR[k] == vr) return &s->int_param[k];
    return NULL;
}

static int32_t *bool_slot(TwinState *s, fmi2ValueReference vr) {
    int k;
    for (k = 0; k < N_BOOL_PARAMS; k++) if (BOOL_PARAM_VR[k] == vr) return &s->bool_param[k];
    if (vr >= TWIN_VR_ZONE_BASE && vr < TWIN_VR_ZONE_BASE + MAXZ) return &s->is_server[vr - TWIN_VR_ZONE_BASE];
    return NULL;
}

static int params_settable(const TwinState *s) {
    return s->mode == MODE_INSTANTIATED || s->mode == MODE_INIT;
}

/* ------------------------------------------------------------------ FMI 2.0 API ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)nCategories; (void)categories;
    ((Twin *)c)->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

static void set_defaults(TwinState *s) {
    memset(s, 0, sizeof *s);
    s->magic = TWIN_STATE_MAGIC;
    s->size = (uint32_t)sizeof *s;
    s->mode = MODE_INSTANTIATED;
    s->int_param[IP_N_ZONES] = 1;
    s->bool_param[BP_MASS_NODE] = 1;
    s->bool_param[BP_GROUND_SEASONAL] = 1;
    s->bool_param[BP_SERVER_METERED] = 1;
    s->gp[P_AIR_MASS_TAU_H] = 2.0;
    s->gp[P_H_AIR_SHARE_AIR] = 0.4;
    s->gp[P_MAX_INTERNAL_STEP_S] = 60.0;
    s->gp[P_C_CUR] = 1.0;
    s->gp[P_EER_COOLING] = 1.0;
    s->gp[P_ETA_BAT_CHARGE] = 1.0;
    s->gp[P_ETA_BAT_DISCHARGE] = 1.0;
    s->gp[P_THETA_SET_DEGC] = 22.0;
    for (int i = 0; i < MAXZ; i++) { s->zp[i][ZP_C_TH] = 1.0; s->zp[i][ZP_AIR_FRACTION] = 0.2; }
}

/* FMI 2 requires the FMU's initial values to equal the start values of modelDescription.xml.
 * Those come from the building description, so the assembler writes them to
 * resources/start_values.txt ("R|I|B <value reference> <value>" per line) and they are
 * applied here; an importer that sets no parameter gets the building's values. */
static void percent_decode(char *s) {
    char *o = s;
    for (; *s; s++, o++) {
        if (s[0] == '%' && s[1] && s[2]) {
            char hex[3] = { s[1], s[2], 0 };
            *o = (char)strtol(hex, NULL, 16);
            s += 2;
        } else {
            *o = *s;
        }
    }
    *o = 0;
}

static void load_start_values(TwinState *s, const char *resource_uri) {
    char path[4096], line[256];
    const char *p = resource_uri;
    FILE *f;
    if (p == NULL) return;
    if (strncmp(p, "file://", 7) == 0) p += 7;
    if (strncmp(p, "localhost/", 10) == 0) p += 9;
    if (snprintf(path, sizeof path, "%s/start_values.txt", p) >= (int)sizeof path) return;
    percent_decode(path);
    f = fopen(path, "r");
    if (f == NULL) return;
    while (fgets(line, sizeof line, f) != NULL) {
        char kind;
        unsigned vr;
        double value;
        SlotKind slot_kind;
        if (sscanf(line, " %c %u %lf", &kind, &vr, &value) != 3) continue;
        if (kind == 'R') {
            double *slot = real_slot(s, vr, &slot_kind);
            if (slot == NULL || slot_kind == SLOT_OUTPUT) continue;
            if (vr >= TWIN_VR_BETA_BASE && vr < TWIN_VR_BETA_BASE + MAXZ * MAXZ) {
                unsigned idx = vr - TWIN_VR_BETA_BASE;
                s->beta[idx / MAXZ][idx % MAXZ] = value;
                s->beta[idx % MAXZ][idx / MAXZ] = value;
            } else {
                *slot = value;
            }
        } else if (kind == 'I') {
            int32_t *slot = int_slot(s, vr);
            if (slot != NULL) *slot = (int32_t)value;
        } else if (kind == 'B') {
            int32_t *slot = bool_slot(s, vr);
            if (slot != NULL) *slot = value != 0.0;
        }
    }
    fclose(f);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Twin *t;
    (void)fmuGUID; (void)visible;
    if (functions == NULL || fmuType != fmi2CoSimulation) return NULL;
    t = (Twin *)calloc(1, sizeof(Twin));
    if (t == NULL) return NULL;
    t->cb = *functions;
    t->instance_name = (char *)malloc(strlen(instanceName ? instanceName : "twin") + 1);
    if (t->instance_name == NULL) { free(t); return NULL; }
    strcpy(t->instance_name, instanceName ? instanceName : "twin");
    t->logging_on = loggingOn ? 1 : 0;
    set_defaults(&t->s);
    load_start_values(&t->s, fmuResourceLocation);
    return t;
}

void fmi2FreeInstance(fmi2Component c) {
    Twin *t = (Twin *)c;
    if (t == NULL) return;
    free(t->instance_name);
    free(t);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Twin *t = (Twin *)c;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (t->s.mode != MODE_INSTANTIATED) return fmi2Error;
    t->s.time_s = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Twin *t = (Twin *)c;
    if (t->s.mode != MODE_INSTANTIATED) return fmi2Error;
    t->s.mode = MODE_INIT;
    return fmi2OK;
}

static fmi2Status check_parameters(Twin *t) {
    TwinState *s = &t->s;
    int i, n = n_zones(s);
    if (n < 1 || n > MAXZ) {
        twin_log(t, fmi2Error, "logStatusError", "n_zones = %d must lie in 1..%d", n, MAXZ);
        return fmi2Error;
    }
    if (!(s->gp[P_AIR_MASS_TAU_H] > 0) || !(s->gp[P_C_CUR] > 0) || !(s->gp[P_EER_COOLING] > 0)
        || !(s->gp[P_ETA_BAT_CHARGE] > 0) || !(s->gp[P_ETA_BAT_DISCHARGE] > 0)
        || !(s->gp[P_MAX_INTERNAL_STEP_S] > 0)) {
        twin_log(t, fmi2Error, "logStatusError",
                 "air_mass_time_constant_h, c_cur, eer_cooling, battery efficiencies and max_internal_step_s must be > 0");
        return fmi2Error;
    }
    for (i = 0; i < n; i++) {
        double a = s->zp[i][ZP_AIR_FRACTION];
        if (!(s->zp[i][ZP_C_TH] > 0) || !(a > 0 && a < 1)) {
            twin_log(t, fmi2Error, "logStatusError", "zone %d: need c_th_kwh_per_k > 0 and 0 < air_fraction < 1", i + 1);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Twin *t = (Twin *)c;
    TwinState *s = &t->s;
    int i;
    if (s->mode != MODE_INIT) return fmi2Error;
    if (check_parameters(t) != fmi2OK) { s->mode = MODE_ERROR; return fmi2Error; }
    for (i = 0; i < n_zones(s); i++) {
        s->theta_air[i] = s->zp[i][ZP_THETA_START];
        s->theta_mass[i] = s->zp[i][ZP_THETA_START];
    }
    s->e_bat_kwh = clamp(s->gp[P_E_BAT_START_KWH], s->gp[P_E_BAT_MIN_KWH], s->gp[P_E_BAT_MAX_KWH]);
    s->rng = (uint64_t)(uint32_t)s->int_param[IP_NOISE_SEED] * 0x2545F4914F6CDD1DULL + 1;
    draw_noise(s);
    write_outputs(s, NULL, 0.0);
    s->mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ((Twin *)c)->s.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    set_defaults(&((Twin *)c)->s);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        SlotKind kind;
        double *p = real_slot(&t->s, vr[k], &kind);
        if (p == NULL) { twin_log(t, fmi2Error, "logStatusError", "unknown Real value reference %u", vr[k]); return fmi2Error; }
        value[k] = *p;
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        int32_t *p = int_slot(&t->s, vr[k]);
        if (p == NULL) { twin_log(t, fmi2Error, "logStatusError", "unknown Integer value reference %u", vr[k]); return fmi2Error; }
        value[k] = *p;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        int32_t *p = bool_slot(&t->s, vr[k]);
        if (p == NULL) { twin_log(t, fmi2Error, "logStatusError", "unknown Boolean value reference %u", vr[k]); return fmi2Error; }
        value[k] = *p ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    twin_log((Twin *)c, fmi2Error, "logStatusError", "the twin has no String variables");
    return fmi2Error;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        SlotKind kind;
        double *p = real_slot(&t->s, vr[k], &kind);
        if (p == NULL || kind == SLOT_OUTPUT) {
            twin_log(t, fmi2Error, "logStatusError", "Real value reference %u cannot be set", vr[k]);
            return fmi2Error;
        }
        if (kind == SLOT_PARAM && !params_settable(&t->s)) {
            twin_log(t, fmi2Error, "logStatusError", "parameter %u is fixed after initialization", vr[k]);
            return fmi2Error;
        }
        if (vr[k] >= TWIN_VR_BETA_BASE && vr[k] < TWIN_VR_BETA_BASE + MAXZ * MAXZ) {
            unsigned idx = vr[k] - TWIN_VR_BETA_BASE; /* conductances are symmetric */
            t->s.beta[idx / MAXZ][idx % MAXZ] = value[k];
            t->s.beta[idx % MAXZ][idx / MAXZ] = value[k];
        } else {
            *p = value[k];
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        int32_t *p = int_slot(&t->s, vr[k]);
        if (p == NULL || !params_settable(&t->s)) {
            twin_log(t, fmi2Error, "logStatusError", "Integer value reference %u cannot be set now", vr[k]);
            return fmi2Error;
        }
        *p = value[k];
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    Twin *t = (Twin *)c;
    size_t k;
    for (k = 0; k < nvr; k++) {
        int32_t *p = bool_slot(&t->s, vr[k]);
        if (p == NULL || !params_settable(&t->s)) {
            twin_log(t, fmi2Error, "logStatusError", "Boolean value reference %u cannot be set now", vr[k]);
            return fmi2Error;
        }
        *p = value[k] ? 1 : 0;
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    twin_log((Twin *)c, fmi2Error, "logStatusError", "the twin has no String variables");
    return fmi2Error;
}

/* ---- FMU state ---- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state) {
    Twin *t = (Twin *)c;
    TwinState *copy = (TwinState *)(*state);
    if (copy == NULL) {
        copy = (TwinState *)malloc(sizeof(TwinState));
        if (copy == NULL) return fmi2Error;
    }
    memcpy(copy, &t->s, sizeof(TwinState));
    *state = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state) {
    Twin *t = (Twin *)c;
    const TwinState *src = (const TwinState *)state;
    if (src == NULL || src->magic != TWIN_STATE_MAGIC || src->size != sizeof(TwinState)) return fmi2Error;
    memcpy(&t->s, src, sizeof(TwinState));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state) {
    (void)c;
    if (state != NULL) { free(*state); *state = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size) {
    (void)c; (void)state;
    *size = sizeof(TwinState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte serializedState[], size_t size) {
    (void)c;
    if (state == NULL || size < sizeof(TwinState)) return fmi2Error;
    memcpy(serializedState, state, sizeof(TwinState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *state) {
    Twin *t = (Twin *)c;
    TwinState probe;
    if (size != sizeof(TwinState)) {
        twin_log(t, fmi2Error, "logStatusError", "serialized state has %zu bytes, expected %zu", size, sizeof(TwinState));
        return fmi2Error;
    }
    memcpy(&probe, serializedState, sizeof probe);
    if (probe.magic != TWIN_STATE_MAGIC || probe.size != sizeof(TwinState)
        || probe.int_param[IP_N_ZONES] < 1 || probe.int_param[IP_N_ZONES] > MAXZ) {
        twin_log(t, fmi2Error, "logStatusError", "serialized state is not a resEMS twin state");
        return fmi2Error;
    }
    if (*state == NULL) {
        *state = malloc(sizeof(TwinState));
        if (*state == NULL) return fmi2Error;
    }
    memcpy(*state, &probe, sizeof probe);
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    twin_log((Twin *)c, fmi2Error, "logStatusError", "directional derivatives are not provided");
    return fmi2Error;
}

/* ---- Co-Simulation ---- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    twin_log((Twin *)c, fmi2Error, "logStatusError", "input derivatives are not supported (inputs are held)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    twin_log((Twin *)c, fmi2Error, "logStatusError", "output derivatives are not supported");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Twin *t = (Twin *)c;
    TwinState *s = &t->s;
    Forcing f;
    int k, n_sub;
    double h_s, p_bat;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (s->mode != MODE_STEP) {
        twin_log(t, fmi2Error, "logStatusError", "fmi2DoStep outside step mode");
        return fmi2Error;
    }
    if (communicationStepSize < 0) {
        twin_log(t, fmi2Error, "logStatusError", "negative communication step %g", communicationStepSize);
        return fmi2Error;
    }
    if (fabs(currentCommunicationPoint - s->time_s) > 1e-6 * (1.0 + fabs(s->time_s))) {
        twin_log(t, fmi2Warning, "logStatusWarning", "communication point %g differs from the FMU time %g",
                 currentCommunicationPoint, s->time_s);
    }
    forcing(s, &f);
    n_sub = (int)ceil(communicationStepSize / s->gp[P_MAX_INTERNAL_STEP_S] - 1e-9);
    if (n_sub < 1) n_sub = 1;
    h_s = communicationStepSize / n_sub;
    if (communicationStepSize > 0) {
        for (k = 0; k < n_sub; k++) rk4_step(s, &f, s->theta_air, s->theta_mass, h_s / 3600.0);
    }
    p_bat = battery_step(s, communicationStepSize / 3600.0);
    s->time_s = currentCommunicationPoint + communicationStepSize;
    draw_noise(s);
    write_outputs(s, &f, p_bat);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)c; (void)s; *value = fmi2OK; return fmi2OK;
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Twin *t = (Twin *)c;
    if (s == fmi2LastSuccessfulTime) { *value = t->s.time_s; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)c; (void)s; *value = fmi2False; return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value; return fmi2Discard;
}
