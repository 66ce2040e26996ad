name: torque-limit
description: >-
  Paper Fig. 8: whole-body impedance with arm joint 2 (u index 5) limited to 5 Nm and Q_N entries
  0.1 (the TCP task weighs ten times the null-space task). Q_R is the paper's Q_R = I applied to
  the stiffness-normalised wrench error (rover_hil.control.whole_body.wrench_error_weights:
  [1, 1, 1, 36, 36, 36] at 450 N/m and 12.5 Nm/rad). With the raw Q_R = I the QP meets the active
  bound by dropping the TCP moment, the orientation goes limp and the run diverges (docs/control.md).
  A user pushes the TCP (+x, half-sine 20 N peak, 1-4 s: the joint-2 bound is active for about
  1.7 s) and then pulls it (-x, half-sine 30 N peak, 4-6 s: the joint-2 bound is not reached,
  joint 5 meets its 6.8 Nm bound instead; docs/control.md). The arm pose keeps
  the joint-2 gravity torque at about -1.5 Nm, well inside the bound (the bound applies to the
  total command). The run converges after the interaction.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  controller.limits.arm_torque_nm: [18.0, 5.0, 18.0, 6.8, 6.8, 6.8]
  controller.allocation.q_n: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
  controller.allocation.q_r: [1.0, 1.0, 1.0, 36.0, 36.0, 36.0]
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
