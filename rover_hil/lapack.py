"""The few LAPACK routines the loop uses, from SciPy's own f2py module, without ``scipy.linalg``.

Importing ``scipy.linalg`` loads all of SciPy's linear algebra, its sparse tools and its array-API
shims: 0.2 s on this 2-core machine, a fifth of what ``rover-hil replay`` spends before its first
cycle. The model, the impedance stage and the emulator need six routines of one extension module,
``scipy/linalg/_flapack``, which depends on NumPy's C API only. This module loads that extension
file directly, so the functions are the very ones ``scipy.linalg.lapack`` exposes (same module,
same arguments, bitwise the same results), and falls back to the package import if SciPy's layout
ever differs (``_flapack`` not found beside ``scipy/linalg/__init__.py``).

Functions (f2py signatures, see ``scipy.linalg.lapack``):

* :func:`dpotrf` ``(a, lower=0, clean=1) -> (c, info)``: Cholesky factor of an SPD matrix;
* :func:`dpotrs` ``(c, b, lower=0) -> (x, info)``: solve with that factor;
* :func:`dposv` ``(a, b) -> (c, x, info)``: SPD solve;
* :func:`dgesv` ``(a, b) -> (lu, piv, x, info)``: LU solve;
* :func:`dsyevd` ``(a, compute_v=1, lower=0) -> (w, v, info)``: symmetric eigendecomposition;
* :func:`pivoted_qr_order` (a wrapper): the column order of a column-pivoted QR, as
  ``scipy.linalg.qr(a, pivoting=True)`` returns it.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
from types import ModuleType
from typing import Any

import numpy as np

from rover_hil.errors import ModelError

__all__ = ["dgesv", "dposv", "dpotrf", "dpotrs", "dsyevd", "pivoted_qr_order", "source"]


def _load_flapack() -> tuple[ModuleType, str]:
    """SciPy's ``_flapack`` extension and how it was loaded (``"direct"`` or ``"scipy.linalg"``)."""
    spec = importlib.util.find_spec("scipy")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    for folder in folders:
        linalg = os.path.join(folder, "linalg")
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = os.path.join(linalg, "_flapack" + suffix)
            if not os.path.isfile(path):
                continue
            try:
                loader = importlib.machinery.ExtensionFileLoader("scipy.linalg._flapack", path)
                mod_spec = importlib.util.spec_from_loader("scipy.linalg._flapack", loader)
                if mod_spec is None:
                    continue
                mod = importlib.util.module_from_spec(mod_spec)
                loader.exec_module(mod)
            except ImportError:
                continue
            return mod, "direct"
    from scipy.linalg import _flapack  # layout differs: the slow way

    return _flapack, "scipy.linalg"


_flapack, source = _load_flapack()

dpotrf: Any = _flapack.dpotrf
dpotrs: Any = _flapack.dpotrs
dposv: Any = _flapack.dposv
dgesv: Any = _flapack.dgesv
dsyevd: Any = _flapack.dsyevd


def pivoted_qr_order(a: np.ndarray) -> np.ndarray:
    """Column order (0-based, (n,) int) of the column-pivoted QR of ``a`` (m, n) by LAPACK dgeqp3,
    with the workspace size LAPACK asks for -- what ``scipy.linalg.qr(a, pivoting=True)[2]`` is."""
    a = np.asarray(a, dtype=float)
    query = _flapack.dgeqp3(a, lwork=-1)
    lwork = max(1, int(query[3][0].real))
    _qr, jpvt, _tau, _work, info = _flapack.dgeqp3(a, lwork=lwork)
    if info != 0:
        raise ModelError(f"column-pivoted QR (LAPACK dgeqp3) of a {a.shape[0]}x{a.shape[1]} matrix "
                         f"failed: info {info}")
    return np.asarray(jpvt, dtype=np.intp) - 1
