name: platform-push
description: >-
  Paper Fig. 7: whole-body impedance with the TCP setpoint fixed at its initial pose; an external
  force on the base (a user) pushes it forward (half-sine, 20 N peak, 1-3 s; the wheel drive trains take 8 N of it) and pulls it back
  (half-sine, -20 N peak, 4-6 s), so the base moves in the null space of the TCP task while the
  arm keeps the TCP in place. A 5 s run shows the push and half of the pull.
duration_s: 8.0
config_overrides:
  controller.mode: whole_body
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
  - {body: base, t_s: [1.0, 3.0], force_n: [20.0, 0.0, 0.0], profile: half_sine}
  - {body: base, t_s: [4.0, 6.0], force_n: [-20.0, 0.0, 0.0], profile: half_sine}
