name: wheel-distribution-force
description: >-
  Paper Fig. 3 (force-optimal Q_u): platform-only impedance (1500 N/m, 300 Ns/m, |f| <= 100 N)
  along x, rear wheels on friction 0.3. Gentle trapezoid 0-5 s (no slip, force- and power-optimal
  give the same split), steep trapezoid 5-10 s (0.2 m in 0.15 s: rear wheels slip at 6 s and 8 s). A 5 s run shows the gentle part only.
duration_s: 10.0
config_overrides:
  controller.mode: platform
  controller.platform.stiffness: [1500.0, 1500.0, 300.0]
  controller.platform.damping: [300.0, 300.0, 60.0]
  controller.limits.wheel_force_n: 100.0
  controller.allocation.q_u: force
  controller.allocation.q_r_platform: [1000.0, 1000.0, 1000.0]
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
  # absolute base pose x, y, theta (W). Gentle trapezoid 0-5 s (0.3 m in 1.5 s: no slip),
  # steep trapezoid 5-10 s (0.2 m in 0.15 s): the rear wheels slip on the steep edges while the
  # front ones keep headroom (0.3 m in 0.15 s saturates every wheel and hides the effect).
  waypoints:
    - {t_s: 0.0, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 0.5, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 2.0, xytheta: [0.3, 0.0, 0.0]}
    - {t_s: 3.0, xytheta: [0.3, 0.0, 0.0]}
    - {t_s: 4.5, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 6.0, xytheta: [0.0, 0.0, 0.0]}
    - {t_s: 6.15, xytheta: [0.2, 0.0, 0.0]}
    - {t_s: 8.0, xytheta: [0.2, 0.0, 0.0]}
    - {t_s: 8.15, xytheta: [0.0, 0.0, 0.0]}
