name: steer-icr-side
description: >-
  Non-parallel static steering (issue 16): all four wheels steered so that their axles meet at
  the instantaneous centre of rotation c = (0.2, 1.0) m in the base frame, beside the rover on
  its left. rank(A) = 2 as with parallel wheels, so the reduced system is still 7-D, but its one
  platform direction is the rotation about c, twist (vx, vy, w) proportional to (1.0, -0.2, 1)
  (m/s, m/s, rad/s). Whole-body impedance with the paper's gains: the TCP setpoint moves 0.12 m
  forward in x (smooth ramp 0.5-1.5 s) and is held; then a user pushes the base (half-sine,
  20 N peak, 3-5 s) along the feasible velocity of the base origin, (1.0, -0.2)/|.| in W, and
  pulls it back (5.5-7.5 s), so the base turns about c in the null space of the TCP task.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  # phi_i = atan2(a_i - c_x, c_y - b_i): rolling direction perpendicular to (p_i - c)
  controller.steering_rad: [0.21109333322274648, 0.11487660541689904, -0.66596923737911, -0.40024065703397405]
  controller.impedance.stiffness_trans_n_m: 450.0
  controller.impedance.stiffness_rot_nm_rad: 12.5
  controller.impedance.damping_ratio: 0.5
  controller.nullspace.stiffness_nm_rad: 20.0
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.21109333322274648, 0.11487660541689904, -0.66596923737911, -0.40024065703397405]
setpoint:
  kind: tcp
  waypoints:
    - {t_s: 0.0, pos_m: [0.0, 0.0, 0.0], rot_rad: [0.0, 0.0, 0.0]}
    - {t_s: 0.5, pos_m: [0.0, 0.0, 0.0]}
    - {t_s: 0.75, pos_m: [0.015, 0.0, 0.0]}
    - {t_s: 1.0, pos_m: [0.06, 0.0, 0.0]}
    - {t_s: 1.25, pos_m: [0.105, 0.0, 0.0]}
    - {t_s: 1.5, pos_m: [0.12, 0.0, 0.0]}
terrain:
  default_friction: 1.0
wrenches:
  # (1.0, -0.2) / |(1.0, -0.2)| * 20 N
  - {body: base, t_s: [3.0, 5.0], force_n: [19.6116135138184, -3.9223227027636804, 0.0], profile: half_sine}
  - {body: base, t_s: [5.5, 7.5], force_n: [-19.6116135138184, 3.9223227027636804, 0.0], profile: half_sine}
