"""The secured command channel with real zenoh sessions on 127.0.0.1 (TLS, auth, access control).

The daemon side runs the shipped ``configs/zenoh/router-*.json5`` (paths and port rewritten into a
tmp dir), the operator and viewer the shipped client configs. Certificates come from
``scripts/make_test_ca.sh``. Multicast scouting is off in every config; nothing leaves loopback.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from rover_hil.telemetry.commands import (
    CommandValidator,
    Rejected,
    RejectReason,
    SetpointCommand,
    load_zenoh_config,
)

zenoh = pytest.importorskip("zenoh")

REPO = Path(__file__).resolve().parents[1]
ZENOH_DIR = REPO / "configs" / "zenoh"
SCRIPT = REPO / "scripts" / "make_test_ca.sh"
PASSWORDS = {"operator": "op-pw-test", "viewer": "view-pw-test"}
CMD_ESTOP = "rover/lru/cmd/estop"
CMD_SETPOINT = "rover/lru/cmd/setpoint"
TLM_CYCLE = "rover/lru/tlm/cycle"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the test CA (scripts/make_test_ca.sh)")
    out = tmp_path_factory.mktemp("pki")
    subprocess.run(["bash", str(SCRIPT), str(out), "2"], check=True, capture_output=True)
    creds = out / "credentials.txt"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rewrite(cfg: dict, pki: Path, port: int) -> dict:
    """Point the shipped config's file paths at ``pki`` and its endpoint at ``port``."""
    text = json.dumps(cfg)
    text = text.replace("configs/zenoh/certs/", f"{pki}/")
    text = text.replace("configs/zenoh/credentials.txt", str(pki / "credentials.txt"))
    text = text.replace("127.0.0.1:7447", f"127.0.0.1:{port}")
    out = json.loads(text)
    out.setdefault("scouting", {})["timeout"] = 1500  # client: fail fast when refused
    return out


def _open(cfg: dict):
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


class Inbox:
    """Daemon-side command subscriber: (key, payload, recv_ns) tuples, like the daemon's inbox."""

    def __init__(self, session, key_expr: str) -> None:
        self.items: list[tuple[str, bytes, int]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p, _ in self.items]

    def wait_for(self, payload: bytes, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if payload in self.payloads():
                return True
            time.sleep(0.01)
        return False


def _wait_connected(session, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            return
        time.sleep(0.01)
    raise AssertionError("client session did not connect")


@pytest.fixture(params=["password", "mtls"])
def secured(request, pki):
    """(daemon session, inbox, make_client(role) -> session) for each auth mode."""
    mode = request.param
    port = _free_port()
    router = _rewrite(load_zenoh_config(ZENOH_DIR / f"router-{mode}.json5"), pki, port)
    daemon = _open(router)
    inbox = Inbox(daemon, "rover/lru/cmd/**")
    opened = [daemon]

    def make_client(role: str, password: str | None = None):
        cfg = _rewrite(load_zenoh_config(ZENOH_DIR / f"client-{role}-{mode}.json5"), pki, port)
        if mode == "password":
            cfg["transport"]["auth"]["usrpwd"]["password"] = password or PASSWORDS[role]
        s = _open(cfg)
        opened.append(s)
        _wait_connected(s)
        return s

    yield mode, daemon, inbox, make_client, port
    for s in reversed(opened):
        s.close()


def test_viewer_command_not_delivered_but_viewer_telemetry_works(secured):
    mode, daemon, inbox, make_client, _ = secured
    operator = make_client("operator")
    viewer = make_client("viewer")
    tlm: list[bytes] = []
    viewer.declare_subscriber(TLM_CYCLE, lambda s: tlm.append(s.payload.to_bytes()))
    time.sleep(0.3)  # let declarations propagate

    viewer.put(CMD_ESTOP, b"viewer-estop")
    operator.put(CMD_ESTOP, b"operator-estop")
    assert inbox.wait_for(b"operator-estop"), f"operator command not delivered ({mode})"

    deadline = time.monotonic() + 5.0
    while not tlm and time.monotonic() < deadline:
        daemon.put(TLM_CYCLE, b'{"cycle": 1}')
        time.sleep(0.05)
    assert tlm and tlm[0] == b'{"cycle": 1}', "viewer did not receive telemetry"

    viewer.put(CMD_ESTOP, b"viewer-estop-2")
    time.sleep(0.3)
    assert b"viewer-estop" not in inbox.payloads()
    assert b"viewer-estop-2" not in inbox.payloads()


@pytest.mark.parametrize("password", ["wrong-password", None])
def test_wrong_or_missing_password_refused_at_connect(pki, password):
    port = _free_port()
    daemon = _open(_rewrite(load_zenoh_config(ZENOH_DIR / "router-password.json5"), pki, port))
    try:
        inbox = Inbox(daemon, "rover/lru/cmd/**")
        cfg = _rewrite(load_zenoh_config(ZENOH_DIR / "client-operator-password.json5"), pki, port)
        if password is None:
            del cfg["transport"]["auth"]
        else:
            cfg["transport"]["auth"]["usrpwd"]["password"] = password
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            _open(cfg)
        # the right password on the same router connects (so the refusal was the password)
        cfg["transport"]["auth"] = {
            "usrpwd": {"user": "operator", "password": PASSWORDS["operator"]}
        }
        ok = _open(cfg)
        try:
            _wait_connected(ok)
            ok.put(CMD_ESTOP, b"ok")
            assert inbox.wait_for(b"ok")
        finally:
            ok.close()
    finally:
        daemon.close()


def test_mtls_client_without_certificate_refused(pki):
    port = _free_port()
    daemon = _open(_rewrite(load_zenoh_config(ZENOH_DIR / "router-mtls.json5"), pki, port))
    try:
        cfg = _rewrite(load_zenoh_config(ZENOH_DIR / "client-operator-mtls.json5"), pki, port)
        tls = cfg["transport"]["link"]["tls"]
        del tls["connect_private_key"], tls["connect_certificate"]
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            _open(cfg)
    finally:
        daemon.close()


def test_plain_tcp_client_cannot_reach_tls_only_router(pki):
    port = _free_port()
    daemon = _open(_rewrite(load_zenoh_config(ZENOH_DIR / "router-password.json5"), pki, port))
    try:
        cfg = {
            "mode": "client",
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "timeout": 1500},
            "transport": {"auth": {"usrpwd": {"user": "operator", "password": "op-pw-test"}}},
        }
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            _open(cfg)
    finally:
        daemon.close()


def test_replayed_and_expired_commands_rejected_by_the_daemon_validator(secured):
    _, _, inbox, make_client, _ = secured
    operator = make_client("operator")
    time.sleep(0.3)
    validator = CommandValidator(
        rover_id="lru", ttl_max_s=0.5, workspace_center_m=(0.5, 0.0, 0.6), workspace_radius_m=0.8
    )

    def setpoint(seq: int, issued_ns: int) -> bytes:
        return json.dumps(
            {
                "seq": seq,
                "issued_ns": issued_ns,
                "ttl_s": 0.5,
                "kind": "tcp",
                "pos_m": [0.6, 0.0, 0.5],
                "quat_wxyz": [1.0, 0.0, 0.0, 0.0],
            }
        ).encode()

    fresh = setpoint(1, time.time_ns())
    expired = setpoint(2, time.time_ns() - 2_000_000_000)
    operator.put(CMD_SETPOINT, fresh)
    operator.put(CMD_SETPOINT, fresh)  # replay of the same bytes
    operator.put(CMD_SETPOINT, expired)
    deadline = time.monotonic() + 5.0
    while len(inbox.items) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(inbox.items) == 3
    results = [validator.validate(k, p, recv_ns) for k, p, recv_ns in inbox.items]
    assert isinstance(results[0], SetpointCommand) and results[0].seq == 1
    assert isinstance(results[1], Rejected) and results[1].reason is RejectReason.DUPLICATE
    assert isinstance(results[2], Rejected) and results[2].reason is RejectReason.EXPIRED
    assert validator.counters["accepted"] == 1
    assert validator.counters["duplicate"] == 1 and validator.counters["expired"] == 1


def test_control_viewer_put_is_delivered_when_the_acl_grants_it(pki):
    """Negative control: the viewer's put is stopped by the ACL, not by routing or timing."""
    port = _free_port()
    router = _rewrite(load_zenoh_config(ZENOH_DIR / "router-password.json5"), pki, port)
    viewer_policy = next(
        p for p in router["access_control"]["policies"] if p["id"] == "viewer-policy"
    )
    viewer_policy["rules"].append("commands-put")
    daemon = _open(router)
    try:
        inbox = Inbox(daemon, "rover/lru/cmd/**")
        cfg = _rewrite(load_zenoh_config(ZENOH_DIR / "client-viewer-password.json5"), pki, port)
        cfg["transport"]["auth"]["usrpwd"]["password"] = PASSWORDS["viewer"]
        viewer = _open(cfg)
        try:
            _wait_connected(viewer)
            time.sleep(0.3)
            viewer.put(CMD_ESTOP, b"viewer-estop")
            assert inbox.wait_for(b"viewer-estop")
        finally:
            viewer.close()
    finally:
        daemon.close()
