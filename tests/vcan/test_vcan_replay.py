"""`rover-hil replay --check` of a golden log with the daemon on SocketCAN (marker ``vcan``).

``--transport network`` puts the daemon and the recorded drives on the config's own buses;
``--config configs/vcan.yaml`` makes those vcan0 (wheels) and vcan1 (arm): the recorded drive
answers travel through the kernel, and the replayed RPDOs, modes and events must equal the
recorded ones (exit 0).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from vcankit import REPO, VCAN_CONFIG, cli_env, rover_hil_argv

pytestmark = pytest.mark.vcan

GOLDEN = REPO / "logs" / "slope-hold.mcap"  # 3 s, 750 cycles: the shortest golden log


def test_replay_check_of_a_golden_log_over_socketcan(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    r = subprocess.run(rover_hil_argv("replay", str(GOLDEN), "--check", "--transport", "network",
                                      "--config", str(VCAN_CONFIG), "--report", str(report)),
                       capture_output=True, text=True, timeout=900, env=cli_env(), cwd=tmp_path,
                       stdin=subprocess.DEVNULL, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.loads(report.read_text())
    assert rep["status"] == "equal" and rep["divergences"] == 0 and rep["first_divergence"] is None
    n = json.loads(GOLDEN.with_suffix(".json").read_text())["cycles"]
    assert n == 750
    assert rep["cycles_replayed"] == rep["cycles_recorded"] == n
    assert rep["modes_compared"] == n and rep["config_replaced"] is True
