"""The benchmark cost in CasADi symbolics, and the IPOPT NLPs built on it (docs/problem.md).

Owns one translation: :meth:`mpc_bench.model.problem.Problem.cost` written as a CasADi ``SX``
expression with the same dynamics (eq. 9), and the potentials and the angle wrap taken from
their one source in :mod:`mpc_bench.model.problem` (:func:`~mpc_bench.model.problem.potential_of_s`
and
:func:`~mpc_bench.model.problem.wrap_fast` evaluated on CasADi symbols), so that IPOPT minimises
exactly the cost every optimality gap is measured on (tests/test_definitions.py checks the
value, the AD gradient and the AD Hessian against the numpy paths).  On top of it,
:func:`build_ipopt_nlp` builds one parametric NLP, p = (x_0, ẋ_d), in single shooting (decision U)
or multiple shooting (decision U and x_1..x_N, dynamics as equalities): built once, solved every
control step.  Used by the ``ipopt`` controller and by :mod:`mpc_bench.model.reference`.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ConfigError
from .constraints import Limits, steer_rate_terms
from .nlp_derivatives import ClosedFormNLP, CostDerivatives, multiple_shooting_derivatives
from .problem import ProblemConfig, potential_of_s, shift_horizon, wrap_fast

SHOOTINGS = ("single", "multiple")

#: How ``nlpsol`` gets the derivatives of the plain multiple-shooting NLPs (setting
#: ``derivatives``): ``closed``, the closed forms of :mod:`mpc_bench.model.nlp_derivatives`; ``ad``,
#: CasADi's AD of the SX expressions.  Single shooting and the constrained NLPs always use AD.
DERIVATIVES = ("closed", "ad")

#: Number of parameters: x_0 (4) then ẋ_d (2).
N_PARAM = 6


#: CasADi's counterparts of the numpy functions :func:`mpc_bench.model.problem.potential_of_s` uses
#: (``fmax`` as ``maximum``), so that the symbolic potential is built by the same operations
_CA_OPS = SimpleNamespace(sqrt=ca.sqrt, maximum=ca.fmax)


def potential_expr(cfg: ProblemConfig, C: np.ndarray, phi, theta, kind: str = "smoothed"):
    """Σ_i J_i(φ, θ) over the singular points C (2M, 2): eq. (13) or the smoothed form of §4.

    Each J_i is F(s_i) of :func:`mpc_bench.model.problem.potential_of_s` evaluated on CasADi
    symbols, s_i = r_i² of eq. (14) with the wrapped Δφ of
    :func:`mpc_bench.model.problem.wrap_fast`.
    """
    inv_a2, inv_b2 = 1.0 / cfg.a**2, 1.0 / cfg.b**2
    total = 0
    for phi_i, theta_i in np.asarray(C, dtype=float):
        dphi = wrap_fast(phi - float(phi_i), ca)
        dtheta = theta - float(theta_i)
        r2 = dphi * dphi * inv_a2 + dtheta * dtheta * inv_b2
        total += potential_of_s(r2, cfg, kind, xp=_CA_OPS)
    return total


def step_expr(cfg: ProblemConfig, x, u):
    """x_{k+1} = f(x_k, u_k), eq. (9) with c1 = c2 = 1."""
    dt = cfg.dt
    return ca.vertcat(
        x[0] + x[2] * dt + 0.5 * dt * dt * u[0],
        x[1] + x[3] * dt + 0.5 * dt * dt * u[1],
        x[2] + u[0] * dt,
        x[3] + u[1] * dt,
    )


def steer_rate_expr(limits: Limits, x):
    """c_i(x) of every wheel for one symbolic state x = (φ, θ, φ̇, θ̇), an (M, 1) SX: the
    regularised steering rate of eq. (4), from :func:`mpc_bench.model.constraints.steer_rate_terms`
    (the numpy constraint's one source) evaluated on CasADi symbols."""
    cross, n2 = steer_rate_terms(
        x[0], x[1], x[2], x[3], ca.DM(limits.x_over_d), ca.DM(limits.y_over_d), xp=ca
    )
    return cross / (n2 + limits.cfg.sigma**2)


def stage_cost_expr(cfg, C, x, xdot_d, kind: str = "smoothed"):
    """ℓ(x_k) for k = 1..N: velocity tracking (q33, q44) plus the potentials; eq. (10)-(11)."""
    ev0 = x[2] - xdot_d[0]
    ev1 = x[3] - xdot_d[1]
    track = 0.5 * cfg.q33 * ev0 * ev0 + 0.5 * cfg.q44 * ev1 * ev1
    return track + potential_expr(cfg, C, x[0], x[1], kind)


def input_cost_expr(cfg, u):
    """½ uᵀ R u, eq. (12)."""
    return 0.5 * cfg.r * (u[0] * u[0] + u[1] * u[1])


def cost_expr(cfg: ProblemConfig, C, x0, xdot_d, U, kind: str = "smoothed"):
    """J(U) of docs/problem.md by forward simulation; ``U`` is (N, 2) symbolic, rows u_k."""
    x = x0
    J = 0
    for k in range(cfg.N):
        u = U[k, :].T
        J += input_cost_expr(cfg, u)
        x = step_expr(cfg, x, u)
        J += stage_cost_expr(cfg, C, x, xdot_d, kind)
    return J


def multiple_shooting_terms(cfg: ProblemConfig, C, x0, xdot_d, us, xs, kind: str = "smoothed"):
    """(J, defects) of a multiple-shooting transcription: the one definition every NLP shares.

    ``us`` are the symbols u_0..u_{N-1} (2 each), ``xs`` the states x_1..x_N (4 each), ``x0``
    the initial state.  J sums, stage by stage, ½ u_kᵀ R u_k + ℓ(x_{k+1}) (the terms of
    :func:`cost_expr`, in the same order), and defect k is x_{k+1} − f(x_k, u_k) of eq. (9);
    how the symbols are laid out in the decision vector is the caller's (IPOPT: all inputs then
    all states; fatrop: stage by stage).
    """
    J = 0
    defects = []
    x_prev = x0
    for u, x in zip(us, xs, strict=True):
        J += input_cost_expr(cfg, u) + stage_cost_expr(cfg, C, x, xdot_d, kind)
        defects.append(x - step_expr(cfg, x_prev, u))
        x_prev = x
    return J, defects


def cost_function(cfg: ProblemConfig, C, kind: str = "smoothed", *, with_grad: bool = False):
    """CasADi Function ``(x0 (4), xdot_d (2), U (N, 2)) -> J`` (and ``dJ/dU (N, 2)`` by AD)."""
    x0 = ca.SX.sym("x0", 4)
    xd = ca.SX.sym("xdot_d", 2)
    U = ca.SX.sym("U", cfg.N, 2)
    J = cost_expr(cfg, C, x0, xd, U, kind)
    if with_grad:
        return ca.Function("J_grad", [x0, xd, U], [J, ca.gradient(J, U)])
    return ca.Function("J", [x0, xd, U], [J])


def tolerance_options(tol: float) -> dict[str, Any]:
    """IPOPT termination options for one tolerance level, kept consistent with each other.

    ``tol`` bounds IPOPT's scaled NLP error; the constraint violation (the multiple-shooting
    dynamics) gets the same bound; the "acceptable" fallback (taken after 15 iterations stuck)
    is one decade looser.
    """
    tol = float(tol)
    if not (tol > 0 and math.isfinite(tol)):
        raise ConfigError(f"IPOPT tolerance {tol!r} must be a finite number > 0")
    return {
        "ipopt.tol": tol,
        "ipopt.constr_viol_tol": tol,
        "ipopt.acceptable_tol": 10.0 * tol,
        "ipopt.acceptable_constr_viol_tol": 10.0 * tol,
    }


#: IPOPT return_status -> common status of :data:`mpc_bench.controllers.base.STATUSES`.
_STATUS_MAP = {
    "Solve_Succeeded": "ok",
    "Solved_To_Acceptable_Level": "ok",
    "Maximum_Iterations_Exceeded": "max_iter",
}


def map_status(return_status: str) -> str:
    """ "ok" for Solve_Succeeded / Solved_To_Acceptable_Level, "max_iter" for
    Maximum_Iterations_Exceeded, "failed" for anything else."""
    return _STATUS_MAP.get(return_status, "failed")


@dataclass
class IpoptNLP:
    """One parametric NLP and its layout.  Decision w = (vec U, [x_1 … x_N]) with vec U = U.ravel().

    In single shooting w = vec U and there are no constraints; in multiple shooting w also holds
    the states x_1..x_N (4 each, after the 2N inputs) and g holds the N dynamics defects
    x_{k+1} - f(x_k, u_k) (x_0 is the parameter), 4 each, all with lbg = ubg = 0.
    """

    solver: ca.Function
    shooting: str
    N: int
    n_w: int
    n_g: int
    #: the ClosedFormNLP the solver was built from, kept alive with it (CasADi holds a pointer)
    oracle: ClosedFormNLP | None = field(default=None, kw_only=True, repr=False)

    @property
    def derivatives(self) -> str:
        return derivatives_of(self.oracle)

    def pack(self, U: np.ndarray, X: np.ndarray | None = None) -> np.ndarray:
        """w from U (N, 2) and, in multiple shooting, the states x_1..x_N (N, 4)."""
        if self.shooting == "single":
            return np.ascontiguousarray(U, dtype=float).ravel()
        if X is None:
            raise ValueError("multiple shooting packs the states too: pass X")
        return np.concatenate([np.ravel(U), np.ravel(X)])

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray | None]:
        """(U (N, 2), states x_1..x_N (N, 4) or None in single shooting) from w."""
        w = np.asarray(w, dtype=float).ravel()
        U = w[: 2 * self.N].reshape(self.N, 2)
        if self.shooting == "single":
            return U, None
        return U, w[2 * self.N :].reshape(self.N, 4)

    def shift_lam_x(self, lam: np.ndarray) -> np.ndarray:
        """Bound multipliers shifted by one stage, like the primal warm start
        (:func:`mpc_bench.model.problem.shift_horizon` on the input blocks and the state blocks)."""
        out = shift_horizon(lam[: 2 * self.N], 2)
        if self.shooting == "single":
            return out
        return np.concatenate([out, shift_horizon(lam[2 * self.N :], 4)])

    def shift_lam_g(self, lam: np.ndarray) -> np.ndarray:
        """Dynamics multipliers (the costates of eq. 16) shifted by one stage."""
        return shift_horizon(lam, 4) if self.n_g else lam


def ipopt_options(
    tol: float, max_iter: int, warm_start: bool, options: dict[str, Any] | None
) -> dict[str, Any]:
    """The ``nlpsol`` options of every IPOPT NLP here: silent, timed, never raising, exact
    Hessian, :func:`tolerance_options`; ``warm_start`` takes the given duals too; ``options``
    merged last."""
    opts: dict[str, Any] = {
        "print_time": False,
        "record_time": True,
        "error_on_fail": False,
        "show_eval_warnings": False,  # NaN warnings would print; the status records them
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": int(max_iter),
        "ipopt.hessian_approximation": "exact",
        **tolerance_options(tol),
    }
    if warm_start:
        opts["ipopt.warm_start_init_point"] = "yes"
    opts.update(options or {})
    return opts


def nlp_problem(x, p, f, g) -> dict[str, Any]:
    """The ``nlpsol`` problem dict {x, p, f, g} with common subexpressions of f and g merged
    (``casadi.cse``): the stages' potentials repeat the same offsets and wraps, and CasADi's
    SX graph keeps a separately built copy of each.  Merged, the functions nlpsol derives from
    them evaluate fewer instructions (measured: f 3268 → 2468, its gradient 6323 → 5043, the
    Lagrangian's Hessian 23938 → 21730 for fatrop's NLP, N = 16; fatrop's step 7 % faster).
    f is the same bit for bit, its derivatives to rounding (reverse mode sums a merged node's
    adjoints in another order); fatrop's plans along the paper scenarios came out identical
    (tests/test_fatrop.py)."""
    return {"x": x, "p": p, "f": ca.cse(f), "g": ca.cse(g)}


def check_derivatives(derivatives: str) -> str:
    """``derivatives`` if it is one of :data:`DERIVATIVES`, else a one-line ConfigError."""
    if derivatives not in DERIVATIVES:
        raise ConfigError(
            f"derivatives = {derivatives!r} is unknown; use one of {', '.join(DERIVATIVES)}"
        )
    return derivatives


@dataclass(frozen=True)
class NLPTerms:
    """An NLP before ``nlpsol``: decision x, parameters p, cost f, constraints g, and the
    closed-form derivatives of f when the transcription has them (multiple shooting)."""

    x: Any
    p: Any
    f: Any
    g: Any
    closed_form: CostDerivatives | None = None

    def problem(self, derivatives: str, name: str) -> dict[str, Any] | ClosedFormNLP:
        """What ``nlpsol`` takes: the problem dict of :func:`nlp_problem` (CasADi's AD), or a
        :class:`~mpc_bench.model.nlp_derivatives.ClosedFormNLP` for ``derivatives = "closed"`` where
        there is a closed form."""
        prob = nlp_problem(self.x, self.p, self.f, self.g)
        if check_derivatives(derivatives) == "ad" or self.closed_form is None:
            return prob
        return ClosedFormNLP(name, prob["x"], prob["p"], prob["f"], prob["g"], self.closed_form)


#: How a builder below turns (name, plugin, problem, options) into its solver: ``casadi.nlpsol``
#: itself (the default: the functions evaluated in CasADi's SX virtual machine), or an
#: ``nlpsol`` on the same functions compiled to C (:class:`mpc_bench.codegen.nlpsol.CompiledNlpsol`,
#: the ``-jit`` controllers).  The problem is the problem dict or a ClosedFormNLP.
NlpsolMaker = Callable[[str, str, Any, dict[str, Any]], Any]


def derivatives_of(oracle: ClosedFormNLP | None) -> str:
    """Which derivatives (:data:`DERIVATIVES`) a solver built from ``oracle`` evaluates: the
    closed forms with a ClosedFormNLP, CasADi's AD without one (the problem dict)."""
    return "ad" if oracle is None else "closed"


def nlpsol_of(
    name: str,
    plugin: str,
    terms: NLPTerms,
    derivatives: str,
    opts: dict[str, Any],
    make_solver: NlpsolMaker = ca.nlpsol,
):
    """(solver made by ``make_solver``, the ClosedFormNLP to keep alive with it or None)."""
    problem = terms.problem(derivatives, name)
    solver = make_solver(name, plugin, problem, opts)
    return solver, problem if isinstance(problem, ClosedFormNLP) else None


def ipopt_terms(cfg: ProblemConfig, C, shooting: str = "multiple") -> NLPTerms:
    """The terms of :func:`build_ipopt_nlp`'s NLP, p = (x_0, ẋ_d): decision U (single
    shooting), or w = (vec U, x_1 … x_N) with the defects and the closed-form derivatives
    (multiple shooting)."""
    N = cfg.N
    p = ca.SX.sym("p", N_PARAM)
    x0, xd = p[:4], p[4:]
    Uw = ca.SX.sym("U", 2 * N)
    Um = ca.reshape(Uw, 2, N)  # column k is u_k; matches numpy U.ravel() (row-major)
    if shooting == "single":
        J = cost_expr(cfg, C, x0, xd, Um.T)
        return NLPTerms(Uw, p, J, ca.SX(0, 1))
    Xw = ca.SX.sym("X", 4 * N)
    Xm = ca.reshape(Xw, 4, N)  # column k is x_{k+1}
    us, xs = [Um[:, k] for k in range(N)], [Xm[:, k] for k in range(N)]
    J, defects = multiple_shooting_terms(cfg, C, x0, xd, us, xs)
    # w = (vec U, x_1 … x_N): u_k at 2k, x_{k+1} at 2N + 4k
    closed = multiple_shooting_derivatives(
        cfg, C, xd, us, xs, range(0, 2 * N, 2), range(2 * N, 6 * N, 4), 6 * N
    )
    return NLPTerms(ca.vertcat(Uw, Xw), p, J, ca.vertcat(*defects), closed)


def shared_terms(builder: Callable[..., NLPTerms], cfg: ProblemConfig, C, *args) -> NLPTerms:
    """``builder(cfg, C, *args)``, built once per process and thread for the same problem.

    The symbolic cost, defects and closed-form derivatives took most of a solver's build
    (measured at N = 16: an ipopt or fatrop controller built in 0.5 s, 0.15 s with the terms
    shared), and every controller, reference and bench cell of one problem built them anew.
    SX expressions are immutable: each caller still makes its own problem dict, ClosedFormNLP
    and ``nlpsol`` from them, so that sharing changes no number and no solver; not across
    threads, as CasADi's reference counts are not atomic."""
    C = np.ascontiguousarray(C, dtype=float)
    return _shared_terms(builder, cfg, C.tobytes(), C.shape, args, threading.get_ident())


@functools.lru_cache(maxsize=16)
def _shared_terms(builder, cfg, C_bytes: bytes, shape: tuple, args: tuple, thread: int):
    return builder(cfg, np.frombuffer(C_bytes, dtype=float).reshape(shape), *args)


def build_ipopt_nlp(
    cfg: ProblemConfig,
    C,
    shooting: str = "multiple",
    tol: float = 1e-6,
    *,
    max_iter: int = 3000,
    warm_start: bool = True,
    options: dict[str, Any] | None = None,
    derivatives: str = "closed",
    make_solver: NlpsolMaker = ca.nlpsol,
) -> IpoptNLP:
    """IPOPT on the *smoothed* cost of docs/problem.md with p = (x_0, ẋ_d); silent, timed, never
    raising.

    ``error_on_fail`` is off: a failure is the recorded ``return_status``, not an exception.
    ``warm_start`` sets ``warm_start_init_point`` so IPOPT takes the given duals (lam_x0, lam_g0)
    as well as the primal start.  The Hessian is exact (the smoothed potential is C²).
    ``options`` are extra ``nlpsol`` options merged last (e.g. ``{"ipopt.max_iter": 2}``).
    ``derivatives`` (:data:`DERIVATIVES`, checked by :meth:`NLPTerms.problem`): in multiple
    shooting, ``closed`` gives IPOPT the closed forms of :mod:`mpc_bench.model.nlp_derivatives`
    where they are shorter (the Lagrangian's Hessian); single shooting always takes CasADi's AD.
    ``make_solver`` (:data:`NlpsolMaker`) makes the solver from the problem and the options.
    """
    if shooting not in SHOOTINGS:
        raise ConfigError(f"shooting = {shooting!r} is unknown; use single or multiple")
    terms = shared_terms(ipopt_terms, cfg, C, shooting)
    opts = ipopt_options(tol, max_iter, warm_start, options)
    solver, oracle = nlpsol_of(f"ipopt_{shooting}", "ipopt", terms, derivatives, opts, make_solver)
    n_w, n_g = int(terms.x.numel()), int(terms.g.numel())
    return IpoptNLP(solver, shooting, cfg.N, n_w, n_g, oracle=oracle)


# ----------------------------------------------------------------------------- the constrained NLP
def limits_rows(limits: Limits, x, s):
    """The 2M rows of stage x (docs/constraints.md): (c(x) + s, c(x) − s), bounded below by
    −β̇_max and above by β̇_max respectively, so that −β̇_max − s ≤ c_i(x) ≤ β̇_max + s."""
    c = steer_rate_expr(limits, x)
    return ca.vertcat(c + s, c - s)


def limits_row_bounds(limits: Limits, n_stages: int) -> tuple[np.ndarray, np.ndarray]:
    """(lbg, ubg) of ``n_stages`` blocks of :func:`limits_rows`."""
    M, b = limits.M, float(limits.cfg.steer_rate_max)
    lb = np.r_[np.full(M, -b), np.full(M, -np.inf)]
    ub = np.r_[np.full(M, np.inf), np.full(M, b)]
    return np.tile(lb, n_stages), np.tile(ub, n_stages)


@dataclass
class LimitsNLP(IpoptNLP):
    """The constrained NLP of docs/constraints.md: w = (vec U, [x_1 … x_N], vec S), S (N, M)
    the slack s_{k,i} of stage k = 1..N (row-major, after the inputs and, in multiple shooting,
    the states).  g = (the 4N dynamics defects in multiple shooting, then the 2M rows of
    :func:`limits_rows` of each stage k = 1..N), with the bounds ``lbg``, ``ubg``; the box
    |u| ≤ u_max and s ≥ 0 are the variable bounds ``lbx``, ``ubx``.
    """

    M: int
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray

    @property
    def _n_state(self) -> int:
        return 4 * self.N if self.shooting == "multiple" else 0

    def pack(self, U: np.ndarray, X: np.ndarray | None = None, S=None) -> np.ndarray:
        """w from U (N, 2), the states x_1..x_N (multiple shooting) and the slack S (N, M)
        (zero when not given)."""
        head = super().pack(U, X)
        S = np.zeros(self.N * self.M) if S is None else np.ravel(S)
        return np.concatenate([head, S])

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray | None]:
        w = np.asarray(w, dtype=float).ravel()
        return super().unpack(w[: 2 * self.N + self._n_state])

    def slack(self, w) -> np.ndarray:
        """S (N, M) from w."""
        w = np.asarray(w, dtype=float).ravel()
        return w[2 * self.N + self._n_state :].reshape(self.N, self.M)

    def shift_lam_x(self, lam: np.ndarray) -> np.ndarray:
        n = 2 * self.N + self._n_state
        return np.concatenate([super().shift_lam_x(lam[:n]), shift_horizon(lam[n:], self.M)])

    def shift_lam_g(self, lam: np.ndarray) -> np.ndarray:
        nd = self._n_state  # one defect of 4 rows per stage in multiple shooting
        head = shift_horizon(lam[:nd], 4) if nd else lam[:0]
        return np.concatenate([head, shift_horizon(lam[nd:], 2 * self.M)])


def build_ipopt_limits_nlp(
    cfg: ProblemConfig,
    C,
    limits: Limits,
    shooting: str = "multiple",
    tol: float = 1e-6,
    *,
    max_iter: int = 3000,
    warm_start: bool = True,
    options: dict[str, Any] | None = None,
    make_solver: NlpsolMaker = ca.nlpsol,
) -> LimitsNLP:
    """IPOPT on the constrained problem of docs/constraints.md, p = (x_0, ẋ_d): min J(U) +
    w_s Σ s subject to the 2MN rows −β̇_max − s ≤ c_i(x_k) ≤ β̇_max + s (eq. 4 regularised,
    :func:`steer_rate_expr`), s ≥ 0 and the box |u_{k,a}| ≤ u_max as variable bounds.

    J and the defects are :func:`build_ipopt_nlp`'s (the same :func:`cost_expr` /
    :func:`multiple_shooting_terms`); in single shooting x_k is the forward simulation of U
    (eq. 9).  Options and ``make_solver`` as in :func:`build_ipopt_nlp`.
    """
    if shooting not in SHOOTINGS:
        raise ConfigError(f"shooting = {shooting!r} is unknown; use single or multiple")
    N, M = cfg.N, limits.M
    p = ca.SX.sym("p", N_PARAM)
    x0, xd = p[:4], p[4:]
    Uw = ca.SX.sym("U", 2 * N)
    Um = ca.reshape(Uw, 2, N)  # column k is u_k; matches numpy U.ravel() (row-major)
    Sw = ca.SX.sym("S", N * M)
    Sm = ca.reshape(Sw, M, N)  # column k-1 is s_k; matches numpy S.ravel() of S (N, M)
    if shooting == "single":
        J = cost_expr(cfg, C, x0, xd, Um.T)
        xs, x = [], x0
        for k in range(N):
            x = step_expr(cfg, x, Um[:, k])
            xs.append(x)
        w, defects = ca.vertcat(Uw, Sw), []
    else:
        Xw = ca.SX.sym("X", 4 * N)
        Xm = ca.reshape(Xw, 4, N)  # column k is x_{k+1}
        xs = [Xm[:, k] for k in range(N)]
        J, defects = multiple_shooting_terms(cfg, C, x0, xd, [Um[:, k] for k in range(N)], xs)
        w = ca.vertcat(Uw, Xw, Sw)
    rows = [limits_rows(limits, xs[k], Sm[:, k]) for k in range(N)]
    g = ca.vertcat(*defects, *rows)
    f = J + float(limits.cfg.slack_weight) * ca.sum1(Sw)
    lb_rows, ub_rows = limits_row_bounds(limits, N)
    n_def = 4 * N if shooting == "multiple" else 0
    um = float(limits.cfg.u_max)
    n_x = 4 * N if shooting == "multiple" else 0
    lbx = np.r_[np.full(2 * N, -um), np.full(n_x, -np.inf), np.zeros(N * M)]
    ubx = np.r_[np.full(2 * N, um), np.full(n_x, np.inf), np.full(N * M, np.inf)]
    opts = ipopt_options(tol, max_iter, warm_start, options)
    solver = make_solver(f"ipopt_limits_{shooting}", "ipopt", nlp_problem(w, p, f, g), opts)
    return LimitsNLP(
        solver,
        shooting,
        N,
        int(w.numel()),
        int(g.numel()),
        M=M,
        lbx=lbx,
        ubx=ubx,
        lbg=np.r_[np.zeros(n_def), lb_rows],
        ubg=np.r_[np.zeros(n_def), ub_rows],
    )


# ----------------------------------------------------------------------------- fatrop
#: fatrop's return code (``stats()["return_status"]``, an int) -> common status.  0 is success;
#: 1 the iteration limit; anything else (-1: exception inside fatrop, restoration failures)
#: is a failure.
_FATROP_STATUS = {0: "ok", 1: "max_iter"}


def map_fatrop_status(return_status: Any) -> str:
    """ "ok" for fatrop's 0, "max_iter" for 1, "failed" for anything else (text included)."""
    try:
        code = int(return_status)
    except (TypeError, ValueError):
        return "failed"
    return _FATROP_STATUS.get(code, "failed")


@dataclass
class StageNLP:
    """A stage-ordered multiple-shooting NLP and its layout.

    Decision w = (u_0, x_1, u_1, x_2, …, u_{N-1}, x_N): row k of ``w.reshape(N, 6)`` is
    (u_k, x_{k+1}).  x_0 is the parameter p[:4], not a decision variable.  g holds the N
    dynamics defects x_{k+1} − f(x_k, u_k), 4 each, all with lbg = ubg = 0, in stage order, so
    that fatrop's structure detection finds the optimal-control structure in the Jacobian.
    """

    solver: ca.Function
    N: int
    n_w: int
    n_g: int
    #: the ClosedFormNLP the solver was built from, kept alive with it (CasADi holds a pointer)
    oracle: ClosedFormNLP | None = field(default=None, kw_only=True, repr=False)

    @property
    def derivatives(self) -> str:
        return derivatives_of(self.oracle)

    def pack(self, U: np.ndarray, X: np.ndarray) -> np.ndarray:
        """w from U (N, 2) and the states x_1..x_N (N, 4)."""
        return np.concatenate([np.asarray(U, dtype=float), np.asarray(X, dtype=float)], 1).ravel()

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray]:
        """(U (N, 2), states x_1..x_N (N, 4)) from w."""
        rows = np.asarray(w, dtype=float).reshape(self.N, 6)
        return rows[:, :2].copy(), rows[:, 2:].copy()


def stage_ordered_nlp(cfg: ProblemConfig, C) -> NLPTerms:
    """The NLP of :class:`StageNLP`'s layout, p = (x_0, ẋ_d), with its closed-form derivatives.

    Cost and defects come from :func:`multiple_shooting_terms`, as in :func:`build_ipopt_nlp`.
    """
    N = cfg.N
    p = ca.SX.sym("p", N_PARAM)
    us = [ca.SX.sym(f"u_{k}", 2) for k in range(N)]
    xs = [ca.SX.sym(f"x_{k + 1}", 4) for k in range(N)]
    J, defects = multiple_shooting_terms(cfg, C, p[:4], p[4:], us, xs)
    w = ca.vertcat(*[v for pair in zip(us, xs, strict=True) for v in pair])
    # row k of w.reshape(N, 6) is (u_k, x_{k+1}): u_k at 6k, x_{k+1} at 6k + 2
    closed = multiple_shooting_derivatives(
        cfg, C, p[4:], us, xs, range(0, 6 * N, 6), range(2, 6 * N, 6), 6 * N
    )
    return NLPTerms(w, p, J, ca.vertcat(*defects), closed)


def build_fatrop_nlp(
    cfg: ProblemConfig,
    C,
    tol: float = 1e-6,
    *,
    max_iter: int = 3000,
    options: dict[str, Any] | None = None,
    derivatives: str = "closed",
    make_solver: NlpsolMaker = ca.nlpsol,
) -> StageNLP:
    """fatrop on the *smoothed* cost, stage-ordered (:class:`StageNLP`); silent, timed, never
    raising.

    ``structure_detection: auto`` reads the stage structure from the Jacobian of g; with x_0 a
    parameter it detects nx = (2, 4, …, 4), nu = (0, 2, …, 2, 0): u_0 takes the place of a free
    initial state.  Fixing x_0 as a decision variable through lbx = ubx gives the textbook
    nx = (4, …), nu = (2, …) and the same iterates (docs/solvers.md); the parameter form needs no
    bounds.  ``options`` are extra ``nlpsol`` options merged last; a ``"fatrop"`` dict in them
    is merged into fatrop's own options.  fatrop checks its own options only when it solves
    (an unknown one raises then, not here).  ``derivatives`` and ``make_solver`` as in
    :func:`build_ipopt_nlp`.
    """
    tol = float(tol)
    if not (tol > 0 and math.isfinite(tol)):
        raise ConfigError(f"fatrop tolerance {tol!r} must be a finite number > 0")
    terms = shared_terms(stage_ordered_nlp, cfg, C)
    extra = dict(options or {})
    fatrop_opts = {"print_level": 0, "tol": tol, "max_iter": int(max_iter)}
    fatrop_opts.update(extra.pop("fatrop", {}))
    opts: dict[str, Any] = {
        "structure_detection": "auto",
        "equality": [True] * int(terms.g.numel()),
        "print_time": False,
        "record_time": True,
        "error_on_fail": False,
        "show_eval_warnings": False,  # NaN warnings would print; the status records them
        "fatrop": fatrop_opts,
        **extra,
    }
    solver, oracle = nlpsol_of("fatrop_stage", "fatrop", terms, derivatives, opts, make_solver)
    n_w, n_g = int(terms.x.numel()), int(terms.g.numel())
    return StageNLP(solver, cfg.N, n_w, n_g, oracle=oracle)


@dataclass
class StageLimitsNLP:
    """The constrained NLP of docs/constraints.md in fatrop's stage order.

    Decision w = (u_0, x_1, s_1, u_1, x_2, s_2, …, u_{N-1}, x_N, s_N): row k of
    ``w.reshape(N, 6 + M)`` is (u_k, x_{k+1}, s_{k+1}).  g is, stage by stage, the defect
    x_{k+1} − f(x_k, u_k) (4 equalities), then the path constraints of stage k: the 2M rows of
    :func:`limits_rows` on (x_k, s_k) and s_k ≥ 0 (from k = 1), and the box on u_k; after the
    last defect the rows of stage N.  fatrop's structure detection then reads stage k's
    controls as (s_k, u_k) and accepts the rows (each depends on its stage only); another
    order (all path constraints last, or a stage's rows before its defect) is refused by the
    interface ("structure of A does not correspond").  Box and s ≥ 0 are rows, not variable
    bounds, as fatrop takes inequalities through g.
    """

    solver: ca.Function
    N: int
    M: int
    n_w: int
    n_g: int
    lbg: np.ndarray
    ubg: np.ndarray

    def pack(self, U: np.ndarray, X: np.ndarray, S: np.ndarray) -> np.ndarray:
        """w from U (N, 2), the states x_1..x_N (N, 4) and the slack S (N, M)."""
        parts = [np.asarray(a, dtype=float) for a in (U, X, S)]
        return np.concatenate(parts, 1).ravel()

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U (N, 2), states x_1..x_N (N, 4), slack S (N, M)) from w."""
        rows = np.asarray(w, dtype=float).reshape(self.N, 6 + self.M)
        return rows[:, :2].copy(), rows[:, 2:6].copy(), rows[:, 6:].copy()


def build_fatrop_limits_nlp(
    cfg: ProblemConfig,
    C,
    limits: Limits,
    tol: float = 1e-6,
    *,
    max_iter: int = 3000,
    options: dict[str, Any] | None = None,
    make_solver: NlpsolMaker = ca.nlpsol,
) -> StageLimitsNLP:
    """fatrop on the constrained problem of docs/constraints.md, in :class:`StageLimitsNLP`'s
    layout; cost and defects are :func:`multiple_shooting_terms`' (those of
    :func:`build_fatrop_nlp`), plus w_s Σ s.  Options and ``make_solver`` as in
    :func:`build_fatrop_nlp`."""
    tol = float(tol)
    if not (tol > 0 and math.isfinite(tol)):
        raise ConfigError(f"fatrop tolerance {tol!r} must be a finite number > 0")
    N, M = cfg.N, limits.M
    p = ca.SX.sym("p", N_PARAM)
    us = [ca.SX.sym(f"u_{k}", 2) for k in range(N)]
    xs = [ca.SX.sym(f"x_{k + 1}", 4) for k in range(N)]
    ss = [ca.SX.sym(f"s_{k + 1}", M) for k in range(N)]
    J, defects = multiple_shooting_terms(cfg, C, p[:4], p[4:], us, xs)
    J += float(limits.cfg.slack_weight) * sum(ca.sum1(s) for s in ss)
    lo_rows, hi_rows = limits_row_bounds(limits, 1)
    um = float(limits.cfg.u_max)
    g: list[Any] = []
    lb: list[np.ndarray] = []
    ub: list[np.ndarray] = []
    eq: list[bool] = []

    def add(expr, lo, hi, equality=False):
        g.append(expr)
        lb.append(np.asarray(lo, dtype=float))
        ub.append(np.asarray(hi, dtype=float))
        eq.extend([equality] * int(expr.numel()))

    def stage_rows(k):  # the rows of x_k and s_k, k = 1..N (index k - 1)
        add(limits_rows(limits, xs[k - 1], ss[k - 1]), lo_rows, hi_rows)
        add(ss[k - 1], np.zeros(M), np.full(M, np.inf))

    for k in range(N):
        add(defects[k], np.zeros(4), np.zeros(4), equality=True)
        if k > 0:
            stage_rows(k)
        add(us[k], np.full(2, -um), np.full(2, um))
    stage_rows(N)
    w = ca.vertcat(*[v for trip in zip(us, xs, ss, strict=True) for v in trip])
    prob = nlp_problem(w, p, J, ca.vertcat(*g))
    extra = dict(options or {})
    fatrop_opts = {"print_level": 0, "tol": tol, "max_iter": int(max_iter)}
    fatrop_opts.update(extra.pop("fatrop", {}))
    opts: dict[str, Any] = {
        "structure_detection": "auto",
        "equality": eq,
        "print_time": False,
        "record_time": True,
        "error_on_fail": False,
        "show_eval_warnings": False,
        "fatrop": fatrop_opts,
        **extra,
    }
    solver = make_solver("fatrop_limits", "fatrop", prob, opts)
    return StageLimitsNLP(
        solver, N, M, int(w.numel()), int(prob["g"].numel()), np.concatenate(lb), np.concatenate(ub)
    )


# ----------------------------------------------------------------------------- calling a solver
#: ``nlpsol`` options of a solver called through :class:`SolverCall` (merged into the builders'
#: ``options``): an unsuccessful solve raises instead of returning quietly
CALL_OPTIONS: dict[str, Any] = {"error_on_fail": True}


class SolverCall:
    """An ``nlpsol`` Function called on numpy buffers allocated once (``Function.buffer``).

    A call with keyword arguments converts every input into a CasADi ``DM`` and every output
    back into one, about 0.15-0.25 ms per solve of these NLPs (docs/solvers.md); a
    ``FunctionBuffer`` reads and writes the numpy arrays below in place.  Write the inputs
    (:attr:`x0`, :attr:`p`, :attr:`lam_x0`, :attr:`lam_g0`; the bounds are fixed: free
    decision variables, equality constraints) and call; the outputs (:attr:`x`, :attr:`lam_x`,
    :attr:`lam_g`, …) are overwritten by the next call, so copy what must outlive it.

    ``stats()`` is the solver's statistics dict of the last call.  Its timing entries are not
    reset per call on a buffer (CasADi accumulates them), so the time of a solve is taken here,
    as the wall time of the call itself (:attr:`wall_time_s`).  Not thread-safe.
    """

    def __init__(self, solver: ca.Function):
        self.solver = solver
        n = {name: solver.sparsity_in(i).nnz() for i, name in enumerate(solver.name_in())}
        self.x0 = np.zeros(n["x0"])
        self.p = np.zeros(n["p"])
        self.lbx = np.full(n["lbx"], -np.inf)
        self.ubx = np.full(n["ubx"], np.inf)
        self.lbg = np.zeros(n["lbg"])
        self.ubg = np.zeros(n["ubg"])
        self.lam_x0 = np.zeros(n["lam_x0"])
        self.lam_g0 = np.zeros(n["lam_g0"])
        self.outputs = {
            name: np.zeros(solver.sparsity_out(i).nnz()) for i, name in enumerate(solver.name_out())
        }
        self.x, self.lam_x, self.lam_g = (self.outputs[k] for k in ("x", "lam_x", "lam_g"))
        self._buffer, self._eval = solver.buffer()
        # the buffer keeps raw pointers: the arrays above live as long as this object
        # (CasADi's stub names a size argument that the binding takes from the memoryview)
        for i, name in enumerate(solver.name_in()):
            self._buffer.set_arg(i, memoryview(getattr(self, name)))  # type: ignore[call-arg]
        for i, name in enumerate(solver.name_out()):
            view = memoryview(self.outputs[name])  # type: ignore[arg-type]
            self._buffer.set_res(i, view)  # type: ignore[call-arg]
        self.wall_time_s = math.nan

    def __call__(self) -> bool:
        """Solve from the current inputs: True when the solver reports success.

        The solver is built with ``error_on_fail`` (:data:`CALL_OPTIONS`): CasADi then raises
        when the solver does not succeed, which is how a step learns its outcome without
        converting ``stats()`` (measured 20-250 µs per step) inside its timed region.  Such a
        raise returns False (the outputs hold the last iterate, ``stats()`` says why); any other
        exception propagates.
        """
        t = time.perf_counter_ns()
        try:
            self._eval()
            return True
        except RuntimeError as exc:
            if "error_on_fail" not in str(exc):  # CasADi's "nlpsol process failed" names it
                raise
            return False
        finally:
            self.wall_time_s = (time.perf_counter_ns() - t) * 1e-9

    def stats(self) -> dict[str, Any]:
        return self._buffer.stats()
