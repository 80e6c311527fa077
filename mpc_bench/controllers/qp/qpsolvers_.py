"""Any installed qpsolvers backend as an SQP step solver (daqp, proxqp, quadprog, piqp, ...).

qpsolvers builds a fresh solver object on every call, so there is no persistent warm start here
(the OSQP backend in :mod:`.osqp_` is the persistent one).  What this module does take care of:

- matrix format: dense backends (daqp, quadprog, proxqp's dense backend) get dense numpy arrays,
  sparse ones (clarabel, piqp's sparse backend, highs, osqp) a CSC matrix built from the dense P
  with a precomputed full pattern (no scipy conversion of a dense array per QP).  Dense backends
  got 4-5x slower with sparse input, and quadprog rejects it (docs/solvers.md);
- tolerances: tight and explicit per backend (qpsolvers' OSQP default has a relative error of
  about 8e-3); the active-set methods (daqp, quadprog, highs) solve this unconstrained QP exactly;
- silence: ``verbose=False`` everywhere and HiGHS' ``output_flag`` off.  HiGHS also prints a
  banner from C++ at the first ``Highs()`` construction of a process, whatever the options; the
  backend swallows it at build time by constructing one instance with file descriptor 1
  redirected to /dev/null (never in the per-step path);
- general rows l ≤ A d ≤ u (the constrained variant, docs/constraints.md) become qpsolvers'
  G d ≤ h (:func:`_as_inequalities`), dense or CSC as P; ``initvals`` is handed on (qpsolvers
  passes it to the solvers that take a primal warm start and ignores it for the others);
- constraints: the unconstrained step QP has none, but clarabel (and mosek, scs) hand
  unconstrained QPs to SciPy's LSQR instead of solving them, so every backend gets the
  trivial box |d| ≤ ``BOX`` (1e4 rad/s², far above any step the SQP takes)
  unless the caller passes bounds.

``solver_time_s`` is qpsolvers' ``Solution.solve_time``: the wall time of the backend's solve call
alone, without qpsolvers' problem conversion (``build_time``).  ``iterations`` and ``status`` come
from the solver's own report in ``Solution.extras`` where it has one (``info.iter`` of proxqp,
piqp and osqp, quadprog's ``iterations[0]``; clarabel reports a status only, daqp and highs
neither: then the status is qpsolvers' "found" or "not found").
"""

from __future__ import annotations

import math
import os
import sys
import warnings

import numpy as np

from .base import QPResult

#: trivial box on the step [rad/s²] when the caller gives no bounds (see the module docstring)
BOX = 1e4

#: per qpsolvers solver: (qpsolvers name, dense?, options passed to it)
SOLVERS: dict[str, tuple[str, bool, dict]] = {
    "daqp": ("daqp", True, {}),
    "quadprog": ("quadprog", True, {}),
    "proxqp": ("proxqp", True, {"backend": "dense", "eps_abs": 1e-10, "eps_rel": 0.0}),
    "piqp": ("piqp", False, {"backend": "sparse", "eps_abs": 1e-10, "eps_rel": 1e-12}),
    "clarabel": (
        "clarabel",
        False,
        {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8},
    ),
    "highs": (
        "highs",
        False,
        {
            "output_flag": False,
            "primal_feasibility_tolerance": 1e-10,
            "dual_feasibility_tolerance": 1e-10,
            # HiGHS regularises QPs by 1e-7 by default (errors ~1e-6 here); P is positive
            # definite (H_quad >= r I), so no regularisation is needed
            "qp_regularization_value": 0.0,
        },
    ),
    "qpsolvers-osqp": (
        "osqp",
        False,
        # no polishing: nothing is ever active, and OSQP 1.1.3 then prints "Polishing not needed"
        {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": False, "max_iter": 20000},
    ),
}


#: per solver, options replacing the above on QPs with general rows (the constrained variant):
#: HiGHS at feasibility tolerances 1e-10 reported "not found" on a constrained sqp QP whose rate
#: rows bind (tests/test_sqp_limits.py), at 1e-9 it solves it to ~1e-9
CONSTRAINED_OPTIONS: dict[str, dict] = {
    "highs": {"primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9},
}


def available(name: str) -> bool:
    """Whether qpsolvers is importable and reports the backend of ``name`` as installed."""
    try:
        import qpsolvers
    except ImportError:
        return False
    return SOLVERS[name][0] in qpsolvers.available_solvers


class QPSolversBackend:
    """Dense QPs of a fixed size n through ``qpsolvers.solve_problem``: a :class:`~.base.QPBackend`.

    ``solve(P, q, lb=None, ub=None) -> QPResult`` minimises ½dᵀPd + qᵀd with P the dense
    symmetric (n, n) matrix.
    """

    def __init__(
        self, name: str, n: int, A_pattern=None, P_pattern=None, col_scale=None, **options
    ):
        import qpsolvers

        # the patterns and the column scaling are for the persistent OSQP; qpsolvers builds a
        # fresh solver per call, and these solvers were not helped by the scaling
        del A_pattern, P_pattern, col_scale
        self._qpsolvers = qpsolvers
        self.name = name
        self.n = n
        self.solver, self.dense, opts = SOLVERS[name]
        self.options = {**opts, **options}
        self.constrained_options = {**opts, **CONSTRAINED_OPTIONS.get(name, {}), **options}
        self._lb = np.full(n, -BOX)
        self._ub = np.full(n, BOX)
        if self.solver == "highs":
            _swallow_highs_banner()
        if not self.dense:
            import scipy.sparse as sp

            self._sp = sp
            self._indices = np.tile(np.arange(n, dtype=np.int32), n)
            self._indptr = np.arange(0, n * n + 1, n, dtype=np.int32)

    def reset(self) -> None:
        """Nothing to forget: qpsolvers builds a fresh solver on every call."""

    def solve(self, P, q, lb=None, ub=None, A=None, l=None, u=None, initvals=None) -> QPResult:
        P = np.asarray(P, dtype=float)
        if self.dense:
            Pm = P
        elif A is not None:
            # the constrained QP's P is mostly zero (the slack block is diagonal): its own
            # nonzeros, not the full pattern (HiGHS failed on the explicit zeros of that)
            Pm = self._sp.csc_matrix(P)
        else:
            # full symmetric pattern, column-major data (P is symmetric: row-major ravel works)
            Pm = self._sp.csc_matrix(
                (P.ravel().copy(), self._indices, self._indptr), shape=(self.n, self.n)
            )
        G = h = None
        if A is not None:
            G, h = _as_inequalities(np.asarray(A, float), l, u)
            if not self.dense:
                G = self._sp.csc_matrix(G)
        problem = self._qpsolvers.Problem(
            Pm,
            np.asarray(q, dtype=float),
            G=G,
            h=h,
            lb=self._lb if lb is None else np.asarray(lb, float),
            ub=self._ub if ub is None else np.asarray(ub, float),
        )
        kw = {} if initvals is None else {"initvals": np.asarray(initvals, float)}
        with warnings.catch_warnings():
            # qpsolvers warns on every non-optimal exit (and where a solver ignores initvals);
            # the caller records the failure
            warnings.simplefilter("ignore")
            sol = self._qpsolvers.solve_problem(
                problem,
                solver=self.solver,
                verbose=False,
                **kw,
                **(self.options if A is None else self.constrained_options),
            )
        x = sol.x
        ok = bool(sol.found) and x is not None and bool(np.isfinite(x).all())
        t = getattr(sol, "solve_time", None)
        t = float(t) if t is not None and math.isfinite(t) else math.nan
        iterations, status = _reported(getattr(sol, "extras", None) or {}, bool(sol.found))
        return QPResult(
            np.array(x, dtype=float) if ok else np.full(self.n, np.nan), ok, t, iterations, status
        )


def _as_inequalities(A: np.ndarray, l, u) -> tuple[np.ndarray, np.ndarray]:
    """l ≤ A d ≤ u as G d ≤ h (qpsolvers' form): the rows with a finite upper side, then the
    negated rows with a finite lower side (a row with both sides finite gives two)."""
    m = A.shape[0]
    lo = np.full(m, -np.inf) if l is None else np.asarray(l, float)
    hi = np.full(m, np.inf) if u is None else np.asarray(u, float)
    up, dn = np.isfinite(hi), np.isfinite(lo)
    return np.vstack([A[up], -A[dn]]), np.concatenate([hi[up], -lo[dn]])


def _reported(extras: dict, found: bool) -> tuple[int | None, str]:
    """(iterations, status) from a qpsolvers ``Solution.extras`` (module docstring)."""
    info = extras.get("info")
    iterations = getattr(info, "iter", None)
    if iterations is None and "iterations" in extras:  # quadprog: (iterations, dropped)
        iterations = np.ravel(extras["iterations"])[0]
    status = getattr(info, "status", None)
    if status is None:
        status = extras.get("status")
    if status is None:
        status = "found" if found else "not found"
    return (None if iterations is None else int(iterations)), str(status)


_HIGHS_BANNER_DONE = False


def _swallow_highs_banner() -> None:
    """Construct one ``highspy.Highs()`` with C-level stdout at /dev/null (once per process)."""
    global _HIGHS_BANNER_DONE
    if _HIGHS_BANNER_DONE:
        return
    import highspy

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    _HIGHS_BANNER_DONE = True
