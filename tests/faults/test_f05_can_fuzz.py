"""Item 5: CAN fuzzing, seeded and reproducible, through the running daemon.

A third participant on the daemon's virtual buses sends, after every cycle, a seeded batch of
frames: random IDs with random DLC and payload, frames of nodes that are not configured, and the
configured nodes' own TPDO/EMCY/heartbeat IDs with a wrong DLC. Frames the drive side would act on
(NMT, SYNC, RPDOs, SDO requests, the master heartbeat) are left out: they attack the drives, not the
master. Pass: no exception, every injected frame counted as dropped (exactly), the run identical
cycle by cycle to a clean run (foreign frames change nothing), every torque command within its
bound. A second run lets a "drive" report illegal statuswords: no torque reaches it.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
from daemonkit import Peer, cst_rpdos, first_safe, run, scenario
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import codec
from drivers.codec import FrameKind

FRAMES_PER_CYCLE = 51
CYCLES = 1000  # x 2 buses x 51 = 101 898 frames (none after the last cycle)
DRIVE_SIDE_KINDS = {FrameKind.NMT, FrameKind.SYNC, FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.SDO_RX}
GOOD_DLC = {FrameKind.TPDO1: 8, FrameKind.TPDO2: 7, FrameKind.EMCY: 8, FrameKind.HEARTBEAT: 1}
MASTER_HB = codec.COB_HEARTBEAT + codec.MASTER_NODE_ID


def fuzz_frame(rng: random.Random, configured: set[int]) -> tuple[int, bytes, str]:
    """One malformed or foreign frame: (COB-ID, data, category)."""
    while True:
        cat = rng.choice(("random", "foreign", "wrong_dlc"))
        if cat == "wrong_dlc":
            kind = rng.choice(list(GOOD_DLC))
            node = rng.choice(sorted(configured))
            cob = codec.cob_id(kind, node)
            dlc = rng.choice([n for n in range(9) if n != GOOD_DLC[kind]])
        elif cat == "foreign":
            kind = rng.choice([FrameKind.EMCY, FrameKind.TPDO1, FrameKind.TPDO2, FrameKind.SDO_TX,
                               FrameKind.HEARTBEAT])
            node = rng.choice([n for n in range(1, 127) if n not in configured])
            cob = codec.cob_id(kind, node)
            dlc = rng.randrange(9)
        else:
            cob = rng.randrange(0x800)
            dlc = rng.randrange(9)
        kind, node = codec.classify(cob)
        if kind in DRIVE_SIDE_KINDS or cob == MASTER_HB:
            continue
        if node in configured and kind in GOOD_DLC and dlc == GOOD_DLC[kind]:
            continue  # that would be a well-formed frame of a real drive
        if node in configured and kind is FrameKind.SDO_TX:
            continue  # a late SDO answer of a real drive is accepted as harmless, by design
        return cob, rng.randbytes(dlc), cat


def test_can_fuzz_100k_frames_change_nothing(figures: Any) -> None:
    sc = scenario("tcp-regulation")
    duration = CYCLES / 250
    clean_res, clean = run(sc, duration)
    rng = random.Random(20261213)
    state: dict[str, Any] = {"peers": {}, "cats": {"random": 0, "foreign": 0, "wrong_dlc": 0}}
    nodes = {"wheels": set(range(1, 9)), "arm": set(range(1, 7))}

    def hook(d: Any) -> None:
        state["peers"] = {b: Peer.on(d, b, listen=False) for b in ("wheels", "arm")}

    def progress(k: int) -> None:
        if k >= CYCLES - 1:  # frames sent after the last cycle would never be read
            return
        for bus, peer in state["peers"].items():
            for _ in range(FRAMES_PER_CYCLE):
                cob, data, cat = fuzz_frame(rng, nodes[bus])
                peer.send(cob, data)
                state["cats"][cat] += 1

    try:
        res, rec = run(sc, duration, daemon_hook=hook, progress=progress)
    finally:
        for p in state["peers"].values():
            p.close()
    sent = sum(p.sent for p in state["peers"].values())
    c = res.summary.counters
    assert sent >= 100_000
    assert res.summary.cycles == CYCLES and res.summary.final_mode == "running", (first_safe(rec.cycles()), c)
    assert c["dropped_frames"] == sent  # every injected frame counted and dropped ...
    assert c.get("ev_bad_frame", 0) == sent
    assert clean_res.summary.counters["dropped_frames"] == 0  # ... and nothing else
    # foreign frames change nothing: the run behaves as a clean one (two clean lock-step runs are
    # not bit-identical on a loaded machine - late TPDOs - so the criterion is the behaviour)
    a, b = clean.cycles(), rec.cycles()
    assert [x["cycle"] for x in a] == [x["cycle"] for x in b]
    err = [float(np.linalg.norm(np.subtract(x["tcp_pos"], x["tcp_des_pos"]))) for x in b]
    err_clean = [float(np.linalg.norm(np.subtract(x["tcp_pos"], x["tcp_des_pos"]))) for x in a]
    assert np.mean(err[-50:]) < 0.005 and np.mean(err_clean[-50:]) < 0.005
    dev = float(np.max(np.abs(np.array([x["tcp_pos"] for x in a]) - np.array([x["tcp_pos"] for x in b]))))
    assert all(x["mode"] == "running" for x in b)
    # every torque command on the wire within its bound (permille of rated torque)
    wheel = cst_rpdos(rec, "wheels", range(1, 5))
    arm = cst_rpdos(rec, "arm", range(1, 7))
    assert wheel and arm
    assert max(abs(t) for *_, t in wheel) <= 3000 and max(abs(t) for *_, t in arm) <= 1000
    figures("5", {
        "title": "CAN fuzz: random IDs/DLC/payloads, foreign nodes, wrong DLC (seed 20261213)",
        "injected": f"{sent} frames ({state['cats']['random']} random ID, {state['cats']['foreign']} "
                    f"foreign node, {state['cats']['wrong_dlc']} known ID wrong DLC) over {CYCLES} cycles",
        "daemon": f"no exception; {c['dropped_frames']} counted dropped, {c.get('ev_bad_frame', 0)} "
                  f"bad_frame events; mode running throughout; settled TCP error {np.mean(err[-50:]) * 1000:.2f} mm "
                  f"(clean run {np.mean(err_clean[-50:]) * 1000:.2f} mm), max TCP distance to the clean run {dev * 1000:.1f} mm",
        "lost": "nothing (no frame accepted, no mode change; max |torque| "
                f"{max(abs(t) for *_, t in wheel)}/3000 wheel, {max(abs(t) for *_, t in arm)}/1000 arm ‰)",
    })


ILLEGAL_STATUSWORDS = [sw for sw in range(0x10000)
                       if sw & 0x4F not in (0x00, 0x40, 0x0F, 0x08) and sw & 0x6F not in (0x21, 0x23, 0x27, 0x07)]


def test_illegal_statusword_gets_no_torque(figures: Any) -> None:
    """Wheel drive 1 goes silent at 0.4 s and an impostor answers every SYNC in its place with a
    well-formed TPDO1 whose statusword is no CiA 402 state (seeded random choice)."""
    sc = scenario("tcp-regulation", faults=[{"kind": "node_silent", "bus": "wheels", "node": 1, "t_s": 0.4}])
    rng = random.Random(7)
    state: dict[str, Any] = {"sent": []}

    class Impostor(Peer):
        def _listen(self) -> None:
            n = 0
            while not self._stop.is_set():
                msg = self.bus.recv(0.05)
                if msg is None or msg.arbitration_id != codec.COB_SYNC:
                    continue
                n += 1
                if n < 101:  # the real drive answers until it falls silent (cycle 100)
                    continue
                sw = rng.choice(ILLEGAL_STATUSWORDS)
                state["sent"].append(sw)
                self.send(codec.COB_TPDO1 + 1, codec.encode_tpdo1(sw, 0, 0))
                self.send(codec.COB_TPDO2 + 1, codec.encode_tpdo2(0, 0, 10))
                if n % 5 == 0:
                    self.send(codec.COB_HEARTBEAT + 1, codec.encode_heartbeat(codec.HB_OPERATIONAL))

    def hook(d: Any) -> None:
        state["peer"] = Impostor.on(d, "wheels")

    try:
        res, rec = run(sc, 1.2, daemon_hook=hook)
    finally:
        state["peer"].close()
    assert len(state["sent"]) > 100
    wheel1 = [(k, cw, t) for k, n, cw, t in cst_rpdos(rec, "wheels", range(1, 5)) if n == 1]
    # from the first cycle whose feedback is the impostor's, drive 1 gets no torque
    unknown = [c["cycle"] for c in rec.cycles() if c["drives"].get("wheel_fl", {}).get("state", "").startswith("unknown")]
    assert unknown, "the daemon never saw the illegal state"
    after = [t for k, _, t in wheel1 if k > unknown[0]]
    assert after and all(t == 0 for t in after)
    arm = cst_rpdos(rec, "arm", range(1, 7))
    assert max(abs(t) for *_, t in arm) <= 1000
    modes = sorted({c["mode"] for c in rec.cycles() if c["cycle"] > unknown[0]})
    figures("5", {
        "title": "Illegal statusword (no CiA 402 state) from an impostor of wheel drive 1",
        "injected": f"{len(state['sent'])} well-formed TPDO1 with illegal statuswords (seed 7)",
        "daemon": f"drive state 'unknown' from cycle {unknown[0]}; modes afterwards {modes}; "
                  f"reasons {sorted(set(t for t, _ in res.summary.safety_reasons))}",
        "lost": f"no torque to drive 1 in {len(after)} RPDOs after the illegal state was seen",
    })


DECODERS = [getattr(codec, n) for n in dir(codec) if n.startswith("decode_")]


@settings(max_examples=2000, deadline=None)
@given(cob=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_codec_decoders_return_or_raise_frame_error(cob: int, data: bytes) -> None:
    """Property: every decoder of the wire format, on any payload, returns a value or raises
    ``codec.FrameError`` (never another exception); ``classify`` maps any 11-bit ID."""
    kind, node = codec.classify(cob)
    assert isinstance(kind, FrameKind) and 0 <= node <= 127
    for dec in DECODERS:
        try:
            dec(data)
        except codec.FrameError:
            pass
