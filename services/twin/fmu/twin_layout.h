/* resEMS digital twin FMU — variable layout (DESIGN.md §3).
 *
 * This header is the single source of truth for the FMU's variables: the C code uses the
 * value references below, and services/twin/fmu_model.py parses these X-macro lists to write
 * modelDescription.xml for a building description at run time. Keep one entry per line:
 *     X(C_NAME, value_reference_or_field_offset, "name", "unit", "description")
 * Per-zone variables get the value reference TWIN_VR_ZONE_BASE + zone * TWIN_VR_ZONE_STRIDE
 * + field offset and the FMU name "<name>[<zone name>]".
 */
#ifndef TWIN_LAYOUT_H
#define TWIN_LAYOUT_H

#define TWIN_MAX_ZONES 32
#define TWIN_VR_ZONE_BASE 1000
#define TWIN_VR_ZONE_STRIDE 100
#define TWIN_VR_BETA_BASE 10000
#define TWIN_LAYOUT_VERSION 2

/* Real parameters of the whole building (causality parameter, variability fixed). */
#define TWIN_GLOBAL_PARAMS(X) \
    X(P_AIR_MASS_TAU_H, 1, "air_mass_time_constant_h", "h", "air-mass coupling time constant") \
    X(P_H_AIR_SHARE_AIR, 2, "h_air_share_on_air_node", "1", "share of H_air acting on the air node (rest on the mass node)") \
    X(P_PLUG_HEAT_FRACTION, 3, "plug_heat_fraction", "1", "share of the non-server electrical load that heats the building zones") \
    X(P_PERSON_SENSIBLE_KW, 4, "person_sensible_kw", "kW", "sensible heat per person") \
    X(P_VENTILATION_FACTOR, 5, "ventilation_factor", "1", "ventilation conductance per H_air at full occupancy") \
    X(P_WINDOW_G_VALUE, 6, "window_g_value", "1", "solar energy transmittance of the windows") \
    X(P_SUN_SHARE_AIR, 7, "sun_share_on_air_node", "1", "share of the solar gain on the air node (rest on the mass node)") \
    X(P_NOISE_SIGMA_K, 8, "sensor_noise_sigma_k", "K", "standard deviation of the temperature sensor noise") \
    X(P_MAX_INTERNAL_STEP_S, 9, "max_internal_step_s", "s", "largest internal RK4 step") \
    X(P_C_CUR, 10, "c_cur", "1", "CHP power-to-heat ratio P_chp / Q_chp") \
    X(P_EER_COOLING, 11, "eer_cooling", "1", "cooling energy-efficiency ratio") \
    X(P_P_CHP_MAX_KW, 12, "p_chp_max_kw", "kW", "largest CHP electrical power") \
    X(P_Q_RAD_MAX_KW, 13, "q_rad_max_kw", "kW", "largest boiler heat") \
    X(P_P_BAT_MAX_KW, 14, "p_bat_max_kw", "kW", "largest battery charge or discharge power") \
    X(P_E_BAT_MIN_KWH, 15, "e_bat_min_kwh", "kWh", "lowest battery energy") \
    X(P_E_BAT_MAX_KWH, 16, "e_bat_max_kwh", "kWh", "highest battery energy") \
    X(P_ETA_BAT_CHARGE, 17, "eta_bat_charge", "1", "battery charge efficiency") \
    X(P_ETA_BAT_DISCHARGE, 18, "eta_bat_discharge", "1", "battery discharge efficiency") \
    X(P_E_BAT_START_KWH, 19, "e_bat_start_kwh", "kWh", "battery energy at the start") \
    X(P_THETA_SET_DEGC, 20, "theta_set_degc", "degC", "set-point of the gray-box ground loss (ground_seasonal = false)") \
    X(P_THETA_GROUND_MEAN_DEGC, 21, "theta_ground_mean_degc", "degC", "annual mean ground temperature (ground_seasonal = false)") \
    X(P_HVAC_SHARE_AIR, 22, "hvac_share_on_air_node", "1", "share of the delivered heating and cooling and of the server heat on the air node (rest on the mass node)") \
    X(P_Q_DUMP_MAX_KW, 23, "q_dump_max_kw", "kW", "largest CHP heat the emergency cooler rejects (beyond it the CHP is turned down)")

/* Real inputs of the whole building (causality input, variability continuous). */
#define TWIN_GLOBAL_INPUTS(X) \
    X(I_THETA_AIR_DEGC, 100, "theta_air_degc", "degC", "ambient air temperature") \
    X(I_THETA_GROUND_DEGC, 101, "theta_ground_degc", "degC", "ground temperature below the building") \
    X(I_P_DEM_KW, 102, "p_dem_kw", "kW", "building electrical load, <= 0, servers included") \
    X(I_P_PV_KW, 103, "p_pv_kw", "kW", "PV power, >= 0") \
    X(I_OCCUPANCY, 104, "occupancy", "1", "occupancy fraction, 0..1") \
    X(I_P_BAT_KW, 105, "p_bat_kw", "kW", "battery power command, > 0 charges") \
    X(I_P_CHP_KW, 106, "p_chp_kw", "kW", "CHP electrical power command, >= 0")

/* Real outputs of the whole building (causality output); delivered values are averages over
 * the last communication step, e_bat_kwh is the energy at its end. */
#define TWIN_GLOBAL_OUTPUTS(X) \
    X(O_E_BAT_KWH, 200, "e_bat_kwh", "kWh", "battery energy held") \
    X(O_P_BAT_KW, 201, "p_bat_delivered_kw", "kW", "battery power delivered over the last step, > 0 charges") \
    X(O_P_CHP_KW, 202, "p_chp_delivered_kw", "kW", "CHP electrical power delivered over the last step") \
    X(O_Q_CHP_KW, 203, "q_chp_kw", "kW", "CHP heat over the last step") \
    X(O_Q_RAD_KW, 204, "q_rad_kw", "kW", "boiler heat over the last step") \
    X(O_P_GRID_KW, 205, "p_grid_kw", "kW", "grid power over the last step from the electrical balance, > 0 imports") \
    X(O_Q_HEAT_TOTAL_KW, 206, "q_heat_total_kw", "kW", "heat delivered to all zones over the last step") \
    X(O_Q_COOL_TOTAL_KW, 207, "q_cool_total_kw", "kW", "cooling delivered to all zones over the last step, <= 0") \
    X(O_Q_PLUG_TOTAL_KW, 208, "q_plug_total_kw", "kW", "plug and process load heat over the last step") \
    X(O_Q_OCCUPANTS_TOTAL_KW, 209, "q_occupants_total_kw", "kW", "occupant heat over the last step") \
    X(O_Q_SUN_TOTAL_KW, 210, "q_sun_total_kw", "kW", "solar gain over the last step") \
    X(O_Q_GROUND_TOTAL_KW, 211, "q_ground_total_kw", "kW", "heat from the ground into the zones at the end of the last step") \
    X(O_Q_SERVER_TOTAL_KW, 212, "q_server_total_kw", "kW", "server heat over the last step") \
    X(O_Q_DUMP_KW, 213, "q_dump_kw", "kW", "CHP heat rejected by the emergency cooler over the last step")

/* Per-zone Real parameters (field offsets). */
#define TWIN_ZONE_PARAMS(X) \
    X(ZP_C_TH, 0, "c_th_kwh_per_k", "kWh/K", "thermal capacity of the zone (air + mass)") \
    X(ZP_AIR_FRACTION, 1, "air_fraction", "1", "share of the capacity in the air node") \
    X(ZP_H_AIR, 2, "h_air_kw_per_k", "kW/K", "conductance to the ambient air") \
    X(ZP_H_GROUND, 3, "h_ground_kw_per_k", "kW/K", "conductance to the ground") \
    X(ZP_Q_HEAT_MAX, 4, "q_heat_max_kw", "kW", "largest heating power") \
    X(ZP_Q_COOL_MAX, 5, "q_cool_max_kw", "kW", "largest cooling power (magnitude)") \
    X(ZP_FLOOR, 6, "floor_m2", "m2", "floor area") \
    X(ZP_WINDOWS, 7, "windows_m2", "m2", "window area on the zone's facade") \
    X(ZP_PERSONS_PER_M2, 8, "persons_per_m2", "1/m2", "persons per floor area at full occupancy") \
    X(ZP_SERVER_MEAN, 9, "server_mean_kw", "kW", "mean server heat (server_heat_metered = false)") \
    X(ZP_THETA_START, 10, "theta_start_degc", "degC", "air and mass temperature at the start")

/* Per-zone Real inputs. q_heat_kw exists for building zones, p_server_kw for server zones. */
#define TWIN_ZONE_INPUTS(X) \
    X(ZI_Q_HEAT, 20, "q_heat_kw", "kW", "heating command, >= 0") \
    X(ZI_Q_COOL, 21, "q_cool_kw", "kW", "cooling command, <= 0") \
    X(ZI_IRR_FACADE, 22, "irr_facade_w_m2", "W/m2", "irradiance on the zone's facade") \
    X(ZI_P_SERVER, 23, "p_server_kw", "kW", "metered server load of the room, <= 0")

/* Per-zone Real outputs. */
#define TWIN_ZONE_OUTPUTS(X) \
    X(ZO_THETA_MEAS, 40, "theta_degc", "degC", "measured zone temperature (air node + sensor noise)") \
    X(ZO_THETA_AIR, 41, "theta_air_node_degc", "degC", "air node temperature") \
    X(ZO_THETA_MASS, 42, "theta_mass_degc", "degC", "mass node temperature") \
    X(ZO_Q_HEAT, 43, "q_heat_delivered_kw", "kW", "heating delivered over the last step") \
    X(ZO_Q_COOL, 44, "q_cool_delivered_kw", "kW", "cooling delivered over the last step, <= 0") \
    X(ZO_Q_INTERNAL, 45, "q_internal_kw", "kW", "plug, occupant and server heat over the last step") \
    X(ZO_Q_SUN, 46, "q_sun_kw", "kW", "solar gain over the last step") \
    X(ZO_Q_GROUND, 47, "q_ground_kw", "kW", "heat from the ground at the end of the last step")

/* Integer parameters (own value-reference space). */
#define TWIN_INT_PARAMS(X) \
    X(IP_N_ZONES, 1, "n_zones", "", "number of zones (at most TWIN_MAX_ZONES)") \
    X(IP_NOISE_SEED, 2, "noise_seed", "", "seed of the sensor noise")

/* Boolean parameters (own value-reference space); per zone: TWIN_VR_ZONE_BASE + zone. */
#define TWIN_BOOL_PARAMS(X) \
    X(BP_MASS_NODE, 1, "mass_node_enabled", "", "air and mass nodes (false: one node per zone, as the gray-box model)") \
    X(BP_GROUND_SEASONAL, 2, "ground_seasonal", "", "ground loss to theta_ground_degc (false: the gray-box constant -H_ground (theta_set - theta_ground_mean))") \
    X(BP_SERVER_METERED, 3, "server_heat_metered", "", "server heat from p_server_kw (false: server_mean_kw)")

#define TWIN_ZONE_BOOL_IS_SERVER_NAME "is_server"

#endif
