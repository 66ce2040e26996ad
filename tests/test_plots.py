"""Plots of a run log (rover-hil plot): real short runs through the chain, real MCAP, real PNGs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.image import imread

from rover_hil.cli.app import main
from rover_hil.config.urdf import wheel_radius_from_urdf
from rover_hil.experiments import plots
from rover_hil.experiments.plots import (
    PlotError,
    RunData,
    load_run,
    plot_log,
    plot_run,
    truth_offset,
)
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
    assert p.stat().st_size < 400_000
    img = imread(p)
    h, w = img.shape[:2]
    assert w >= 900 and h >= 400  # readable at the default size: 10 in at 100 dpi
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


def _figures_of(d: RunData, out: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """The figures :func:`plot_run` draws for ``d`` (by PNG name), kept after they are saved."""
    figs: dict[str, Any] = {}
    save = plots._save

    def keep(fig: Any, path: Path) -> Path:
        figs[path.name] = fig
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    plot_run(d, out)
    return figs


def test_legends_sit_right_of_their_panels(logs: dict[str, Path], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """No legend covers data: each lies wholly right of its panel (and of a twin axis's labels)."""
    n_legends = 0
    for name in logs:
        for fig in _figures_of(load_run(logs[name]), tmp_path, monkeypatch).values():
            canvas = FigureCanvasAgg(fig)  # (pyplot let go of the saved figure: draw it again)
            canvas.draw()
            r = canvas.get_renderer()
            for ax in fig.axes:
                leg = ax.get_legend()
                if leg is not None:
                    n_legends += 1
                    assert leg.get_window_extent(r).x0 >= ax.get_window_extent(r).x1
                    assert leg.get_window_extent(r).x1 <= fig.bbox.x1 + 1  # inside the image
    assert n_legends >= 10


def test_power_norm_panel_is_in_w2_with_truth_or_the_logs_wheel_radius(
        logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """½ fᵀ diag(v²) f is plotted in W² (f_i v_i is a power): from the truth (τ ω), else from the
    commanded u at the rim speed r ω with r from the URDF attached to the log; only a log without
    a URDF falls back to per-rad/s units, and says so on the axis."""
    d = load_run(logs["wheel-distribution-power"])
    urdf = Path(__file__).resolve().parents[1] / "configs" / "urdf" / "lru.urdf"
    assert d.wheel_radius_m == pytest.approx(wheel_radius_from_urdf(urdf))

    def label(d: RunData) -> str:
        fig = _figures_of(d, tmp_path, monkeypatch)["wheel-distribution-power_wheels.png"]
        return str(fig.axes[2].get_ylabel())

    assert d.has_truth and label(d).endswith("[W²]")
    no_truth = replace(d, truth={})
    assert label(no_truth).endswith("[W²]")
    fig = _figures_of(no_truth, tmp_path, monkeypatch)["wheel-distribution-power_wheels.png"]
    y = fig.axes[2].get_lines()[0].get_ydata()
    u, v = d.cycle["u"][:, :4], d.wheel_radius_m * d.cycle["wheel_vel"]
    np.testing.assert_allclose(y, 0.5 * np.sum((u * v) ** 2, axis=1))
    assert label(replace(no_truth, wheel_radius_m=None)).endswith("[N² rad²/s²]")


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
