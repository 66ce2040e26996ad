# The same rover on the emulated buses of `rover-hil sim`: python-can interface rover_hil_burst
# (UDP multicast, hop limit 0, one datagram per burst; see docs/can.md). The default config of
# `rover-hil sim`, `emulator` and `replay`. Each bus has its own UDP port.
rover_id: lru
rate_hz: 250
buses:
  wheels: {interface: rover_hil_burst, channel: 239.74.163.2, port: 43113, bitrate: 1000000, load_budget: 0.7}
  arm: {interface: rover_hil_burst, channel: 239.74.163.2, port: 43114, bitrate: 1000000, load_budget: 0.7}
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
  # The emulator shares 2 cores with the daemon (and CI): the daemon's wall-clock staleness is
  # longer than on the rover itself (lru.yaml: 100 ms); lock-step staleness is still stale_cycles.
  heartbeat_timeout_ms: 500
  # The drives' watchdog on the master's heartbeat: a dead or stopped daemon leaves every drive on
  # its last torque for this long. 100 ms keeps the TCP within 1 mm when the daemon is killed with
  # the arm in motion (500 ms let it fall 25-114 mm: tests/faults/test_f13_safe_still.py); a
  # stall of the daemon this long on a shared machine is a safe stop, never motion.
  master_heartbeat_ms: 100
  setpoint_ttl_max_s: 1.0
  workspace_radius_m: 1.2
loop:
  receive_timeout_ms: 3.0
  # real time against the emulator: it answers each SYNC at once (sampled at the SYNC, as a real
  # drive does), in well under a millisecond here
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
