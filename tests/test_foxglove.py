"""Foxglove / MCAP: a recorded log read with the official ``mcap`` reader, every channel validated
against its schema (the Foxglove ones against the official ``@foxglove/schemas`` JSON Schemas),
the full TF tree checked against pinocchio and the cycle record, wall-clock log times, the URDF
for Foxglove's URDF layer, the shipped layout, and the merge putting truth on the daemon's times.

The official JSON Schemas come from the npm package ``@foxglove/schemas``: the product ships them
generated (``rover_hil/telemetry/foxglove_schemas.py``, by ``scripts/update-foxglove-schemas``);
the ``foxglove`` fixture reads the package itself with Node (tests/node/package.json pins it and
Foxglove's TypeScript MCAP reader ``@mcap/core``; ``.ci/run`` installs them from the npm registry,
and the tests that need them skip, saying so, where they are not installed) and the first test
holds the shipped module equal to it. A log is also read by ``@mcap/core`` (tests/node/read_mcap.mjs), as Foxglove
reads it.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import shutil
import subprocess
import time
import timeit
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from rover_hil.config.rover import default_config_path, load_config
from rover_hil.recorder.merge import merge_logs
from rover_hil.telemetry import schemas as S
from rover_hil.telemetry import tree

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "configs" / "urdf" / "lru.urdf"
LAYOUT = ROOT / "configs" / "foxglove-layout.json"
RID = "lru"
FOXGLOVE_TOPICS = {"foxglove.Log", "foxglove.FrameTransforms", "foxglove.JointStates"}


NODE_TOOLS = ROOT / "tests" / "node"  # package.json: Foxglove's own packages, pinned (and the lock)


def _package_dir() -> Path | None:
    """The installed ``@foxglove/schemas`` (``.ci/run`` installs tests/node's packages), or None."""
    d = NODE_TOOLS / "node_modules" / "@foxglove" / "schemas"
    return d if (d / "dist" / "jsonschema" / "index.js").is_file() else None


def _node_tools() -> Path:
    """tests/node with its packages installed (by ``.ci/run``: ``npm ci --prefix tests/node``);
    skips, saying so, where they are not (no node/npm, or no registry)."""
    if shutil.which("node") is None:
        pytest.skip("node not installed: cannot run Foxglove's own tools")
    if not (NODE_TOOLS / "node_modules" / "@mcap" / "core").is_dir() or _package_dir() is None:
        pytest.skip("Foxglove's tools not installed: npm ci --prefix tests/node (.ci/run does)")
    return NODE_TOOLS


def _update_script() -> Any:
    spec = importlib.util.spec_from_loader("update_foxglove_schemas", importlib.machinery.SourceFileLoader(
        "update_foxglove_schemas", str(ROOT / "scripts" / "update-foxglove-schemas")))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def foxglove() -> dict[str, dict[str, Any]]:
    """The official Foxglove JSON Schemas by name, read by Node from the npm package itself
    (tests/node's pinned packages, installed if missing)."""
    _node_tools()
    folder = _package_dir()
    assert folder is not None
    content = _update_script().extract(folder)
    return {"content": content, **{f"foxglove.{k}": v for k, v in content["schemas"].items()}}


def test_the_shipped_schemas_are_the_packages_generated_file(foxglove: dict[str, Any]) -> None:
    """rover_hil/telemetry/foxglove_schemas.py is exactly what scripts/update-foxglove-schemas
    makes from the pinned package (nothing edited by hand), and the schemas in use are its."""
    shipped = (ROOT / "rover_hil" / "telemetry" / "foxglove_schemas.py").read_text(encoding="utf-8")
    assert shipped == _update_script().render(foxglove["content"])
    assert S.SCHEMA_NAMES["foxglove.Log"] == foxglove["foxglove.Log"]
    assert S.SCHEMA_NAMES["foxglove.FrameTransforms"] == foxglove["foxglove.FrameTransforms"]
    assert S.SCHEMA_NAMES["foxglove.JointStates"] == foxglove["foxglove.JointStates"]
    assert "JointState" in json.dumps(foxglove["foxglove.JointStates"]) and foxglove["foxglove.Log"]["properties"]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 0.3 s in-process sim run (the daemon's recorder, lock-step), read with the official reader."""
    from rover_hil.experiments.run import run_scenario

    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    before = time.time_ns()
    summary = run_scenario("tcp-regulation", path, duration_s=0.3)
    after = time.time_ns()
    msgs: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    schema_of: dict[str, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "json" and schema is not None and schema.encoding == "jsonschema"
            schema_of[channel.topic] = schema
            msgs[channel.topic].append((message.log_time, json.loads(message.data)))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary_rec = reader.get_summary()
        assert summary_rec is not None
        channels = {c.topic for c in summary_rec.channels.values()}
    return {"path": path, "summary": summary, "msgs": msgs, "schemas": schema_of, "meta": meta,
            "channels": channels, "window": (before, after)}


def _compose(tfs: list[dict[str, Any]], child: str) -> pin.SE3:
    """The pose of ``child`` in ``world``, composed along the tree's parent links."""
    by_child = {t["child_frame_id"]: t for t in tfs}
    X = pin.SE3.Identity()
    while child != tree.WORLD_FRAME:
        t = by_child[child]
        tr, r = t["translation"], t["rotation"]
        X = pin.XYZQUATToSE3(np.array([tr["x"], tr["y"], tr["z"], r["x"], r["y"], r["z"], r["w"]])) * X
        child = t["parent_frame_id"]
    return X


# ------------------------------------------------------------------------------------- the tree
def test_tree_matches_pinocchio_frame_placements() -> None:
    """Composed along the tree, every link's pose equals pinocchio's own world placement of that
    frame (``updateFramePlacements`` of the full URDF), for random joint angles and base poses."""
    tm = tree.tree_model(URDF, 0.35)
    data = tm.create_data()
    ref = tm.model.createData()
    links = {e.get("name") for e in ET.parse(URDF).getroot().iter("link")}
    assert set(tm.children) == links and tm.parents[0] == tree.WORLD_FRAME
    rng = np.random.default_rng(7)
    for _ in range(5):
        base = rng.uniform(-2, 2, 3)
        joints = rng.uniform(-1.5, 1.5, len(tree.JOINT_NAMES))
        q = tree.joint_positions(tm, base, joints)
        rows = tree.frame_transforms(tm, data, q)
        tfs = [{"parent_frame_id": p, "child_frame_id": c,
                "translation": dict(zip("xyz", r[:3], strict=True)), "rotation": dict(zip("xyzw", r[3:], strict=True))}
               for p, c, r in zip(tm.parents, tm.children, rows, strict=True)]
        pin.forwardKinematics(tm.model, ref, q)
        pin.updateFramePlacements(tm.model, ref)
        for name in links:
            want = ref.oMf[tm.model.getFrameId(name)]
            got = _compose(tfs, name)
            assert np.allclose(got.homogeneous, want.homogeneous, atol=1e-12), name
        for name, v in zip(tree.JOINT_NAMES, joints, strict=True):  # each angle at its own joint
            jid = tm.model.getJointId(name)
            R = tm.model.jointPlacements[jid].rotation.T @ ref.liMi[jid].rotation
            assert np.linalg.norm(pin.log3(R)) == pytest.approx(abs(v), abs=1e-9), name


def test_tree_cost_microbenchmark() -> None:
    """The per-call cost of the tree (reported, not asserted: tests do not judge speed)."""
    tm = tree.tree_model(URDF, 0.35)
    data = tm.create_data()
    joints = np.linspace(-1, 1, len(tree.JOINT_NAMES))
    base = np.array([0.1, 0.2, 0.3])
    n = 2000
    t_q = min(timeit.repeat(lambda: tree.joint_positions(tm, base, joints), number=n, repeat=3)) / n
    q = tree.joint_positions(tm, base, joints)
    t_fk = min(timeit.repeat(lambda: tree.frame_transforms(tm, data, q), number=n, repeat=3)) / n
    print(f"tree: joint_positions {t_q * 1e6:.1f} us, frame_transforms {t_fk * 1e6:.1f} us per call")
    assert t_q > 0 and t_fk > 0


# ------------------------------------------------------------------------------------- the log
def test_every_channel_validates_against_its_schema(log: dict[str, Any]) -> None:
    """Read by the official ``mcap`` reader: every channel's messages (every 5th, first and last)
    validate against the schema in the file, and the Foxglove ones carry the shipped official
    schema (equal to the npm package's: the test above)."""
    assert log["summary"].cycles > 50
    topics = set(log["msgs"])
    for role in ("tlm/cycle", "tlm/transforms", "tlm/joint_states", "tlm/robot_description",
                 "raw/can/wheels", "raw/can/arm", "evt/lifecycle", "sim/truth"):
        assert f"/rover/{RID}/{role}" in topics, role
    for topic, items in log["msgs"].items():
        schema = log["schemas"][topic]
        body = json.loads(schema.data)
        if schema.name in FOXGLOVE_TOPICS:
            assert body == S.SCHEMA_NAMES[schema.name], topic
        validator = jsonschema.Draft202012Validator(body, format_checker=jsonschema.FormatChecker())
        for _t, m in [*items[::5], items[-1]]:
            validator.validate(m)


def test_log_times_are_wall_clock_from_the_runs_start(log: dict[str, Any]) -> None:
    """Log time of cycle k is t0 + k * period (t0 in the metadata, taken at the run's start);
    ``t`` stays control time; events and stamps use the same clock."""
    md = log["meta"][S.TIME_METADATA_NAME]
    t0, period = int(md["t0_unix_ns"]), int(md["period_ns"])
    lo, hi = log["window"]
    assert lo <= t0 <= hi
    cycles = log["msgs"][f"/rover/{RID}/tlm/cycle"]
    for lt, m in cycles:
        assert lt == t0 + m["cycle"] * period
        assert m["t"] == pytest.approx(m["cycle"] * period / 1e9)
    for lt, m in log["msgs"][f"/rover/{RID}/tlm/transforms"]:
        stamp = m["transforms"][0]["timestamp"]
        assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == lt and (lt - t0) % (10 * period) == 0
    for lt, m in log["msgs"][f"/rover/{RID}/evt/lifecycle"]:
        assert lt == t0 + m["cycle"] * period == m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"]
    for _lt, m in log["msgs"][f"/rover/{RID}/raw/can/arm"]:
        assert all(lo - 10**9 <= f["t_ns"] <= hi for f in m["frames"])  # unix epoch, not monotonic


def test_foxglove_s_own_reader_reads_the_log(log: dict[str, Any]) -> None:
    """Foxglove's TypeScript reader (``@mcap/core``'s indexed reader, zstd by Foxglove's wasm
    decompressor, CRCs checked by the library; tests/node/read_mcap.mjs) opens the log: the same
    channels, schema names and message counts as the Python reader, every JSON payload parses,
    the attachments and metadata are indexed, and the times are the log's wall-clock ones."""
    tools = _node_tools()
    out = subprocess.run(["node", str(tools / "read_mcap.mjs"), str(log["path"])], capture_output=True,
                         check=True, timeout=120, text=True).stdout
    got = json.loads(out)
    assert got["bad_json"] == 0 and got["library"] == "rover_hil"
    assert {c["topic"] for c in got["channels"]} == log["channels"]  # (with the silent ones)
    theirs = {c["topic"]: (c["schema"], c["count"]) for c in got["channels"] if c["count"]}
    ours = {t: (log["schemas"][t].name, len(items)) for t, items in log["msgs"].items()}
    assert theirs == ours
    assert {"lru.urdf", "config.yaml"} <= set(got["attachments"])
    assert {"rover_hil", "config", S.TIME_METADATA_NAME} <= set(got["metadata"])
    t0 = min(t for items in log["msgs"].values() for t, _m in items)
    assert int(got["first_log_time_ns"]) == t0 > 1_700_000_000 * 10**9


def test_transforms_cover_every_link_and_compose_to_the_recorded_tcp(log: dict[str, Any]) -> None:
    """Every URDF link plus the TCP setpoint is in the tree; world -> ... -> tcp composed equals the
    cycle record's tcp_pos / tcp_quat and world -> tcp_des its setpoint (6-decimal JSON)."""
    links = {e.get("name") for e in ET.parse(URDF).getroot().iter("link")}
    cycles = {m["cycle"]: m for _lt, m in log["msgs"][f"/rover/{RID}/tlm/cycle"]}
    period = int(log["meta"][S.TIME_METADATA_NAME]["period_ns"])
    t0 = int(log["meta"][S.TIME_METADATA_NAME]["t0_unix_ns"])
    tfs = log["msgs"][f"/rover/{RID}/tlm/transforms"]
    assert len(tfs) >= 5
    checked = 0
    for lt, m in tfs:
        children = [t["child_frame_id"] for t in m["transforms"]]
        assert set(children) == links | {"tcp_des"} and len(children) == len(set(children))
        rec = cycles.get((lt - t0) // period)
        if rec is None:
            continue
        X = _compose(m["transforms"], "tcp")
        assert np.allclose(X.translation, rec["tcp_pos"], atol=2e-5)
        w, x, y, z = rec["tcp_quat"]
        assert abs(abs(np.dot(pin.Quaternion(X.rotation).coeffs(), [x, y, z, w])) - 1.0) < 1e-5
        D = _compose(m["transforms"], "tcp_des")
        assert np.allclose(D.translation, rec["tcp_des_pos"], atol=2e-6)
        checked += 1
    assert checked >= 5


def test_joint_states_are_the_14_urdf_joints_with_effort(log: dict[str, Any]) -> None:
    """foxglove.JointStates of every arm, steering and wheel joint (URDF names) with position,
    velocity and the measured effort; the arm's equal the cycle record's q_arm."""
    root = ET.parse(URDF).getroot()
    movable = {e.get("name") for e in root.iter("joint") if e.get("type") != "fixed"}
    cycles = {m["cycle"]: m for _lt, m in log["msgs"][f"/rover/{RID}/tlm/cycle"]}
    t0 = int(log["meta"][S.TIME_METADATA_NAME]["t0_unix_ns"])
    period = int(log["meta"][S.TIME_METADATA_NAME]["period_ns"])
    js = log["msgs"][f"/rover/{RID}/tlm/joint_states"]
    for lt, m in js[1:]:
        names = [j["name"] for j in m["joints"]]
        assert names == list(tree.JOINT_NAMES) and set(names) == movable
        assert all({"position", "velocity", "effort"} <= set(j) for j in m["joints"])
        rec = cycles.get((lt - t0) // period)
        if rec is not None:
            assert [j["position"] for j in m["joints"][:6]] == pytest.approx(rec["q_arm"], abs=1e-6)


def test_robot_description_is_the_urdf(log: dict[str, Any]) -> None:
    """The URDF for Foxglove's URDF layer (topic source): one std_msgs/String at the start."""
    (lt, m), = log["msgs"][f"/rover/{RID}/tlm/robot_description"]
    assert log["schemas"][f"/rover/{RID}/tlm/robot_description"].name == "std_msgs/String"
    assert m["data"] == URDF.read_text(encoding="utf-8")
    assert lt == int(log["meta"][S.TIME_METADATA_NAME]["t0_unix_ns"])


def test_layout_names_only_topics_the_log_has(log: dict[str, Any]) -> None:
    """configs/foxglove-layout.json (made with foxglove-sdk's ``foxglove.layouts``): a version-1
    layout with the 3-D panel's URDF layer on the log's robot_description, plots, logs and raw
    panels, every topic (or message path) it names a channel of the log."""
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    assert layout["version"] == 1 and "content" in layout
    strings = _strings(layout)
    named = {t.split(".")[0] for t in strings if t.startswith("/rover/")}
    assert named and named <= log["channels"], named - log["channels"]
    assert {"ThreeDee", "Plot", "Log", "RawMessages", "TransformTree", "foxglove.Urdf"} <= set(strings)
    assert f"/rover/{RID}/tlm/robot_description" in strings


def _strings(v: Any) -> list[str]:
    if isinstance(v, str):
        return [v]
    if isinstance(v, dict):
        return [s for x in (*v.keys(), *v.values()) for s in _strings(x)]
    if isinstance(v, list):
        return [s for x in v for s in _strings(x)]
    return []


# ------------------------------------------------------------------------------------- the merge
def test_merge_puts_relabelled_truth_on_the_daemons_log_time(tmp_path: Path) -> None:
    """A rewrite gives control time; the merge adds the daemon log's t0 (metadata), so truth of
    cycle k lands at the daemon's log time of cycle k, in log-time order."""
    t0, period = 1_797_000_000_000_000_000, 4_000_000
    daemon, part, out = tmp_path / "d.mcap", tmp_path / "t.mcap", tmp_path / "m.mcap"
    for path, first in ((daemon, True), (part, False)):
        with open(path, "wb") as f:
            w = Writer(f)
            w.start("", "test")
            if first:
                w.add_metadata(S.TIME_METADATA_NAME, {"t0_unix_ns": str(t0), "period_ns": str(period)})
            sid = w.register_schema("x", "jsonschema", b"{}")
            cid = w.register_channel("/rover/lru/tlm/cycle" if first else "/rover/lru/sim/truth", "json", sid)
            for k in range(5):
                lt = t0 + k * period if first else (k + 3) * period  # the part: the emulator's own cycles
                w.add_message(cid, lt, json.dumps({"cycle": k if first else k + 3}).encode(), lt, k)
            w.finish()

    def relabel(_lt: int, data: bytes) -> tuple[int, bytes]:
        rec = json.loads(data)
        rec["cycle"] -= 3
        return rec["cycle"] * period, json.dumps(rec).encode()

    merge_logs(out, [daemon, part], rewrite={"/rover/lru/sim/truth": relabel})
    with open(out, "rb") as f:
        got = [(c.topic, m.log_time, json.loads(m.data)["cycle"]) for _s, c, m in
               make_reader(f).iter_messages(log_time_order=False)]
    truth = [(lt, k) for topic, lt, k in got if topic.endswith("truth")]
    assert truth == [(t0 + k * period, k) for k in range(5)]
    assert [lt for _t, lt, _k in got] == sorted(lt for _t, lt, _k in got)


def test_config_urdf_is_the_one_the_test_checks() -> None:
    """(The sim config's URDF is configs/urdf/lru.urdf, which the log tests compare against.)"""
    assert load_config(default_config_path("sim.yaml")).urdf_path.resolve() == URDF.resolve()


def test_record_json_is_what_json_dumps_writes() -> None:
    """The transforms' hand-formatted JSON is byte-equal to ``json.dumps`` of its dict; a joint
    state value that is not finite is left out of its joint."""
    from rover_hil.telemetry.records import FrameTransformsRecord, JointStatesRecord

    poses = np.array([[0.1, -2.0, 1e-7, 0.0, 0.0, 0.7071067811, 0.7071067812], [1, 2, 3, 0, 0, 0, 1.0]])
    tf = FrameTransformsRecord(1_797_000_000_123_456_789, ("world", "base_link"), ("base_link", "tcp"), poses)
    assert tf.to_json() == json.dumps(tf.to_dict(), separators=(",", ":")).encode()
    # a diverged pose (NaN) is left out, the rest stays strict JSON; names are escaped
    bad = FrameTransformsRecord(7, ("world", 'a"b'), ("base_link", "x\\y"), np.vstack((poses[:1], [np.nan] * 7)))
    strict = json.loads(bad.to_json(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert [t["child_frame_id"] for t in strict["transforms"]] == ["base_link"]
    ok = FrameTransformsRecord(7, ('a"b',), ("x\\y",), poses[:1])
    assert json.loads(ok.to_json())["transforms"][0]["parent_frame_id"] == 'a"b'
    assert ok.to_json() == json.dumps(ok.to_dict(), separators=(",", ":")).encode()
    js = JointStatesRecord(5, ("a", "b"), [0.5, float("nan")], [1.0, 2.0], [float("nan"), 3.0])
    assert js.to_dict()["joints"] == [{"name": "a", "position": 0.5, "velocity": 1.0},
                                      {"name": "b", "velocity": 2.0, "effort": 3.0}]
