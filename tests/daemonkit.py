"""Shared helpers of the fault suite: in-memory recorder, scenario variants, in-process runs, and a
third participant on a run's virtual CAN bus (injector / sniffer).

Everything here drives real parts: the daemon, the pybullet emulator and python-can ``virtual`` buses
(``rover_hil.inproc.run_inprocess``). The third participant is a real ``VirtualBus`` on the same
channel, so whatever it sends reaches the daemon *and* the emulator like any other frame.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import can
import yaml
from can.interfaces.virtual import VirtualBus

from drivers import codec
from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario, parse_scenario
from rover_hil.daemon.loop import Daemon
from rover_hil.recorder.memory import MemoryRecorder
from rover_hil.sim.inproc import run_inprocess
from rover_hil.telemetry.commands import CommandValidator
from rover_hil.telemetry.link import CommandInbox

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
CYCLE_TOPIC = "/rover/lru/tlm/cycle"
# Lock-step runs on a loaded 2-core machine: wall-clock supervision (heartbeat age, master
# heartbeat) relaxed where the criterion is not about time, so scheduling noise cannot trip it.
ROBUST = {"safety.heartbeat_timeout_ms": 2000, "safety.master_heartbeat_ms": 4000}


class MemRecorder(MemoryRecorder):
    """The in-memory recorder with the helpers the fault tests read it with."""

    def __init__(self, keep_raw: bool = True) -> None:
        super().__init__()
        self.keep_raw = keep_raw

    def record_many(self, items: Any) -> bool:
        if not self.keep_raw:
            items = [it for it in items if "/raw/" not in it[0]]
        return super().record_many(items)

    def cycles(self) -> list[dict]:
        return [m for _, m in self.of(CYCLE_TOPIC)]

    def raw(self, bus: str) -> list[dict]:
        return [m for _, m in self.of(f"/rover/lru/raw/can/{bus}")]

    def events(self, name: str) -> list[str]:
        return [m["message"] for _, m in self.of(f"/rover/lru/evt/{name}")]


def scenario(name: str = "tcp-regulation", **changes: Any):
    """A shipped scenario with top-level fields replaced (e.g. ``faults=[...]``)."""
    sc = load_scenario(name)
    if not changes:
        return sc
    data = yaml.safe_load(sc.source_yaml)
    data.update(changes)
    return parse_scenario(yaml.safe_dump(data), stem=name)


def config(sc: Any, overrides: dict[str, Any] | None = None):
    cfg = sc.apply(load_config(CONFIGS / "sim.yaml"))
    return cfg.with_overrides(overrides) if overrides else cfg


def run(sc: Any, duration_s: float, *, overrides: dict[str, Any] | None = ROBUST,
        recorder: MemRecorder | None = None, **kw: Any) -> tuple[Any, MemRecorder]:
    """``run_inprocess`` (lock-step) of ``sc`` with an in-memory recorder."""
    rec = recorder if recorder is not None else MemRecorder()
    res = run_inprocess(config(sc, overrides), sc, duration_s=duration_s, recorder=rec, **kw)
    return res, rec


class RealtimeDaemon(Daemon):
    """The daemon on its ``realtime`` clock (``run_inprocess`` builds it with ``fast``)."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        kw["clock"] = "realtime"
        super().__init__(*args, **kw)


def first_safe(cycles: list[dict]) -> int | None:
    return next((c["cycle"] for c in cycles if c["mode"] == "safe"), None)


def wheel_rpdos(rec: MemRecorder, after: int = -1) -> list[tuple[int, int, int, int]]:
    """(cycle, node, controlword, torque permille) of every wheel-drive RPDO sent after ``after``."""
    out = []
    for m in rec.raw("wheels"):
        if m["cycle"] <= after:
            continue
        for f in m["frames"]:
            if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x204:
                r = codec.decode_rpdo1_cst(bytes.fromhex(f["data"]))
                out.append((m["cycle"], f["id"] - 0x200, r.controlword, r.target_torque_permille))
    return out


def cst_rpdos(rec: MemRecorder, bus: str, nodes: range) -> list[tuple[int, int, int, int]]:
    """(cycle, node, controlword, torque permille) of every CST RPDO the daemon sent on ``bus``."""
    out = []
    for m in rec.raw(bus):
        for f in m["frames"]:
            if f["dir"] == "tx" and f["id"] - 0x200 in nodes:
                r = codec.decode_rpdo1_cst(bytes.fromhex(f["data"]))
                out.append((m["cycle"], f["id"] - 0x200, r.controlword, r.target_torque_permille))
    return out


def reasons(res: Any) -> list[str]:
    return [t for t, _ in res.summary.safety_reasons]


class Peer:
    """A third participant on a run's virtual bus: sends frames and records everything it hears.

    ``frames`` holds ``(t_wall_s, arbitration_id, bytes, is_error_frame)`` of every frame heard (the
    virtual bus stamps each frame with ``time.time()`` when it is sent).
    """

    def __init__(self, channel: str, *, listen: bool = True) -> None:
        self.bus = VirtualBus(channel=channel, receive_own_messages=False, rx_queue_size=0,
                              preserve_timestamps=False, protocol=can.CanProtocol.CAN_20)
        self.frames: list[tuple[float, int, bytes, bool]] = []
        self.sent = 0
        self._stop = threading.Event()
        self._th: threading.Thread | None = None
        if listen:
            self._th = threading.Thread(target=self._listen, name="faults-peer", daemon=True)
            self._th.start()

    @classmethod
    def on(cls, daemon: Any, bus: str, **kw: Any) -> Peer:
        return cls(daemon.buses[bus].spec.channel, **kw)

    def _listen(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_error_frame))

    def send(self, arbitration_id: int, data: bytes, *, dlc: int | None = None, error: bool = False) -> None:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                          is_error_frame=error, dlc=len(data) if dlc is None else dlc)
        self.bus.send(msg)
        self.sent += 1

    def close(self) -> None:
        self._stop.set()
        if self._th is not None:
            self._th.join(2)
        self.bus.shutdown()


def wait_until(pred: Any, timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


class FakeRun:
    """The daemon against ``drivers.fake.FakeDrives`` (no physics) on run-unique virtual buses.

    For drive-side states the emulator cannot be put in (a drive that starts in fault, a drive whose
    heartbeat stops while its TPDOs go on). ``fakes[bus]`` are the drive sides; ``peers[bus]`` sniff
    every frame; ``daemon`` is built but not started. The fakes run on the wall clock, so their
    master-heartbeat watchdog gets 500 ms unless ``overrides`` say otherwise (a shared machine
    stalls a thread for 100 ms now and then; sim.yaml's 100 ms is judged by item 13).
    """

    def __init__(self, overrides: dict[str, Any] | None = None, *, clock: str = "fast",
                 recorder: MemRecorder | None = None, sniff: bool = True) -> None:
        from drivers.bus import open_bus
        from drivers.fake import FakeDrives
        from drivers.master import DriveBus
        from rover_hil.config.drives import actuator_spec, bus_spec
        from rover_hil.sim.inproc import virtual_config

        cfg = load_config(CONFIGS / "sim.yaml").with_overrides({"safety.master_heartbeat_ms": 500, **(overrides or {})})
        self.cfg = vcfg = virtual_config(cfg)
        self.rec = recorder if recorder is not None else MemRecorder()
        self.fake_buses = {n: open_bus(bus_spec(n, b)) for n, b in vcfg.buses.items()}
        self.fakes = {n: FakeDrives(self.fake_buses[n], [actuator_spec(a) for a in vcfg.actuators if a.bus == n])
                      for n in vcfg.buses}
        self.peers = {n: Peer(b.channel) for n, b in vcfg.buses.items()} if sniff else {}
        sc = load_scenario("tcp-regulation")  # its initial arm pose: away from singularities
        arm = [a for a in vcfg.actuators if a.bus == "arm"]
        for a, q in zip(arm, sc.initial.q_arm_rad, strict=True):
            self.fakes["arm"]._q[a.node] = float(q)
        eds_dir = vcfg.eds_path("cst").parent

        def factory(name: str) -> Any:
            acts = [actuator_spec(a) for a in vcfg.actuators if a.bus == name]
            return DriveBus(bus_spec(name, vcfg.buses[name]), acts, eds_dir,
                            heartbeat_timeout_ms=vcfg.safety.heartbeat_timeout_ms,
                            master_heartbeat_consumer_ms=vcfg.safety.master_heartbeat_ms,
                            receive_timeout_s=vcfg.loop.receive_timeout_ms / 1000.0)

        self.daemon = Daemon(vcfg, scenario=sc, clock=clock, bus_factory=factory, recorder=self.rec)  # type: ignore[arg-type]

    def node(self, bus: str, node_id: int) -> Any:
        return self.fakes[bus].server.nodes[node_id]

    def start_drives(self) -> None:
        for f in self.fakes.values():
            f.start()

    def close(self) -> None:
        try:
            self.daemon.stop()
        finally:
            for f in self.fakes.values():
                f.stop()
            for b in self.fake_buses.values():
                b.shutdown()
            for p in self.peers.values():
                p.close()

    def __enter__(self) -> FakeRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_command_channel(d: Any, queue_size: int = 16) -> CommandInbox:
    """Give a started daemon an operator command channel without zenoh: the real validator (TTL
    bound 1 s, workspace sphere of 1.2 m around the shoulder) and a real inbox the test puts
    payloads into, as the zenoh subscriber would. Returns the inbox."""
    d.operator.validator = CommandValidator(rover_id="lru", ttl_max_s=1.0, workspace_center_m=(0, 0, 0.6),
                                            workspace_radius_m=1.2)
    d.operator.inbox = CommandInbox(queue_size)
    return d.operator.inbox
