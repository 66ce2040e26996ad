name: tcp-regulation
description: >-
  Paper Fig. 6, the default scenario: whole-body Cartesian impedance at the TCP with the paper's
  gains (450 N/m, 12.5 Nm/rad, damping ratio 0.5), null-space joint impedance 20 Nm/rad to the
  initial arm pose, wheels parallel (x only). The TCP setpoint moves 0.12 m forward in x with a
  smooth ramp from 0.5 s to 1.5 s and is then held. A 5 s run shows the step and the settling.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  controller.impedance.stiffness_trans_n_m: 450.0
  controller.impedance.stiffness_rot_nm_rad: 12.5
  controller.impedance.damping_ratio: 0.5
  controller.nullspace.stiffness_nm_rad: 20.0
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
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
