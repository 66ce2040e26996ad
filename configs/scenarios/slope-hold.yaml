name: slope-hold
description: >-
  Safe means still on a slope: the rover stands on ground inclined by 0.1 rad (5.7 degrees,
  downhill towards +x); the platform impedance (paper eqs. 26-28, 1500 N/m) holds the base at
  its start pose against gravity's pull of about 60 N, the arm holds its pose. The fault suite
  E-stops it here and checks from the emulator's ground truth that the quick-stopped, braked
  wheels keep the rover where it is and the braked arm does not sag.
duration_s: 3.0
config_overrides:
  controller.mode: platform
initial:
  base_xytheta: [0.0, 0.0, 0.0]
  q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]
  steering_rad: [0.0, 0.0, 0.0, 0.0]
setpoint:
  kind: platform
  waypoints:
    - {t_s: 0.0, xytheta: [0.0, 0.0, 0.0]}
terrain:
  default_friction: 1.0
  slope_rad: 0.1
