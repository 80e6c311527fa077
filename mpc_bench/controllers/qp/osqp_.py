"""OSQP used directly: one persistent solver per controller, refreshed by ``update()`` per QP.

The SQP step QP is dense (2N × 2N, N = 16: 32 variables), and its Hessian changes every
iteration, so the solver is set up once (in the controller's build) with the sparsity pattern of
the *full* dense upper triangle of P, explicit zeros included, and each QP only writes new values
with ``update(Px=..., q=...)``: Px is the CSC data of triu(P) in OSQP's order (column by column,
rows ascending), taken from the dense P by one precomputed ``np.take``.  No scipy.sparse object
is built per QP.

Constraints.  The step QP has none; OSQP always has a constraint matrix, so A = I with bounds
±inf (OSQP clips them to its OSQP_INFTY = 1e30 and treats the rows as loose, with ρ at its
minimum).  ADMM then reduces to a proximal-point iteration with σ = 1e-6 and, with the
over-relaxation switched off (``alpha = 1``; OSQP's default 1.6 makes the error contract only by
|1 - α| = 0.6 per iteration here, about 40 iterations to 1e-9), it reaches 1e-12 in 2-3
iterations.  Finite box bounds on the step can be passed per QP (``lb``/``ub``), which is all the
identity A is for.

Polishing is off.  With no active constraint (always the case for the unconstrained step, and
for a box that does not bind) OSQP 1.1.3 prints "Polishing not needed - no active set detected"
on stdout on every solve even with ``verbose=False``, and polishing would not change the
solution then; with a binding box, ADMM at eps 1e-9 (no time limit) is accurate enough.

Determinism.  OSQP adapts ρ on a wall-clock schedule by default, so two identical runs can
differ; here ``adaptive_rho_interval`` is a fixed integer (25 iterations), and there is no time
limit (OSQP's default 1e10 s), so the same sequence of QPs gives the same iterates bit for bit.
``adaptive_rho_fraction`` (the wall-clock fraction) is only read when the interval is 0; OSQP
1.1.3 rejects the value 0 for it ("must be positive"), so it keeps its default.  Warm starting
is on: each QP starts from the previous QP's solution.

Scaling is off (``scaling = 0``): with loose rows the iteration is a proximal-point step whose
convergence does not depend on the conditioning of P, OSQP's Ruiz equilibration would be fixed
from the setup-time P anyway, and re-scaling a new P costs ~18 µs of the ~24 µs per ``update``
(and left errors of ~2e-7 at eps 1e-9 in a prototype, against 2e-13 unscaled).

Tolerances: ``eps_abs = eps_rel = 1e-9`` by default (converged ``sqp`` needs gradients ~1e-9
relative; the RTI variant uses the same settings, and with the loose rows this costs nothing).
"""

from __future__ import annotations

import math

import numpy as np

from .base import QPResult

#: the settings this backend always uses (overridable through ``make_qp_backend(..., **opts)``)
DEFAULT_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": False,  # it prints a line per solve when nothing is active (module docstring)
    "alpha": 1.0,
    "warm_starting": True,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "check_termination": 1,
    "scaling": 0,
    "max_iter": 4000,
}


def available() -> bool:
    try:
        import osqp  # noqa: F401
    except ImportError:
        return False
    return True


class OSQPBackend:
    """Persistent OSQP solver for dense QPs of a fixed size n: a :class:`~.base.QPBackend`.

    ``solve(P, q, lb=None, ub=None) -> QPResult`` minimises ½dᵀPd + qᵀd; P is the dense
    symmetric (n, n) matrix (only its upper triangle is read).  ``solver_time_s`` is OSQP's own
    update + solve + polish time of this QP (``info.update_time + solve_time + polish_time``;
    the setup time stays in the build), ``iterations`` and ``status`` are OSQP's ``info.iter``
    and ``info.status``.
    """

    name = "osqp"

    def __init__(self, n: int, P0=None, **settings):
        import osqp
        import scipy.sparse as sp

        self.n = n
        self._status_ok = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        self._solved = osqp.SolverStatus.OSQP_SOLVED
        opts = dict(DEFAULT_SETTINGS)
        opts.update(settings)
        self.settings = opts
        # full upper triangle, column-major (CSC) order: column j holds rows 0..j
        cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        rows = np.concatenate([np.arange(j + 1) for j in range(n)])
        self._flat = (rows * n + cols).astype(np.intp)
        indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))]).astype(np.int32)
        self._Px = np.empty(self._flat.size)
        P0 = np.eye(n) if P0 is None else np.asarray(P0, dtype=float)
        np.take(P0, self._flat, out=self._Px)
        P = sp.csc_matrix((self._Px.copy(), rows.astype(np.int32), indptr), shape=(n, n))
        A = sp.csc_matrix(sp.identity(n, format="csc"))
        self._inf = np.full(n, np.inf)
        self._minf = -self._inf
        self._bounded = False
        self._setup_args = (P, A, opts)
        self.reset()

    def reset(self) -> None:
        """A fresh solver: forget the warm start *and* the adapted ρ, so that a run started
        after ``reset`` repeats bit for bit (called by the controller's reset)."""
        import osqp

        P, A, opts = self._setup_args
        self._solver = osqp.OSQP()
        self._solver.setup(P, np.zeros(self.n), A, self._minf, self._inf, **opts)
        self._bounded = False
        self.last_info = None
        # The Python wrapper's update()/solve() cost ~10 µs per QP in bookkeeping (a namespace of
        # every info field, the derivative cache); the hot path calls the bound C solver object
        # it wraps instead, when this osqp version has the expected one (checked here once).
        ext = getattr(self._solver, "_solver", None)
        need = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._ext = ext if all(hasattr(ext, a) for a in need) else None

    def solve(self, P, q, lb=None, ub=None, A=None, l=None, u=None, initvals=None) -> QPResult:
        # general rows need the constrained solver's pattern (OSQPConstrainedBackend); the
        # warm start is OSQP's own (the previous QP's primal and dual), so initvals is unused
        if A is not None:
            raise ValueError("this OSQP backend has no general rows; build it with A_pattern")
        s = self._solver
        np.take(P, self._flat, out=self._Px)
        if lb is not None or ub is not None:
            s.update(
                q=q,
                l=self._minf if lb is None else np.asarray(lb, float),
                u=self._inf if ub is None else np.asarray(ub, float),
                Px=self._Px,
            )
            self._bounded = True
        elif self._bounded:
            s.update(q=q, l=self._minf, u=self._inf, Px=self._Px)
            self._bounded = False
        elif self._ext is not None:
            self._ext.update_data_vec(q=q, l=None, u=None)
            self._ext.update_data_mat(P_x=self._Px, P_i=None, A_x=None, A_i=None)
        else:
            s.update(q=q, Px=self._Px)
        if self._ext is not None:
            self._ext.solve()
            info = self._ext.info
            x = np.array(self._ext.solution.x)
        else:
            res = s.solve(raise_error=False)
            info = res.info
            x = np.array(res.x)
        self.last_info = info
        t = info.update_time + info.solve_time + info.polish_time
        ok = info.status_val in self._status_ok and bool(np.isfinite(x).all())
        return QPResult(
            x, ok, (t if math.isfinite(t) else math.nan), int(info.iter), str(info.status)
        )


#: settings of the constrained solver (general rows l ≤ A d ≤ u, docs/constraints.md): OSQP's
#: defaults for over-relaxation and scaling, which the active rows need (unlike the loose rows
#: above), polishing on (it makes the active set exact; with the slack bounds s ≥ 0 some row is
#: always active, so the "Polishing not needed" line is never printed), and the fixed
#: ρ-adaptation interval for determinism.  eps 1e-6: polishing then solves the KKT system of the
#: identified active set exactly (errors ~1e-15 against an active-set solver on the sqp QPs),
#: while eps 1e-8 took 1.5-4x the ADMM iterations for the same polished answer
CONSTRAINED_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "polishing": True,
    "polish_refine_iter": 5,
    "warm_starting": True,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "check_termination": 5,
    "max_iter": 10000,
}


def _csc_pattern(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row indices, column indices, indptr) of a boolean mask's nonzeros in CSC order."""
    cols, rows = np.nonzero(mask.T)  # column-major: by column, rows ascending
    indptr = np.concatenate([[0], np.cumsum(mask.sum(axis=0))]).astype(np.int32)
    return rows.astype(np.int32), cols.astype(np.int32), indptr


class OSQPConstrainedBackend:
    """Persistent OSQP for the constrained step QP: min ½dᵀPd + qᵀd, l ≤ A d ≤ u, lb ≤ d ≤ ub.

    OSQP's constraint matrix is [A; I] on a pattern fixed at construction (``A_pattern``, an
    (m, n) boolean mask; the identity rows carry the bounds), P's on ``P_pattern`` (upper
    triangle used).  Each QP writes new values into both patterns (``update(Px, Ax, q, l, u)``,
    the values taken from the dense matrices by precomputed ``np.take`` indices), so the solver
    is set up once and every QP warm starts from the previous primal-dual pair.  Entries of the
    dense P or A outside the patterns are ignored (the caller's patterns are structural).
    """

    name = "osqp"

    def __init__(self, n: int, A_pattern, P_pattern=None, P0=None, col_scale=None, **settings):
        import osqp
        import scipy.sparse as sp

        self.n = n
        # d = D d̃: OSQP solves for d̃ (P̃ = DPD, q̃ = Dq, Ã = AD, bounds / D).  The sqp controller
        # scales the slack (sqp.OSQP_SLACK_SCALE): the bounds s ≥ 0 carry multipliers ≈ w_s =
        # 1e4 otherwise, which ADMM builds up only slowly
        self._D = np.ones(n) if col_scale is None else np.asarray(col_scale, dtype=float)
        self._DD = np.outer(self._D, self._D)
        A_mask = np.asarray(A_pattern, dtype=bool)
        self.m = A_mask.shape[0]
        if A_mask.shape != (self.m, n):
            raise ValueError(f"A_pattern has shape {A_mask.shape}, expected (m, {n})")
        P_mask = np.ones((n, n), bool) if P_pattern is None else np.asarray(P_pattern, bool)
        P_mask = np.triu(P_mask | np.eye(n, dtype=bool))
        self._status_ok = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        opts = dict(CONSTRAINED_SETTINGS)
        opts.update(settings)
        self.settings = opts
        pr, pc, pptr = _csc_pattern(P_mask)
        self._P_take = (pr.astype(np.intp) * n + pc).astype(np.intp)
        full = np.vstack([A_mask, np.eye(n, dtype=bool)])
        ar, ac, aptr = _csc_pattern(full)
        a_rows = ar < self.m
        # values of the A part from the dense A (row-major flat index); the identity rows are 1
        self._A_take = (ar[a_rows].astype(np.intp) * n + ac[a_rows]).astype(np.intp)
        self._A_slot = np.nonzero(a_rows)[0]
        self._Ax = np.ones(ar.size)
        self._Px = np.empty(pr.size)
        P0 = np.eye(n) if P0 is None else np.asarray(P0, dtype=float)
        np.take(P0, self._P_take, out=self._Px)
        self._P = sp.csc_matrix((self._Px.copy(), pr, pptr), shape=(n, n))
        self._A = sp.csc_matrix((self._Ax.copy(), ar, aptr), shape=(self.m + n, n))
        self._l = np.full(self.m + n, -np.inf)
        self._u = np.full(self.m + n, np.inf)
        self._osqp = osqp
        self.reset()

    def reset(self) -> None:
        """A fresh solver: no warm start, ρ at its initial value (a run repeats bit for bit)."""
        self._solver = self._osqp.OSQP()
        # copies: OSQP's wrapper writes later update() values into the matrices it was set up
        # with, and a reset must start from the same data (a run repeats bit for bit)
        self._solver.setup(
            self._P.copy(),
            np.zeros(self.n),
            self._A.copy(),
            np.full(self.m + self.n, -np.inf),
            np.full(self.m + self.n, np.inf),
            **self.settings,
        )
        self.last_info = None

    def solve(self, P, q, lb=None, ub=None, A=None, l=None, u=None, initvals=None) -> QPResult:
        m, n, D = self.m, self.n, self._D
        np.take(np.asarray(P, float) * self._DD, self._P_take, out=self._Px)
        if A is not None:
            self._Ax[self._A_slot] = np.take(np.asarray(A, float) * D, self._A_take)
        self._l[:m] = -np.inf if l is None else l
        self._u[:m] = np.inf if u is None else u
        self._l[m:] = -np.inf if lb is None else np.asarray(lb, float) / D
        self._u[m:] = np.inf if ub is None else np.asarray(ub, float) / D
        # the identity rows of [A; I] carry the bounds on d̃ = d / D
        s = self._solver
        s.update(q=np.asarray(q, float) * D, l=self._l, u=self._u, Px=self._Px, Ax=self._Ax)
        res = s.solve(raise_error=False)
        info = res.info
        x = np.array(res.x, dtype=float) * D
        self.last_info = info
        t = info.update_time + info.solve_time + info.polish_time
        ok = info.status_val in self._status_ok and bool(np.isfinite(x).all())
        return QPResult(
            x if ok else np.full(n, np.nan),
            ok,
            (t if math.isfinite(t) else math.nan),
            int(info.iter),
            str(info.status),
        )
