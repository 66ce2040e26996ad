# The rover of configs/lru.yaml on virtual SocketCAN buses: vcan0 = wheels, vcan1 = arm. For the
# SocketCAN test set (tests/vcan/) on a kernel with vcan, or in the VM of scripts/vcan-vm
# (docs/vcan.md): `scripts/vcan-vm rover-hil sim --config configs/vcan.yaml --fast`.
# Validated by rover_hil.config (unknown keys are errors). Units are in the key names.
rover_id: lru
rate_hz: 250
buses:
  wheels: {interface: socketcan, channel: vcan0, bitrate: 1000000, load_budget: 0.7}
  arm: {interface: socketcan, channel: vcan1, bitrate: 1000000, load_budget: 0.7}
urdf: urdf/lru.urdf
eds:
  cst: eds/cia402_cst.eds
  csp: eds/cia402_csp.eds
actuators:
  - {name: wheel_fl, joint: wheel_fl_joint, bus: wheels, node: 1, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 3000}
  - {name: wheel_fr, joint: wheel_fr_joint, bus: wheels, node: 2, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 3000}
  - {name: wheel_rl, joint: wheel_rl_joint, bus: wheels, node: 3, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 3000}
  - {name: wheel_rr, joint: wheel_rr_joint, bus: wheels, node: 4, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 3000}
  - {name: steer_fl, joint: steer_fl_joint, bus: wheels, node: 5, mode: csp, gear_ratio: 150, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 2000, tpdo2_every: 5, position_limits_rad: [-1.6, 1.6]}
  - {name: steer_fr, joint: steer_fr_joint, bus: wheels, node: 6, mode: csp, gear_ratio: 150, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 2000, tpdo2_every: 5, position_limits_rad: [-1.6, 1.6]}
  - {name: steer_rl, joint: steer_rl_joint, bus: wheels, node: 7, mode: csp, gear_ratio: 150, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 2000, tpdo2_every: 5, position_limits_rad: [-1.6, 1.6]}
  - {name: steer_rr, joint: steer_rr_joint, bus: wheels, node: 8, mode: csp, gear_ratio: 150, counts_per_rev: 4096, rated_torque_nm: 0.1, max_torque_permille: 2000, tpdo2_every: 5, position_limits_rad: [-1.6, 1.6]}
  - {name: arm_1, joint: arm_joint_1, bus: arm, node: 1, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.18, max_torque_permille: 1000}
  - {name: arm_2, joint: arm_joint_2, bus: arm, node: 2, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.18, max_torque_permille: 1000}
  - {name: arm_3, joint: arm_joint_3, bus: arm, node: 3, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.18, max_torque_permille: 1000}
  - {name: arm_4, joint: arm_joint_4, bus: arm, node: 4, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.068, max_torque_permille: 1000}
  - {name: arm_5, joint: arm_joint_5, bus: arm, node: 5, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.068, max_torque_permille: 1000}
  - {name: arm_6, joint: arm_joint_6, bus: arm, node: 6, mode: cst, gear_ratio: 100, counts_per_rev: 4096, rated_torque_nm: 0.068, max_torque_permille: 1000}
controller:
  mode: whole_body
  tcp_frame: tcp
  steering_rad: [0.0, 0.0, 0.0, 0.0]
  impedance: {stiffness_trans_n_m: 450.0, stiffness_rot_nm_rad: 12.5, damping_ratio: 0.5, feedforward: false}
  platform: {stiffness: [1500.0, 1500.0, 300.0], damping: [300.0, 300.0, 60.0]}
  nullspace: {stiffness_nm_rad: 20.0, damping_nms_rad: 0.0, weighting: dynamic}
  allocation:
    q_u: power
    power_eps: 0.001
    q_r: [1, 1, 1, 1, 1, 1]
    q_n: [0, 1, 1, 1, 1, 1, 1]
    q_r_platform: [1000, 1000, 1000]
    solver: daqp
    fallback: piqp
    joint_range: false
  limits:
    wheel_force_n: 100.0
    arm_torque_nm: [18.0, 18.0, 18.0, 6.8, 6.8, 6.8]
safety:
  stale_cycles: 3
  deadline_miss_limit: 5
  heartbeat_timeout_ms: 100
  master_heartbeat_ms: 50
  setpoint_ttl_max_s: 1.0
  workspace_radius_m: 1.2
loop:
  receive_timeout_ms: 2.0
  realtime_feedback: same_sync
  sched_fifo: false
telemetry:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
  decimation: 10
  commands: {enabled: false}
recorder:
  chunk_size_bytes: 65536
  max_chunk_duration_s: 0.5
  queue_size: 8192
