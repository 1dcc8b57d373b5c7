# Zone capacities dimensioned by `ems building design-loads` on 2026-12-17 from
# data set synthetic-seed42, years 2021, 2022, 2023: P99 design loads of the twin's steady-state
# physics, margin 0.15, rounded up to 5 kW (docs/design-loads.md).
# Base: offenbach-industrial 1.1.0; provenance at the end.
# resEMS building description — DESIGN.md §2.1–2.3 (defaults) and §3 (twin-only physics).
# Units are in the key names. Every service loads this file through shared.building.load_building().
name: offenbach-industrial
version: "1.2.0"
site:
  latitude_deg: 50.10
  longitude_deg: 8.77
  altitude_m: 100
  timezone: Europe/Berlin
  holiday_subdivision: HE   # Hesse, for the `holidays` package

zones:
  - {name: office_north,  kind: building, c_th_kwh_per_k: 30,  h_air_kw_per_k: 1.2,  h_ground_kw_per_k: 0.4, q_heat_max_kw: 55, q_cool_max_kw: 60,  floor_m2: 1500, windows_m2: 150, facade_azimuth_deg: 0,   air_fraction: 0.20, persons_per_m2: 0.0667}
  - {name: office_south,  kind: building, c_th_kwh_per_k: 30,  h_air_kw_per_k: 1.2,  h_ground_kw_per_k: 0.4, q_heat_max_kw: 55, q_cool_max_kw: 120, floor_m2: 1500, windows_m2: 180, facade_azimuth_deg: 180, air_fraction: 0.20, persons_per_m2: 0.0667}
  - {name: hall_a,        kind: building, c_th_kwh_per_k: 120, h_air_kw_per_k: 4.0,  h_ground_kw_per_k: 1.5, q_heat_max_kw: 190, q_cool_max_kw: 165, floor_m2: 3500, windows_m2: 300, facade_azimuth_deg: 90,  air_fraction: 0.15, persons_per_m2: 0.01}
  - {name: hall_b,        kind: building, c_th_kwh_per_k: 100, h_air_kw_per_k: 3.5,  h_ground_kw_per_k: 1.3, q_heat_max_kw: 165, q_cool_max_kw: 165,  floor_m2: 3000, windows_m2: 260, facade_azimuth_deg: 270, air_fraction: 0.15, persons_per_m2: 0.01}
  - {name: workshop,      kind: building, c_th_kwh_per_k: 40,  h_air_kw_per_k: 1.5,  h_ground_kw_per_k: 0.6, q_heat_max_kw: 70, q_cool_max_kw: 60,  floor_m2: 1300, windows_m2: 100, facade_azimuth_deg: 90,  air_fraction: 0.20, persons_per_m2: 0.01}
  - {name: emissions_lab, kind: building, c_th_kwh_per_k: 25,  h_air_kw_per_k: 1.0,  h_ground_kw_per_k: 0.4, q_heat_max_kw: 50, q_cool_max_kw: 40,  floor_m2: 800,  windows_m2: 60,  facade_azimuth_deg: 270, air_fraction: 0.20, persons_per_m2: 0.01}
  - {name: canteen,       kind: building, c_th_kwh_per_k: 20,  h_air_kw_per_k: 0.8,  h_ground_kw_per_k: 0.3, q_heat_max_kw: 40,  q_cool_max_kw: 75,  floor_m2: 900,  windows_m2: 120, facade_azimuth_deg: 180, air_fraction: 0.20, persons_per_m2: 0.0667}
  - {name: server_1,      kind: server,   c_th_kwh_per_k: 4,   h_air_kw_per_k: 0.05, h_ground_kw_per_k: 0,   q_heat_max_kw: 0,   q_cool_max_kw: 40,  floor_m2: 60,   windows_m2: 0,   facade_azimuth_deg: 0,   air_fraction: 0.20, persons_per_m2: 0, server_mean_kw: 30}
  - {name: server_2,      kind: server,   c_th_kwh_per_k: 3,   h_air_kw_per_k: 0.04, h_ground_kw_per_k: 0,   q_heat_max_kw: 0,   q_cool_max_kw: 30,  floor_m2: 40,   windows_m2: 0,   facade_azimuth_deg: 0,   air_fraction: 0.20, persons_per_m2: 0, server_mean_kw: 22}

couplings:   # beta_ij [kW/K], symmetric; a pair is listed once
  - {a: office_north,  b: office_south,  beta_kw_per_k: 1.5}
  - {a: office_north,  b: workshop,      beta_kw_per_k: 0.8}
  - {a: office_south,  b: canteen,       beta_kw_per_k: 0.8}
  - {a: hall_a,        b: hall_b,        beta_kw_per_k: 3.0}
  - {a: hall_a,        b: workshop,      beta_kw_per_k: 1.5}
  - {a: hall_b,        b: emissions_lab, beta_kw_per_k: 1.0}
  - {a: workshop,      b: emissions_lab, beta_kw_per_k: 0.8}
  - {a: emissions_lab, b: server_1,      beta_kw_per_k: 0.3}
  - {a: office_south,  b: server_2,      beta_kw_per_k: 0.3}

plant:
  p_chp_max_kw: 199
  c_cur: 0.677                 # CHP power-to-heat ratio P_chp / Q_chp [-]
  q_rad_max_kw: 800
  q_dump_max_kw: 300           # emergency cooler for CHP heat (> 199 / 0.677 = 294 kW): the CHP
                               # can always run; Q_heat = Q_rad + Q_chp - Q_dump (docs/design.md)
  eer_cooling: 1.78            # epsilon_c, HVAC cooling energy-efficiency ratio [-]
  eta_boiler: 0.92
  eta_chp_el: 0.33
  p_bat_max_kw: 49
  e_bat_min_kwh: 10
  e_bat_max_kwh: 88
  e_bat_capacity_kwh: 98
  eta_bat_charge: 0.95         # twin only; the gray-box model is lossless
  eta_bat_discharge: 0.95
  p_grid_min_kw: -750
  p_grid_max_kw: 1000
  pv_peak_kwp: 750
  pv_tilt_deg: 25
  pv_azimuth_deg: 180
  mean_load_kw: 250
  server_loads_mean_kw: [30, 22]

prices:
  c_gas_eur_per_kwh: 0.08
  c_buy_eur_per_kwh: 0.25
  c_sell_eur_per_kwh: 0.07
  c_peak_eur_per_kw: 15

ocp:
  ts_s: 1800
  horizon_steps: 48
  theta_set_degc: 22
  server_band_degc: [15, 21]
  weight_comfort: 0.99
  weight_server: 1.0
  weight_monetary: 0.01
  # θ̄_ground of the gray-box model's Q_other (§2.2): the annual mean air temperature of
  # DWD TRY 2010 region 12 (11.13 °C), which is the Kusuda–Achenbach mean ground temperature.
  theta_ground_mean_degc: 11.13
  # λ of the uniqueness term λ·Σ (P / 100 kW)² on every power decision (issue 18): without it,
  # equal-cost plans exist and the solver's round-off picks one. Moves J by < 1e-6 relative.
  input_regularization: 1.0e-5

twin:
  air_mass_time_constant_h: 2.0
  h_air_share_on_air_node: 0.4
  plug_heat_fraction: 0.4
  person_sensible_kw: 0.1
  ventilation_factor: 0.3
  window_g_value: 0.5
  sun_share_on_air_node: 0.7
  # Heating, cooling and the servers' heat reach air and mass like the zone's capacity is split
  # (radiant and convective delivery; racks are part of a server room's mass); DESIGN §3 is
  # silent. All on the air node (1.0) makes a 2 h air–mass coupling open 10 K air–mass gaps
  # under full heating, which the one-node gray-box MPC cannot follow: it oscillates with a
  # period of two steps.
  hvac_share_on_air_node: 0.2
  ground_depth_m: 1.5
  ground_diffusivity_m2_per_day: 0.05
  sensor_noise_sigma_k: 0.01
  max_internal_step_s: 60

initial_state:
  theta_degc: [21, 21, 21, 21, 21, 21, 21, 18, 18]
  e_bat_kwh: 49

# What a reading can be at this site [°C]: beyond it a number is not a measurement or a
# prediction of this building, and the datastore refuses the record (DESIGN §7). Not physics:
# the twin and the OCP do not read it.
plausible:
  # an unheated zone follows the coldest ambient; above 70 °C a server room whose cooling
  # failed has shut its servers down long before
  theta_zone_degc: [-40, 70]
  # the ambient at the site: beyond DWD's German station records (−37.8 °C, 41.2 °C)
  theta_air_degc: [-40, 50]

provenance:
  method: 'ems building design-loads (shared.design_loads): steady-state twin physics per step, air node
    at its set-point, neighbours at theirs; heating without sun, occupants and plug loads; capacity =
    design load x (1 + margin), rounded up to 5 kW (docs/design-loads.md)'
  created_utc: '2026-12-17T10:57:38.526111+00:00'
  code_version: 0.1.0+g092cead5ca81
  base_building:
    name: offenbach-industrial
    version: 1.1.0
    fingerprint: 8c87c9d1c18d88d2
  dataset: synthetic-seed42
  years:
  - 2021
  - 2022
  - 2023
  steps: 52560
  percentile: 99.0
  percentile_method: inverted_cdf
  margin: 0.15
  design_loads_kw:
    office_north:
      heat: 47.4
      cool: 51.03
    office_south:
      heat: 47.8
      cool: 100.05
    hall_a:
      heat: 161.41
      cool: 142.92
    hall_b:
      heat: 141.6
      cool: 142.48
    workshop:
      heat: 60.55
      cool: 48.23
    emissions_lab:
      heat: 41.0
      cool: 33.46
    canteen:
      heat: 32.15
      cool: 64.9
    server_1:
      heat: 0.0
      cool: 34.14
    server_2:
      heat: 0.0
      cool: 25.13
