name: joint-range
description: >-
  The joint-range rows of (25) (allocation.joint_range: true, horizon 0.1 s): whole-body
  impedance with the paper's gains; the TCP setpoint moves 0.32 m down (-z, linear ramp
  0.5-2.0 s) and is held to 4 s. Following it folds the elbow (arm joint 3, u index 6) toward its
  URDF limit of 2.6 rad: without the rows it runs into that stop (the emulator's joint limit),
  with them the QP keeps the predicted pose q + h dq + h^2/2 ddq inside the range, the joint stays
  short of the stop and the base and the other joints take the rest of the motion
  (tests/test_feedforward_joint_range.py runs both).
duration_s: 4.0
config_overrides:
  controller.mode: whole_body
  controller.allocation.joint_range: true
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
setpoint:
  kind: tcp
  waypoints:
    - {t_s: 0.0, pos_m: [0.0, 0.0, 0.0], rot_rad: [0.0, 0.0, 0.0]}
    - {t_s: 0.5, pos_m: [0.0, 0.0, 0.0]}
    - {t_s: 2.0, pos_m: [0.0, 0.0, -0.32]}
terrain:
  default_friction: 1.0
