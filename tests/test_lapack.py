"""rover_hil.lapack: SciPy's own LAPACK routines without importing scipy.linalg."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import scipy.linalg as sla
from scipy.linalg import lapack as sp_lapack

from rover_hil import lapack


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.standard_normal((n, n))
    return a @ a.T + n * np.eye(n)


def test_loaded_directly_and_bitwise_the_scipy_routines() -> None:
    assert lapack.source == "direct"
    rng = np.random.default_rng(3)
    for n in (3, 6, 9, 16):
        a, b = _spd(rng, n), rng.standard_normal((n, n))
        for ours, theirs in ((lapack.dpotrf(a, lower=0, clean=0), sp_lapack.dpotrf(a, lower=0, clean=0)),
                             (lapack.dposv(a, b), sp_lapack.dposv(a, b)),
                             (lapack.dgesv(b, a), sp_lapack.dgesv(b, a)),
                             (lapack.dsyevd(a, compute_v=1, lower=0), sp_lapack.dsyevd(a, compute_v=1, lower=0))):
            for x, y in zip(ours, theirs, strict=True):
                assert np.array_equal(np.asarray(x), np.asarray(y))
        c, _ = lapack.dpotrf(a, lower=0, clean=0)
        assert np.array_equal(lapack.dpotrs(c, np.eye(n), lower=0)[0], sp_lapack.dpotrs(c, np.eye(n), lower=0)[0])


def test_pivoted_qr_order_is_scipys_including_ties() -> None:
    rng = np.random.default_rng(5)
    cases = [rng.standard_normal((4, 9)), rng.standard_normal((12, 5)),
             np.tile(rng.standard_normal((3, 1)), (1, 6)),          # equal columns: ties
             np.kron(np.eye(4), np.array([[1.0, -1.0]])).T]          # symmetric pairs (parallel wheels)
    for a in cases:
        expect = sla.qr(a, pivoting=True, mode="economic")[2]
        assert np.array_equal(lapack.pivoted_qr_order(a), expect)


def test_the_model_and_controller_do_not_import_scipy_linalg() -> None:
    code = ("import sys, rover_hil.model, rover_hil.control.whole_body, sim_backend.physics; "
            "print(sorted(m for m in sys.modules if m.startswith('scipy.linalg')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "'scipy.linalg'" not in out, out
