"""The emulator over real python-can ``virtual`` buses, driven by a tiny scripted master.

The master here is deliberately minimal (NMT start, enable by controlword, RPDO1 + master
heartbeat + SYNC on every bus each cycle) so these tests exercise the emulator and not the
daemon.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from drivers import codec
from drivers.bus import open_bus
from drivers.codec import FrameKind
from drivers.spec import BusSpec
from rover_hil.config.rover import RoverConfig, load_config
from rover_hil.config.scenario import Scenario, load_scenario, parse_scenario
from sim_backend.emulator import Emulator, EmulatorStats

ROOT = Path(__file__).resolve().parents[1]
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE = 0x0006, 0x0007, 0x000F


@pytest.fixture(scope="module")
def cfg() -> RoverConfig:
    return load_config(ROOT / "configs" / "sim.yaml")


class ScriptedMaster:
    """Sends, per cycle and bus: master heartbeat, RPDO1 of every node, SYNC; then collects the
    replies of the cycle (until every operational node's TPDO1 came, or a timeout)."""

    def __init__(self, cfg: RoverConfig, channels: dict[str, str]) -> None:
        self.cfg = cfg
        self.buses = {n: can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
                      for n, ch in channels.items()}
        self.acts = {n: [a for a in cfg.actuators if a.bus == n] for n in channels}
        self.frames: dict[str, list[tuple[int, int, bytes]]] = {n: [] for n in channels}  # (cycle, id, data)

    def _drain(self, name: str, cycle: int, want: set[int], timeout_s: float) -> None:
        bus = self.buses[name]
        deadline = time.monotonic() + timeout_s
        while want:
            msg = bus.recv(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                return
            self.frames[name].append((cycle, msg.arbitration_id, bytes(msg.data)))
            kind, node = codec.classify(msg.arbitration_id)
            if kind is FrameKind.TPDO1:
                want.discard(node)

    def cycle(self, k: int, torque_permille: Callable[[int, str], int], *, silent_ok: bool = False) -> None:
        for name, bus in self.buses.items():
            if k == 0:
                bus.send(can.Message(arbitration_id=0, data=codec.encode_nmt(codec.NMT_START, 0),
                                     is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x77F, data=bytes([0x05]), is_extended_id=False))
            cw = CW_SHUTDOWN if k < 2 else CW_SWITCH_ON if k < 3 else CW_ENABLE
            for a in self.acts[name]:
                if a.mode == "cst":
                    data = codec.encode_rpdo1_cst(cw, torque_permille(k, a.name))
                else:
                    data = codec.encode_rpdo1_csp(cw, 0)
                bus.send(can.Message(arbitration_id=0x200 + a.node, data=data, is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        for name in self.buses:
            want = {a.node for a in self.acts[name]} if k > 0 else set()
            self._drain(name, k, want, 0.3 if not silent_ok else 0.05)
        if k == 0:  # let the boot-up/first answers settle
            for name in self.buses:
                self._drain(name, k, {-1}, 0.02)

    def close(self) -> None:
        for b in self.buses.values():
            b.shutdown()

    def pdo_stream(self, name: str) -> list[tuple[int, int, bytes]]:
        """TPDO1/TPDO2 frames only (heartbeats are on the wall clock)."""
        return [f for f in self.frames[name]
                if codec.classify(f[1])[0] in (FrameKind.TPDO1, FrameKind.TPDO2)]


def run_closed(cfg: RoverConfig, scenario: Scenario, cycles: int,
               torque: Callable[[int, str], int] = lambda k, n: 0, *, silent_ok: bool = False,
               truth: list | None = None, watchdog: str = "off",
               ) -> tuple[ScriptedMaster, EmulatorStats, Emulator]:
    tag = uuid.uuid4().hex[:8]
    channels = {n: f"emu-{n}-{tag}" for n in cfg.buses}
    drive_buses = {n: open_bus(BusSpec(n, "virtual", ch)) for n, ch in channels.items()}
    master = ScriptedMaster(cfg, channels)
    sink = None if truth is None else (lambda c, t, d: truth.append((c, t, d)))
    emu = Emulator(cfg, scenario, buses=drive_buses, truth_sink=sink, watchdog=watchdog)
    result: dict[str, EmulatorStats] = {}
    th = threading.Thread(target=lambda: result.setdefault("s", emu.run(max_cycles=cycles, idle_timeout_s=3.0)))
    th.start()
    try:
        for k in range(cycles):
            master.cycle(k, torque, silent_ok=silent_ok)
    finally:
        th.join(10.0)
        emu.close()
        master.close()
        for b in drive_buses.values():
            b.shutdown()
    return master, result["s"], emu


def _scenario(text: str) -> Scenario:
    return parse_scenario("name: test\nduration_s: 2.0\n" + text)


def test_drives_enable_and_wheel_torque_moves_rover(cfg: RoverConfig) -> None:
    truth: list = []
    # 500 permille of 10 Nm = 5 Nm on every wheel from cycle 10 on: the rover drives forward
    master, stats, _ = run_closed(cfg, load_scenario("tcp-regulation"), 60,
                                  lambda k, n: 500 if (k >= 10 and n.startswith("wheel")) else 0,
                                  truth=truth)
    assert stats.cycles == 60 and stats.exit_reason == "max_cycles"
    tp = [f for f in master.frames["wheels"] if codec.classify(f[1])[0] is FrameKind.TPDO1]
    last = {codec.classify(i)[1]: codec.decode_tpdo1(d) for _, i, d in tp[-8:]}
    assert set(last) == set(range(1, 9))
    assert all(s.statusword & 0x6F == 0x27 for s in last.values()), "operation enabled"
    assert last[1].torque_permille == 500
    assert truth[-1][2]["base_xytheta"][0] > 0.005
    assert truth[-1][1] == 59 * cfg.period_ns and truth[-1][2]["cycle"] == 59


def test_determinism_identical_tpdo_streams(cfg: RoverConfig) -> None:
    sc = _scenario("""
terrain: {default_friction: 1.0, patches: [{x_m: [-10, 0], y_m: [-10, 10], friction: 0.3}]}
wrenches: [{body: tcp, t_s: [0.05, 0.2], force_n: [10, 0, 5], profile: half_sine}]
faults: [{kind: corrupt_frames, bus: arm, node: 3, t_s: [0.1, 0.2], probability: 0.5, seed: 3}]
""")
    def torque(k: int, n: str) -> int:
        return (300 + 7 * (k % 5)) if n.startswith("wheel") else (k % 11) - 5
    runs = [run_closed(cfg, sc, 70, torque)[0] for _ in range(2)]
    for bus in cfg.buses:
        a, b = runs[0].pdo_stream(bus), runs[1].pdo_stream(bus)
        assert len(a) > 60 * 6
        assert a == b


def test_silent_node_sends_nothing(cfg: RoverConfig) -> None:
    sc = _scenario("faults: [{kind: node_silent, bus: wheels, node: 3, t_s: 0.08}]")  # cycle 20
    master, stats, _ = run_closed(cfg, sc, 40, silent_ok=True)
    from3 = [c for c, i, _ in master.frames["wheels"] if i in (0x183, 0x283, 0x703)]
    assert from3, "node 3 spoke before the fault"
    assert max(from3) < 20
    others = [c for c, i, _ in master.frames["wheels"] if i == 0x184]
    assert max(others) == 39


def test_corrupted_frames_are_the_seeded_ones(cfg: RoverConfig) -> None:
    text = "faults: [{kind: corrupt_frames, bus: arm, node: 2, t_s: [0.02, 0.12], probability: 0.4, seed: 11}]"
    runs = [run_closed(cfg, _scenario(text), 40) for _ in range(2)]
    hits = [[(f.cycle, f.arbitration_id, f.detail) for f in r[1].faults if f.action == "corrupted"]
            for r in runs]
    assert hits[0] == hits[1] and 3 <= len(hits[0]) <= 30
    assert {h[1] for h in hits[0]} <= {0x182, 0x282}
    # a clean run differs from the faulted one exactly in those frames of node 2
    clean = run_closed(cfg, _scenario(""), 40)[0]
    faulted = runs[0][0]
    diff = [(x, y) for x, y in zip(clean.pdo_stream("arm"), faulted.pdo_stream("arm"), strict=True) if x != y]
    assert diff and all(x[1] in (0x182, 0x282) and x[1] == y[1] for x, y in diff)
    assert len(diff) == len([h for h in hits[0] if h[1] in (0x182, 0x282)])


def test_drive_fault_sends_emcy_and_fault_status(cfg: RoverConfig) -> None:
    sc = _scenario("faults: [{kind: drive_fault, bus: arm, node: 2, t_s: 0.06, error_code: 0x2310}]")
    master, stats, _ = run_closed(cfg, sc, 30)
    emcy = [(c, codec.decode_emcy(d)) for c, i, d in master.frames["arm"] if i == 0x082]
    assert emcy and emcy[0][1].error_code == 0x2310
    tp = [codec.decode_tpdo1(d) for c, i, d in master.frames["arm"] if i == 0x182 and c > 20]
    assert tp and all(s.statusword & 0x4F == 0x08 for s in tp), "statusword shows FAULT"
    tp2 = [codec.decode_tpdo2(d) for c, i, d in master.frames["arm"] if i == 0x282 and c > 20]
    assert tp2 and all(t.error_code == 0x2310 for t in tp2)


def test_dropped_frames_and_bus_off(cfg: RoverConfig) -> None:
    sc = _scenario("""
faults:
  - {kind: drop_frames, bus: wheels, node: 1, t_s: [0.02, 0.06], probability: 1.0, seed: 1}
  - {kind: bus_off, bus: arm, t_s: 0.1}
""")
    master, stats, _ = run_closed(cfg, sc, 36, silent_ok=True)
    tp1 = sorted({c for c, i, _ in master.frames["wheels"] if i == 0x181})
    assert not any(5 <= c < 15 for c in tp1) and 16 in tp1 and 4 in tp1
    arm_after = [(c, i) for c, i, _ in master.frames["arm"] if c > 26]
    assert arm_after == []
    assert any(f.action == "bus_off" for f in stats.faults)


def test_watchdog_quick_stop_on_master_heartbeat_loss(cfg: RoverConfig) -> None:
    """The master stops its heartbeat (SYNC and RPDOs go on): every drive trips with EMCY 0x8130,
    the wheels get zero torque (they roll on), the arm joints are held."""
    tag = uuid.uuid4().hex[:8]
    channels = {n: f"wd-{n}-{tag}" for n in cfg.buses}
    drive_buses = {n: open_bus(BusSpec(n, "virtual", ch)) for n, ch in channels.items()}
    master = ScriptedMaster(cfg, channels)
    truth: list = []
    emu = Emulator(cfg, _scenario(""), buses=drive_buses, watchdog="quick_stop",
                   truth_sink=lambda c, t, d: truth.append(d))
    th = threading.Thread(target=lambda: emu.run(max_cycles=40, idle_timeout_s=3.0))
    th.start()
    try:
        for k in range(40):
            if k == 20:  # heartbeat gone: 0x1016:1 consumer time is 50 ms
                for b in master.buses.values():
                    b.send = lambda msg, timeout=None, _s=b.send: (  # type: ignore[method-assign]
                        None if msg.arbitration_id == 0x77F else _s(msg, timeout))
                time.sleep(0.12)
            master.cycle(k, lambda k, n: 400 if n.startswith("wheel") else 0)
    finally:
        th.join(10.0)
        emu.close()
        master.close()
        for b in drive_buses.values():
            b.shutdown()
    emcy = {codec.classify(i)[1] for c, i, d in master.frames["wheels"]
            if codec.classify(i)[0] is FrameKind.EMCY and codec.decode_emcy(d).error_code == 0x8130}
    assert emcy == set(range(1, 9))
    assert truth[15]["wheel_torque"][0] == pytest.approx(4.0)
    assert truth[-1]["wheel_torque"] == [0.0, 0.0, 0.0, 0.0]
    assert emu.nodes["arm"][2].command.reaction == "quick_stop"



def test_emulator_process_writes_truth_mcap(tmp_path: Path) -> None:
    """run_emulator_process (the `rover-hil emulator` body) on a virtual-bus copy of sim.yaml:
    every cycle's truth in the MCAP file, log time = cycle * period."""
    import yaml
    from mcap.reader import make_reader

    from rover_hil.sim.emulator_process import run_emulator_process

    data = yaml.safe_load((ROOT / "configs" / "sim.yaml").read_text())
    tag = uuid.uuid4().hex[:8]
    channels = {n: f"proc-{n}-{tag}" for n in data["buses"]}
    data["buses"] = {n: {"interface": "virtual", "channel": ch} for n, ch in channels.items()}
    data["urdf"] = str(ROOT / "configs" / "urdf" / "lru.urdf")
    data["eds"] = {m: str(ROOT / "configs" / "eds" / f"cia402_{m}.eds") for m in ("cst", "csp")}
    cfg_path = tmp_path / "virtual.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = load_config(cfg_path)
    out = tmp_path / "truth.mcap"
    rc: dict[str, int] = {}
    th = threading.Thread(target=lambda: rc.setdefault("rc", run_emulator_process(
        str(cfg_path), "platform-push", truth_log=str(out), watchdog="off", idle_timeout_s=2.0,
        max_cycles=25)))
    master = ScriptedMaster(cfg, channels)
    th.start()
    # virtual buses drop frames sent before the receiver exists: wait for the drives' boot-up
    assert master.buses["wheels"].recv(30.0) is not None
    try:
        for k in range(25):
            master.cycle(k, lambda k, n: 0)
    finally:
        th.join(20.0)
        master.close()
    assert rc["rc"] == 0
    with out.open("rb") as f:
        msgs = [(ch.topic, m.log_time) for _, ch, m in make_reader(f).iter_messages()]
    assert [t for t, _ in msgs] == ["/rover/lru/sim/truth"] * 25
    assert [lt for _, lt in msgs] == [k * cfg.period_ns for k in range(25)]


def test_delayed_frames_arrive_later(cfg: RoverConfig) -> None:
    # TPDOs of arm node 2 in cycles 10..14 held back by 10 ms = 3 cycles at 250 Hz
    sc = _scenario("faults: [{kind: delay_frames, bus: arm, node: 2, t_s: [0.04, 0.06], "
                   "probability: 1.0, seed: 0, delay_ms: 10}]")
    master, stats, _ = run_closed(cfg, sc, 30, silent_ok=True)
    delayed = [f for f in stats.faults if f.action == "delayed"]
    assert {f.cycle for f in delayed} == set(range(10, 15))
    assert all(f.detail == "3 cycle(s)" for f in delayed)
    got = [c for c, i, _ in master.frames["arm"] if i == 0x182]
    # the master labels a frame with the cycle it was received in: nothing from node 2 while
    # the first held frames are in flight, then they come late, and none is lost
    assert not any(c in (10, 11) for c in got)
    assert got == sorted(got) and len(got) == 30
    assert got[-1] == 29


def test_master_syncing_one_bus_only_is_not_starved(cfg: RoverConfig) -> None:
    """SYNC on the wheels bus only (the arm bus stays silent): the emulator still steps, one
    cycle behind, and answers the wheels bus."""
    tag = uuid.uuid4().hex[:8]
    channels = {n: f"one-{n}-{tag}" for n in cfg.buses}
    drive_buses = {n: open_bus(BusSpec(n, "virtual", ch)) for n, ch in channels.items()}
    master = ScriptedMaster(cfg, channels)
    del master.buses["arm"]  # never talks on the arm bus
    emu = Emulator(cfg, _scenario(""), buses=drive_buses, watchdog="off")
    result: dict[str, EmulatorStats] = {}
    th = threading.Thread(target=lambda: result.setdefault("s", emu.run(idle_timeout_s=0.5)))
    th.start()
    try:
        for k in range(12):
            master.cycle(k, lambda k, n: 0, silent_ok=True)
        master._drain("wheels", 12, {-1}, 0.3)  # answers that came after the last short window
    finally:
        th.join(10.0)
        emu.close()
        master.close()
        for b in drive_buses.values():
            b.shutdown()
    assert result["s"].exit_reason == "idle"
    assert result["s"].cycles == 11  # every SYNC but the last stepped a cycle
    tp1 = [c for c, i, _ in master.frames["wheels"] if i == 0x181]
    assert len(tp1) >= 10
