"""OSQP used directly: one persistent solver per controller, refreshed by ``update()`` per QP.

The SQP step QP is dense (2N × 2N, N = 16: 32 variables), and its Hessian changes every
iteration, so the solver is set up once (in the controller's build) with the sparsity pattern of
the *full* dense upper triangle of P, explicit zeros included, and each QP only writes new values
with ``update(Px=..., q=...)``: Px is the CSC data of triu(P) in OSQP's order (column by column,
rows ascending), taken from the dense P by one precomputed ``np.take``.  No scipy.sparse object
is built per QP.

Constraints.  The step QP has none; OSQP always has a constraint matrix, so A = I with bounds
±inf (OSQP clips them to its OSQP_INFTY = 1e30 and treats the rows as loose, with ρ at its
minimum).  ADMM then reduces to a proximal-point iteration with σ = 1e-6 and reaches 1e-9 in one
or two iterations; polishing solves the reduced KKT system exactly.  Finite box bounds on the
step can be passed per QP (``lb``/``ub``), which is all the identity A is for.

Determinism.  OSQP adapts ρ on a wall-clock schedule by default, so two identical runs can
differ; here ``adaptive_rho_interval`` is an integer (25) with ``adaptive_rho_fraction = 0``, and
there is no time limit (OSQP's default 1e10 s), so the same sequence of QPs gives the same
iterates bit for bit.  Warm starting is on: each QP starts from the previous QP's solution.

Tolerances: ``eps_abs = eps_rel = 1e-9`` by default (converged ``sqp`` needs gradients ~1e-9
relative; the RTI variant uses the same settings, and with the loose rows this costs nothing).
"""

from __future__ import annotations

import math

import numpy as np

#: the settings this backend always uses (overridable through ``make_qp_backend(..., **opts)``)
DEFAULT_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": True,
    "warm_starting": True,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "adaptive_rho_fraction": 0.0,
    "check_termination": 1,
    "max_iter": 4000,
}


def available() -> bool:
    try:
        import osqp  # noqa: F401
    except ImportError:
        return False
    return True


class OSQPBackend:
    """Persistent OSQP solver for dense QPs of a fixed size n.

    ``solve(P, q, lb=None, ub=None) -> (d, ok, solver_time_s)`` minimises ½dᵀPd + qᵀd; P is the
    dense symmetric (n, n) matrix (only its upper triangle is read).  ``solver_time_s`` is OSQP's
    own update + solve + polish time of this QP (``info.update_time + solve_time +
    polish_time``; the setup time stays in the build).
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
        self._solver = osqp.OSQP()
        self._solver.setup(P, np.zeros(n), A, self._minf, self._inf, **opts)
        self.last_info = None

    def solve(self, P, q, lb=None, ub=None):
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
        else:
            s.update(q=q, Px=self._Px)
        res = s.solve(raise_error=False)
        info = res.info
        self.last_info = info
        t = info.update_time + info.solve_time + info.polish_time
        ok = info.status_val in self._status_ok
        x = res.x
        if ok and not np.isfinite(x).all():
            ok = False
        return x.copy(), ok, (t if math.isfinite(t) else math.nan)
