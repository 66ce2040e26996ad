name: tcp-tracking
description: >-
  Trajectory tracking with the feed-forward terms (13)-(14) on (impedance.feedforward: true):
  whole-body impedance with the paper's gains; the TCP setpoint follows
  x_des(t) = 0.05 m (1 - cos(2 pi (t - 0.5 s) / 2 s)) in x (0.1 m peak to peak, 2 s period,
  two periods from 0.5 s to 4.5 s, peak acceleration 0.49 m/s^2), sampled every 0.1 s by the
  waypoints (piecewise-linear in between), then held to 5.5 s. With the feed-forward on, the
  daemon's setpoint carries the waypoint segment's velocity (its acceleration is zero inside a
  segment), the damping acts on the velocity error and (13)-(14) add M_c a_des + C_c v_des;
  tests/test_feedforward_joint_range.py compares it with the same run without the feed-forward,
  and runs the exact trajectory on a perfect model (docs/control.md).
duration_s: 5.5
config_overrides:
  controller.mode: whole_body
  controller.impedance.feedforward: true
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
setpoint:
  kind: tcp
  # knots of x_des(t) = 0.05 (1 - cos(pi (t - 0.5))) m, every 0.1 s from 0.5 s to 4.5 s
  waypoints:
    - {t_s: 0.0, pos_m: [0.0, 0.0, 0.0], rot_rad: [0.0, 0.0, 0.0]}
    - {t_s: 0.5, pos_m: [0.000000, 0.0, 0.0]}
    - {t_s: 0.6, pos_m: [0.002447, 0.0, 0.0]}
    - {t_s: 0.7, pos_m: [0.009549, 0.0, 0.0]}
    - {t_s: 0.8, pos_m: [0.020611, 0.0, 0.0]}
    - {t_s: 0.9, pos_m: [0.034549, 0.0, 0.0]}
    - {t_s: 1.0, pos_m: [0.050000, 0.0, 0.0]}
    - {t_s: 1.1, pos_m: [0.065451, 0.0, 0.0]}
    - {t_s: 1.2, pos_m: [0.079389, 0.0, 0.0]}
    - {t_s: 1.3, pos_m: [0.090451, 0.0, 0.0]}
    - {t_s: 1.4, pos_m: [0.097553, 0.0, 0.0]}
    - {t_s: 1.5, pos_m: [0.100000, 0.0, 0.0]}
    - {t_s: 1.6, pos_m: [0.097553, 0.0, 0.0]}
    - {t_s: 1.7, pos_m: [0.090451, 0.0, 0.0]}
    - {t_s: 1.8, pos_m: [0.079389, 0.0, 0.0]}
    - {t_s: 1.9, pos_m: [0.065451, 0.0, 0.0]}
    - {t_s: 2.0, pos_m: [0.050000, 0.0, 0.0]}
    - {t_s: 2.1, pos_m: [0.034549, 0.0, 0.0]}
    - {t_s: 2.2, pos_m: [0.020611, 0.0, 0.0]}
    - {t_s: 2.3, pos_m: [0.009549, 0.0, 0.0]}
    - {t_s: 2.4, pos_m: [0.002447, 0.0, 0.0]}
    - {t_s: 2.5, pos_m: [0.000000, 0.0, 0.0]}
    - {t_s: 2.6, pos_m: [0.002447, 0.0, 0.0]}
    - {t_s: 2.7, pos_m: [0.009549, 0.0, 0.0]}
    - {t_s: 2.8, pos_m: [0.020611, 0.0, 0.0]}
    - {t_s: 2.9, pos_m: [0.034549, 0.0, 0.0]}
    - {t_s: 3.0, pos_m: [0.050000, 0.0, 0.0]}
    - {t_s: 3.1, pos_m: [0.065451, 0.0, 0.0]}
    - {t_s: 3.2, pos_m: [0.079389, 0.0, 0.0]}
    - {t_s: 3.3, pos_m: [0.090451, 0.0, 0.0]}
    - {t_s: 3.4, pos_m: [0.097553, 0.0, 0.0]}
    - {t_s: 3.5, pos_m: [0.100000, 0.0, 0.0]}
    - {t_s: 3.6, pos_m: [0.097553, 0.0, 0.0]}
    - {t_s: 3.7, pos_m: [0.090451, 0.0, 0.0]}
    - {t_s: 3.8, pos_m: [0.079389, 0.0, 0.0]}
    - {t_s: 3.9, pos_m: [0.065451, 0.0, 0.0]}
    - {t_s: 4.0, pos_m: [0.050000, 0.0, 0.0]}
    - {t_s: 4.1, pos_m: [0.034549, 0.0, 0.0]}
    - {t_s: 4.2, pos_m: [0.020611, 0.0, 0.0]}
    - {t_s: 4.3, pos_m: [0.009549, 0.0, 0.0]}
    - {t_s: 4.4, pos_m: [0.002447, 0.0, 0.0]}
    - {t_s: 4.5, pos_m: [0.000000, 0.0, 0.0]}
terrain:
  default_friction: 1.0
