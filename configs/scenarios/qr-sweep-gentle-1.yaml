name: qr-sweep-gentle-1
description: >-
  Paper Figs. 4-5 at Q_R(x) = 1 (power-optimal Q_u), closer to the paper's magnitudes than
  qr-sweep-1: the same platform-only impedance, terrain (rear wheels on friction 0.3) and 0.3 m
  steps at 1.0, 2.5 and 4.0 s, but each step ramped over 0.4 s (0.75 m/s) instead of 0.15 s
  (2 m/s). The impedance force stays near 100 N instead of 260 N, the wheels only begin to slip,
  and the energy saved per movement and the force error come out in the paper's range
  (docs/experiments.md, Findings).
duration_s: 6.0
config_overrides:
  controller.mode: platform
  controller.platform.stiffness: [1500.0, 1500.0, 300.0]
  controller.platform.damping: [300.0, 300.0, 60.0]
  controller.limits.wheel_force_n: 100.0
  controller.allocation.q_u: power
  controller.allocation.q_r_platform: [1, 1000.0, 1000.0]
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
terrain:
  # rear wheels (3, 4 at x = -0.35 m) on a low-friction patch, front wheels on 1.0. The base moves
  # within +-0.3 m, so no wheel crosses the edge at x = 0.
  default_friction: 1.0
  patches:
    - {x_m: [-10.0, 0.0], y_m: [-10.0, 10.0], friction: 0.3}
setpoint:
  kind: platform
  # three trapezoid edges of 0.3 m in 0.4 s: forward at 1.0 s, back at 2.5 s, forward at 4.0 s.
  waypoints:
    - {t_s: 0.0, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 1.0, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 1.4, xytheta: [0.3, 0.0, 0.0]}
    - {t_s: 2.5, xytheta: [0.3, 0.0, 0.0]}
    - {t_s: 2.9, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 4.0, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 4.4, xytheta: [0.3, 0.0, 0.0]}
