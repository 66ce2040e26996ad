name: torque-limit
description: >-
  Paper Fig. 8: whole-body impedance with arm joint 2 (u index 5) limited to 5 Nm and Q_N entries
  0.1 (the TCP task weighs ten times the null-space task). A user pushes the TCP (+x, half-sine
  20 N peak, 1-4 s: joint 2 needs about -1.5 - 0.18 * 20 = -5.1 Nm, the bound is active) and then
  pulls it (-x, half-sine 30 N peak, 4-6 s). The arm pose keeps the joint-2 gravity torque at about -1.5 Nm, well inside the bound
  (the bound applies to the total command). A 5 s run shows the push and most of the pull.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  controller.limits.arm_torque_nm: [18.0, 5.0, 18.0, 6.8, 6.8, 6.8]
  controller.allocation.q_n: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
setpoint:
  kind: tcp
  waypoints:
    - {t_s: 0.0, pos_m: [0.0, 0.0, 0.0], rot_rad: [0.0, 0.0, 0.0]}
terrain:
  default_friction: 1.0
wrenches:
  - {body: tcp, t_s: [1.0, 4.0], force_n: [20.0, 0.0, 0.0], profile: half_sine}
  - {body: tcp, t_s: [4.0, 6.0], force_n: [-30.0, 0.0, 0.0], profile: half_sine}
