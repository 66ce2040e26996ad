"""The solver seam: one tiny protocol in front of daqp and piqp.

Problem form (dense, n variables, optional m general rows)::

    minimise ½ xᵀ P x + qᵀ x   s.t.   lb ≤ x ≤ ub,   bl ≤ A x ≤ bu

``P`` must be symmetric positive definite (the allocator guarantees it). Every solver keeps its
workspace across calls (set up once, ``update`` + ``solve`` after) so consecutive, similar problems
are warm/hot-started; a change of the problem's shape re-runs the setup.

An expected failure (infeasible, iteration limit, numerical trouble) is a value: the
:class:`SolverStatus` of the returned :class:`QpResult`. Misuse (an unknown solver name) raises
:class:`rover_hil.errors.ControlError`.
"""

from __future__ import annotations

import enum
import math
import time
from typing import NamedTuple, Protocol

import daqp
import numpy as np
import piqp

from rover_hil.errors import ControlError

__all__ = ["SOLVERS", "ControlError", "DaqpSolver", "PiqpSolver", "QpResult", "QpSolver",
           "SolverStatus", "make_solver"]


class SolverStatus(str, enum.Enum):
    """Outcome of one solve."""

    SOLVED = "solved"
    MAX_ITER = "max_iter"
    INFEASIBLE = "infeasible"
    FAILED = "failed"
    NON_FINITE = "non_finite"


class QpResult(NamedTuple):
    """x (n,) primal solution (NaN-free only when ``status`` is SOLVED), iterations, solve_us (µs)."""

    x: np.ndarray
    status: SolverStatus
    iterations: int
    solve_us: float


class QpSolver(Protocol):
    """A QP solver that keeps its workspace across calls; ``name`` names it in reports."""

    name: str

    def solve(self, P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
              A: np.ndarray | None = None, bl: np.ndarray | None = None,
              bu: np.ndarray | None = None) -> QpResult:
        """Solve the problem of the module docstring (P (n, n), A (m, n)); failures are a status."""
        ...


def _finite(P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
            A: np.ndarray | None = None, bl: np.ndarray | None = None,
            bu: np.ndarray | None = None) -> bool:
    """P, q, A finite; bounds not NaN and lb <= ub (cheap: a few reductions)."""
    tot = float(P.sum()) + float(q.sum())
    if A is not None:
        tot += float(A.sum())
        if bl is None or bu is None or not bool((bl <= bu).all()):
            return False
    return math.isfinite(tot) and bool((lb <= ub).all())


class DaqpSolver:
    """daqp's workspace API (``daqp.Model``): setup once, then ``update`` + ``solve``.

    daqp is a dual active-set method (like qpOASES in the paper). ``update`` keeps the previous
    active set (the working set of the last solve), i.e. the next solve is hot-started.
    General rows may be marked soft (``soft_rows=True``): daqp then relaxes them if they cannot
    be met together with the bounds, instead of failing.
    """

    name = "daqp"

    def __init__(self, *, primal_tol: float = 1e-9, iter_limit: int = 1000,
                 soft_rows: bool = False) -> None:
        self._model: daqp.Model | None = None
        self._shape: tuple[int, int] | None = None
        self._settings = {"primal_tol": primal_tol, "iter_limit": iter_limit}
        self._soft_rows = soft_rows

    def solve(self, P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
              A: np.ndarray | None = None, bl: np.ndarray | None = None,
              bu: np.ndarray | None = None) -> QpResult:
        """Solve with daqp, hot-started from the last active set (same shape); inputs not scanned."""
        n = q.shape[0]
        m = 0 if A is None else A.shape[0]
        t0 = time.perf_counter_ns()
        # no input scan: daqp returns a NaN x for NaN data (checked below) and the caller's
        # bounds check rejects NaN bounds, which is cheaper than scanning every input
        if m:  # daqp's layout: the first n bounds are simple bounds, then the rows of A
            bu_all = np.concatenate([ub, bu])
            bl_all = np.concatenate([lb, bl])
        else:
            bu_all, bl_all = ub, lb
        mdl = self._model
        if mdl is None or self._shape != (n, m):
            mdl = daqp.Model()
            mdl.settings = self._settings
            sense = np.zeros(n + m, dtype=np.int32)
            if self._soft_rows and m:
                sense[n:] = 8  # soft rows
            flag = mdl.setup(P, q, np.zeros((0, n)) if A is None else A, bu_all, bl_all, sense)
            self._model = mdl
            self._shape = (n, m)
        else:
            flag = mdl.update(H=P, f=q, A=A, bupper=bu_all, blower=bl_all)
        if isinstance(flag, tuple):
            flag = flag[0]
        if flag < 0:  # e.g. H not positive definite: start over next time
            self._model = None
            return QpResult(np.full(n, np.nan), SolverStatus.FAILED, 0,
                            (time.perf_counter_ns() - t0) * 1e-3)
        x, _fval, exitflag, info = mdl.solve()
        us = (time.perf_counter_ns() - t0) * 1e-3
        it = int(info.get("iterations", 0))
        if exitflag in (1, 2):  # 1 optimal, 2 soft-optimal
            if not math.isfinite(float(np.dot(x, x))):
                self._model = None
                return QpResult(x, SolverStatus.NON_FINITE, it, us)
            return QpResult(x, SolverStatus.SOLVED, it, us)
        self._model = None  # drop a confused workspace: next call sets up from scratch
        if exitflag == -1:
            return QpResult(x, SolverStatus.INFEASIBLE, it, us)
        if exitflag == -2:
            return QpResult(x, SolverStatus.MAX_ITER, it, us)
        return QpResult(x, SolverStatus.FAILED, it, us)


class PiqpSolver:
    """piqp's dense interior-point solver: ``setup`` once, ``update`` + ``solve`` after."""

    name = "piqp"

    def __init__(self, *, eps_abs: float = 1e-10, eps_rel: float = 1e-10,
                 max_iter: int = 100) -> None:
        self._solver: piqp.DenseSolver | None = None
        self._shape: tuple[int, int] | None = None
        self._eps = (eps_abs, eps_rel)
        self._max_iter = max_iter

    def solve(self, P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
              A: np.ndarray | None = None, bl: np.ndarray | None = None,
              bu: np.ndarray | None = None) -> QpResult:
        """Solve with piqp, warm-started (same shape); non-finite inputs give NON_FINITE."""
        n = q.shape[0]
        m = 0 if A is None else A.shape[0]
        t0 = time.perf_counter_ns()
        if not _finite(P, q, lb, ub, A, bl, bu):
            return QpResult(np.full(n, np.nan), SolverStatus.NON_FINITE, 0, 0.0)
        Pf = P.T if P.flags.c_contiguous else np.asfortranarray(P)  # P symmetric: Pᵀ is P
        Gf = None if A is None else np.asfortranarray(A)
        if self._solver is None or self._shape != (n, m):
            s = piqp.DenseSolver()
            s.settings.eps_abs, s.settings.eps_rel = self._eps
            s.settings.max_iter = self._max_iter
            s.setup(Pf, q, None, None, Gf, bl, bu, lb, ub)
            self._solver = s
            self._shape = (n, m)
        else:
            self._solver.update(P=Pf, c=q, G=Gf, h_l=bl, h_u=bu, x_l=lb, x_u=ub)
        status = self._solver.solve()
        us = (time.perf_counter_ns() - t0) * 1e-3
        res = self._solver.result
        x = np.array(res.x)
        it = int(res.info.iter)
        if status == piqp.PIQP_SOLVED:
            if not np.isfinite(x).all():
                self._solver = None
                return QpResult(x, SolverStatus.NON_FINITE, it, us)
            return QpResult(x, SolverStatus.SOLVED, it, us)
        self._solver = None
        if status == piqp.PIQP_MAX_ITER_REACHED:
            return QpResult(x, SolverStatus.MAX_ITER, it, us)
        if status in (piqp.PIQP_PRIMAL_INFEASIBLE, piqp.PIQP_DUAL_INFEASIBLE):
            return QpResult(x, SolverStatus.INFEASIBLE, it, us)
        return QpResult(x, SolverStatus.FAILED, it, us)


SOLVERS: dict[str, type[DaqpSolver] | type[PiqpSolver]] = {"daqp": DaqpSolver, "piqp": PiqpSolver}


def make_solver(name: str, **kwargs: object) -> QpSolver:
    """A fresh solver by name; valid names: ``daqp``, ``piqp``."""
    try:
        cls = SOLVERS[name]
    except KeyError:
        raise ControlError(f"unknown QP solver '{name}'; valid: {sorted(SOLVERS)}") from None
    return cls(**kwargs)  # type: ignore[arg-type]  # (each solver validates its own keywords)
