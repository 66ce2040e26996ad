name: torque-limit-paper-weights
description: >-
  Paper Fig. 8 with the paper's own weights: scenario torque-limit (arm joint 2, u index 5, limited
  to 5 Nm; the same push and pull) but Q_R = I on the raw wrench [N; Nm] and Q_N = 0.1 I, with the
  dynamically consistent null space (W = M) of configs/sim.yaml. Expected to diverge once the bound
  is active: the null space (W = M, parallel wheels) is almost a pure base force and cannot take the
  bound, so the wrench must give, and Q_R = I lets it give in the TCP moment, which makes the
  commanded stiffness non-symmetric (docs/experiments.md, Findings; tests/test_torque_limit.py).
  Kept to show when and how, from the ground truth.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
  controller.limits.arm_torque_nm: [18.0, 5.0, 18.0, 6.8, 6.8, 6.8]
  controller.allocation.q_n: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
  controller.allocation.q_r: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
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
