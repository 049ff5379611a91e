# Five robots in a wedge (leader, two flanks 0.86 m back, two more 1.72 m back), every rear robot reading both
# robots ahead of it; an S-turn with ramps and a speed step. docs/robustness.md; every key: docs/fleet-file.md.
name: wedge-5
duration_s: 46

robots:
  - {id: 0, role: leader,   initial_pose: [0.0, 0.0, 0.0],    initial_v_mps: 0.12, initial_omega_radps: 0.0}
  - {id: 1, role: follower, initial_pose: [-0.75, 0.55, 0.0],  initial_v_mps: 0.12, initial_omega_radps: 0.0}
  - {id: 2, role: follower, initial_pose: [-0.65, -0.45, 0.0], initial_v_mps: 0.12, initial_omega_radps: 0.0}
  - {id: 3, role: follower, initial_pose: [-1.45, 1.05, 0.0],  initial_v_mps: 0.12, initial_omega_radps: 0.0}
  - {id: 4, role: follower, initial_pose: [-1.35, -0.96, 0.0], initial_v_mps: 0.12, initial_omega_radps: 0.0}

# Head-point slots in the leader's frame (x forward, y left), m.
shape:
  slots:
    0: [0.0, 0.0]
    1: [-0.7, 0.5]
    2: [-0.7, -0.5]
    3: [-1.4, 1.0]
    4: [-1.4, -1.0]
  edges: [[0, 1], [0, 2], [1, 3], [2, 3], [1, 4], [2, 4]]   # (j, i): i reads j

vehicle: {mass_kg: 11.8, inertia_kgm2: 0.153, half_track_m: 0.1, head_offset_m: 0.15, wheel_radius_m: 0.075}

controller:
  kind: ftppc
  mode: robust
  frame: formation
  m_s: 9
  n_s: 5
  p_s: 7
  q_s: 9
  alpha: 0.1
  beta: 0.15
  k_xi: 0.2
  k_s: 0.8
  kappa1: 0.1
  kappa2: 0.05
  sigma: 0.01
  k_sat: 1.0
  delta_hat0: 0.0
  xi0_target: 0.9
  strict_initial: false
  # Per wheel, N·m: about the traction limit (μ ≈ 1: 11.8 kg · 9.81 / 4 wheels · r 0.075 m = 2.2 N·m).
  torque_limit_nm: 2.0
  ft_alpha: 0.07
  ft_beta: 0.2

# ρ(t) = (0.4 - 0.04) e^(-0.12 t) + 0.04; η ∈ [-k_η ρ, ρ].
funnel: {rho0_m: 0.4, rho_inf_m: 0.04, k_rho_per_s: 0.12, k_eta: 1.2}

# ω ramps to +0.04 rad/s (14-19 s), holds, ramps to -0.04 (23-31 s), holds, back to 0 (35-39 s); v steps
# from 0.12 to 0.16 m/s at 40 s.
leader:
  profile: piecewise
  segments:
    - {t_start_s: 0.0, v_mps: 0.12, omega_radps: 0.0}
    - {t_start_s: 14.0, v_mps: 0.12, omega_radps: 0.0, domega_radps2: 0.008}
    - {t_start_s: 19.0, v_mps: 0.12, omega_radps: 0.04}
    - {t_start_s: 23.0, v_mps: 0.12, omega_radps: 0.04, domega_radps2: -0.01}
    - {t_start_s: 31.0, v_mps: 0.12, omega_radps: -0.04}
    - {t_start_s: 35.0, v_mps: 0.12, omega_radps: -0.04, domega_radps2: 0.01}
    - {t_start_s: 39.0, v_mps: 0.12, omega_radps: 0.0}
    - {t_start_s: 40.0, v_mps: 0.16, omega_radps: 0.0}
  k_v_per_s: 5.0
  k_omega_per_s: 10.0

rates: {control_hz: 100, telemetry_hz: 200, physics_hz: 1000}
serial: {device: /dev/stm32, baud: 1000000, watchdog_ms: 100}
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  listen: []
  router_listen: [tcp/127.0.0.1:7447]
  lease_ms: 1000
  key_prefix: formation
failsafe: {neighbour_timeout_s: 0.5, link_timeout_s: 0.2, funnel_margin: 0.05, start_delay_s: 2.0}
recording: {enabled: false, directory: /var/lib/onboard/recordings}
sensors:
  encoder_counts_per_rev: 1440
  wheel_slip: 0.0
  gyro_full_scale_dps: 250
  accel_full_scale_g: 2
  gyro_noise_dps_per_sqrt_hz: 0.005
  accel_noise_ug_per_sqrt_hz: 400.0
  gyro_bias_dps: [0.5, -0.3, 0.8]
  gyro_bias_walk_dps_per_sqrt_s: 0.0005
  accel_bias_mg: [20.0, -15.0, 30.0]
  dlpf: 3
  sample_hz: 1000
  fusion: kalman
  calibration_s: 2.0
  seed: 0
# Frictionless plant, the paper's eq. (3): the controllers' claims are measured on it; with the default
# rolling resistance and drag they do not all hold yet (docs/fleet-file.md, plant).
plant: {rolling_resistance: 0.0, drag_n_per_mps: 0.0, yaw_drag_nm_per_radps: 0.0, disturbance_nm: 0.0,
        disturbance_hz: 0.5, seed: 0}
network: {delay_s: 0.0, jitter_s: 0.0, loss: 0.0, seed: 0}
