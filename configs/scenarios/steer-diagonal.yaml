name: steer-diagonal
description: >-
  Non-parallel-to-x static steering (issue 16): all four wheels at 45 deg, a diagonal
  translation. rank(A) = 2, the reduced system is 7-D and its one platform direction is the
  translation along (1, 1)/sqrt(2) in the base frame (no yaw). Whole-body impedance with the
  paper's gains: the TCP setpoint moves 0.12 m forward in x (smooth ramp 0.5-1.5 s), which the
  platform can only partly follow, and is held; then a user pushes the base along the diagonal
  (half-sine, 20 N peak, 3-5 s) and pulls it back (5.5-7.5 s), so the base moves along the
  diagonal in the null space of the TCP task.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  controller.steering_rad: [0.7853981633974483, 0.7853981633974483, 0.7853981633974483, 0.7853981633974483]
  controller.impedance.stiffness_trans_n_m: 450.0
  controller.impedance.stiffness_rot_nm_rad: 12.5
  controller.impedance.damping_ratio: 0.5
  controller.nullspace.stiffness_nm_rad: 20.0
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.7853981633974483, 0.7853981633974483, 0.7853981633974483, 0.7853981633974483]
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
  # 20 N along (1, 1) / sqrt(2)
  - {body: base, t_s: [3.0, 5.0], force_n: [14.14213562373095, 14.14213562373095, 0.0], profile: half_sine}
  - {body: base, t_s: [5.5, 7.5], force_n: [-14.14213562373095, -14.14213562373095, 0.0], profile: half_sine}
