# The paper's simulation (its Section IV; docs/design.md §6): four 11.8 kg skid-steer robots, a rhombus of
# side d = 10 m with interior angle π/3 at the leader, 470 s. Every key is described in docs/fleet-file.md.
name: paper-simulation
duration_s: 470

# Initial centroid poses q_c = [x_c, y_c, θ] (m, m, rad), eq. (1); speeds v_c (m/s) and ω (rad/s).
# -π/12 = -0.2617993877991494, -π/9 = -0.3490658503988659, -π/3 = -1.0471975511965976.
robots:
  - {id: 0, role: leader,   initial_pose: [0.0, 5.0, 0.0],                 initial_v_mps: 1.0, initial_omega_radps: 0.0}
  - {id: 1, role: follower, initial_pose: [-6.0, 9.0, -0.2617993877991494], initial_v_mps: 0.3, initial_omega_radps: 0.0}
  - {id: 2, role: follower, initial_pose: [-3.0, 2.0, -0.3490658503988659], initial_v_mps: 0.3, initial_omega_radps: 0.0}
  - {id: 3, role: follower, initial_pose: [-10.0, 5.0, -1.0471975511965976], initial_v_mps: 0.6, initial_omega_radps: 0.0}

# Head-point slots in the leader's frame (x forward, y left), m: 1 left-behind, 2 right-behind, 3 behind.
# d cos(π/6) = 8.660254037844387, d sin(π/6) = 5, 2 d cos(π/6) = 17.320508075688775 (d = 10).
# They give φ_L1 = -π/6, φ_L2 = +π/6, φ_13 = +π/6, φ_23 = -π/6 (docs/design.md §4.2).
shape:
  slots:
    0: [0.0, 0.0]
    1: [-8.660254037844387, 5.0]
    2: [-8.660254037844387, -5.0]
    3: [-17.320508075688775, 0.0]
  edges: [[0, 1], [0, 2], [1, 3], [2, 3]]   # (j, i): i reads j

vehicle: {mass_kg: 11.8, inertia_kgm2: 0.153, half_track_m: 0.1, head_offset_m: 0.15, wheel_radius_m: 0.075}

controller:
  kind: ftppc
  mode: robust
  frame: formation
  m_s: 9
  n_s: 5
  p_s: 7
  q_s: 9
  alpha: 0.2
  beta: 0.3
  k_xi: 0.05
  k_s: 0.5        # Remark 5 may enlarge it per axis at start (docs/design.md §4.6)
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

# ρ(t) = (6 - 0.3) e^(-0.1 t) + 0.3, eq. (44); η ∈ [-k_η ρ, ρ].
funnel: {rho0_m: 6.0, rho_inf_m: 0.3, k_rho_per_s: 0.1, k_eta: 0.9}

# v_L = 1 m/s, ω_L(t) of eq. (43).
leader: {profile: paper-simulation, v_mps: 1.0, k_v_per_s: 5.0, k_omega_per_s: 10.0}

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
