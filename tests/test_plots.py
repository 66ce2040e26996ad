"""Plots of a run log (rover-hil plot): real short runs through the chain, real MCAP, real PNGs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.image import imread

from rover_hil.cli.app import main
from rover_hil.experiments.plots import PlotError, load_run, plot_log, truth_offset
from rover_hil.experiments.run import run_scenario
from rover_hil.recorder.writer import Recorder
from rover_hil.telemetry import schemas


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("plotlogs")
    out = {}
    for name in ("tcp-regulation", "wheel-distribution-power"):
        p = d / f"{name}.mcap"
        run_scenario(name, p, duration_s=0.8)
        out[name] = p
    return out


def _check_png(p: Path) -> None:
    assert p.exists()
    assert p.stat().st_size > 15_000  # lines and labels, not an empty canvas
    assert p.stat().st_size < 150_000
    img = imread(p)
    h, w = img.shape[:2]
    assert w >= 600 and h >= 400
    assert float(np.std(img[..., :3])) > 0.02  # not a blank image


def test_whole_body_log_gives_tcp_torque_wheel_panels(logs: dict[str, Path], tmp_path: Path) -> None:
    paths = plot_log(logs["tcp-regulation"], tmp_path)
    assert sorted(p.name for p in paths) == ["tcp-regulation_tcp.png", "tcp-regulation_torques.png",
                                             "tcp-regulation_wheels.png"]
    for p in paths:
        _check_png(p)


def test_platform_log_gives_platform_and_wheel_panels(logs: dict[str, Path], tmp_path: Path) -> None:
    paths = plot_log(logs["wheel-distribution-power"], tmp_path)
    assert sorted(p.name for p in paths) == ["wheel-distribution-power_platform.png",
                                             "wheel-distribution-power_wheels.png"]
    for p in paths:
        _check_png(p)


def test_load_run_aligns_truth_with_cycles(logs: dict[str, Path]) -> None:
    d = load_run(logs["tcp-regulation"])
    assert d.mode == "whole_body" and d.has_truth
    assert len(d.truth["tcp_pos"]) == len(d.t)
    # aligned: the true TCP equals the controller's TCP (its base estimate is exact at standstill)
    assert np.max(np.linalg.norm(d.truth["tcp_pos"] - d.cycle["tcp_pos"], axis=1)) < 2e-3
    p = load_run(logs["wheel-distribution-power"])
    assert p.mode == "platform" and p.base_des is not None


def test_log_without_cycle_topic_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "events_only.mcap"
    with Recorder(p) as rec:
        t = schemas.topic("lru", "evt", "lifecycle")
        rec.register(t, "foxglove.Log", schemas.LOG_SCHEMA)
        rec.record(t, 1, schemas.log_record(1, "info", "hello", name="x"))
    with pytest.raises(PlotError, match=r"no messages on /rover/lru/tlm/cycle.*evt/lifecycle"):
        plot_log(p, tmp_path / "out")
    res = CliRunner().invoke(main, ["plot", str(p), "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    assert "tlm/cycle" in res.output


def test_cli_plot_writes_pngs(logs: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["plot", str(logs["wheel-distribution-power"]), "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert len(list(tmp_path.glob("*.png"))) == 2


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 30), st.integers(20, 80), st.integers(0, 2**31 - 1))
def test_truth_offset_recovers_the_lag(lag: int, k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = rng.normal(size=(k + lag + 7, 4))
    measured = truth[lag:lag + k] + rng.normal(scale=1e-4, size=(k, 4))  # quantisation-like
    assert truth_offset(measured, truth) == lag


def test_truth_offset_needs_enough_truth() -> None:
    with pytest.raises(PlotError, match="cannot align"):
        truth_offset(np.zeros((10, 4)), np.zeros((5, 4)))
