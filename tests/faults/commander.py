"""Subprocess of the zenoh test: an operator peer that connects to the daemon and streams setpoints.

``python commander.py ENDPOINT POS_X POS_Y POS_Z QW QX QY QZ SEQ0 RATE_HZ LOG [REPLAY_SEQ REPLAY_NS]``

Sends ``rover/lru/cmd/setpoint`` (TCP kind, TTL 0.3 s) at RATE_HZ with seq SEQ0, SEQ0+1, ...; it also
subscribes to the telemetry so the daemon has a remote subscriber to publish to. Each sent
(seq, issued_ns) is appended to LOG. With REPLAY_SEQ/REPLAY_NS it first re-sends that old command
(a stale replay, 5 cm off in y so that executing it would show). Runs until killed.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh


def main() -> int:
    ep = sys.argv[1]
    pos = [float(v) for v in sys.argv[2:5]]
    quat = [float(v) for v in sys.argv[5:9]]
    seq = int(sys.argv[9])
    rate = float(sys.argv[10])
    log = open(sys.argv[11], "a", buffering=1)  # noqa: SIM115
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    got = [0]
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("rover/lru/tlm/**", lambda _smp: got.__setitem__(0, got[0] + 1))
        pub = s.declare_publisher("rover/lru/cmd/setpoint")
        time.sleep(0.3)  # let the session establish
        if len(sys.argv) > 13:
            old = {"seq": int(sys.argv[12]), "issued_ns": int(sys.argv[13]), "ttl_s": 0.3, "kind": "tcp",
                   "pos_m": [pos[0], pos[1] + 0.05, pos[2]], "quat_wxyz": quat}
            pub.put(json.dumps(old))
            log.write(json.dumps({"replay": True, "seq": old["seq"], "issued_ns": old["issued_ns"]}) + "\n")
        while True:
            now = time.time_ns()
            cmd = {"seq": seq, "issued_ns": now, "ttl_s": 0.3, "kind": "tcp", "pos_m": pos, "quat_wxyz": quat}
            pub.put(json.dumps(cmd))
            log.write(json.dumps({"seq": seq, "issued_ns": now, "tlm": got[0]}) + "\n")
            seq += 1
            time.sleep(1.0 / rate)
    del sub
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
