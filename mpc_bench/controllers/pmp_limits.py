"""``pmp`` on the constrained problem (docs/constraints.md, "pmp on the constrained problem").

The paper's descent (eq. 23-24) extended GRAMPC-style to the limits of
:mod:`mpc_bench.model.constraints`:

- the **box** |u_{k,a}| ≤ u_max by projection: every point a step rule evaluates is projected
  onto the box (the ``project`` hook of :func:`.step_rules.descend`), and the gradient the rules
  see has the components that push out of an active bound set to zero (the reduced gradient of
  projected-gradient methods), so that the line searches' decrease tests measure the step that
  is actually taken;
- the **steering-rate limit** |c_i(x_k)| ≤ β̇_max by an augmented Lagrangian in
  Powell-Hestenes-Rockafellar form.  The two inequalities of a row (k, i),
  h⁺ = c − β̇_max ≤ 0 and h⁻ = −c − β̇_max ≤ 0, scaled by s_{k,i} = 1/|∂c_{k,i}/∂U| (at the
  step's warm start, :meth:`AugmentedLagrangian.scales`), carry multipliers λ⁺, λ⁻ ≥ 0 and
  share the penalty ρ:

      L_A(U) = J(U) + Σ_{k,i,±} ψ(s_{k,i} h^±_{k,i}; λ^±_{k,i}, ρ),
      ψ(h; λ, ρ) = (max(0, λ + ρh)² − λ²) / (2ρ),       ∂ψ/∂h = max(0, λ + ρh).

  The scaling makes the penalty's curvature ρ per active row wherever the row sits: unscaled,
  ρ|∂c/∂U|² is largest next to a singular region, exactly where the limit binds.  The gradient
  goes through the condensed costate sum (docs/problem.md): with
  ∂ψ/∂c = s·(max(0, λ⁺ + ρsh⁺) − max(0, λ⁻ + ρsh⁻)) (N, M) and ∂c/∂x (N, M, 4) as in
  :meth:`~mpc_bench.model.constraints.Limits.rates_jacobian`, the state gradient
  ∂ψ/∂x_k = Σ_i ∂ψ/∂c_{k,i} ∂c_{k,i}/∂x_k is added to ∇_Z ℓ before the product Gᵀ·gz
  (:meth:`~mpc_bench.model.problem.Problem.cost_grad_z`'s ``state_term``), never the dense ∂c/∂U.

Real-time iteration: per control step the rule's inner descent on L_A (the whole budget of
gradient evaluations, λ, ρ and s fixed), then one first-order multiplier update at the plan U,

    λ^± ← min(w_s / s, max(0, λ^± + ρ s h^±(U))),

capped so that the rate's own multiplier s·λ stays at most the slack weight w_s (the exact L1
penalty's multipliers lie in [0, w_s], so a state beyond the limit that no input can cure does
not wind the multipliers up without bound), and the penalty update on the plan's violation
V = max_{k,i} max(0, |c| − β̇_max):

    ρ ← min(γ ρ, ρ_max)   if V > V_tol and V > θ V_prev,

else ρ unchanged.  λ is then shifted along the horizon like U (drop stage 1, repeat stage N).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.constraints import Limits
from ..model.problem import Problem, condensing_row_products, shift_horizon

#: initial penalty ρ_0 [cost per (rad/s²)² of the scaled rows]: of the order of J's own
#: curvature in U (eigenvalues about 10-20), so that the first steps at the limit already bend
#: the plan without dwarfing the tracking terms (docs/constraints.md)
AL_PENALTY = 10.0
#: cap on ρ: the line-search rules' steps shrink as 1/ρ; exactness comes from the multipliers,
#: not from ρ → ∞ (measured against a plain quadratic penalty in docs/constraints.md)
AL_PENALTY_MAX = 100.0
AL_GAMMA = 2.0  #: penalty increase factor γ
AL_THETA = 0.5  #: "not shrunk enough": V above this fraction of the previous step's V
AL_VTOL = 1e-3  #: violation [rad/s] below which the penalty is left alone
#: floor on |∂c/∂U| in the row scales [rad/s per rad/s²]: a rate that U hardly moves is not
#: amplified beyond 1/SCALE_FLOOR
SCALE_FLOOR = 1e-3


@dataclass
class ALState:
    """Multipliers and penalty of the augmented Lagrangian, carried across control steps."""

    lam: np.ndarray  #: (N, 2M): λ⁺ in columns :M, λ⁻ in M:, rows the stages k = 1..N
    rho: float
    v_prev: float = math.inf


@dataclass
class ALOracle:
    """:class:`~.step_rules.Oracle` of L_A at one (x_0, ẋ_d, λ, ρ), the box reduced gradient."""

    limits: Limits
    problem: Problem
    x0: np.ndarray
    xdot_d: np.ndarray
    lam: np.ndarray
    rho: float
    #: (N, M) row scales s_{k,i} of the normalised constraints s·h (AugmentedLagrangian.scales)
    scale: np.ndarray
    Z0: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.Z0 = self.problem.free_response(self.x0)
        M = self.limits.M
        self._lp, self._lm = self.lam[:, :M], self.lam[:, M:]
        self._rs = self.rho * self.scale
        self._bmax = self.limits.cfg.steer_rate_max
        self._umax = self.limits.cfg.u_max
        self._w = -self.limits.y_over_d + 1j * self.limits.x_over_d
        self._s2 = self.limits.cfg.sigma**2
        self._gz = np.empty((2 * self.problem.cfg.N, 2))

    # ----------------------------------------------------------- ψ and its state gradient
    def _psi(self, c: np.ndarray) -> tuple[float, np.ndarray]:
        """(Σ ψ, ∂Σψ/∂c) of the rates c (N, M), PHR form on the scaled rows s·h^±."""
        rs = self._rs
        mp = np.maximum(self._lp + rs * (c - self._bmax), 0.0)
        mm = np.maximum(self._lm - rs * (c + self._bmax), 0.0)
        psi = float((mp * mp - self._lp * self._lp + mm * mm - self._lm * self._lm).sum())
        return psi / (2.0 * self.rho), self.scale * (mp - mm)

    def _wheel_terms(self, Z: np.ndarray):
        """u_i, u̇_i and the pieces of eq. (4) at Z = (P; V), as complex numbers u = u_x + i u_y.

        The hot-path form of :func:`mpc_bench.model.constraints.steer_rate_terms` (the source,
        tests/test_pmp_limits.py checks it): u = cos θ e^{iφ} + sin θ w_i with
        w_i = (−y_i + i x_i)/d_max, so cross(u, u̇) = Im(ū u̇) and |u|² = |u|²; one complex
        operation replaces two to four real ones on these (N, M) arrays, where numpy's per-call
        overhead is the cost.
        """
        N = self.problem.cfg.N
        dphi, dth = Z[N:, 0:1], Z[N:, 1:2]
        E = np.exp(1j * Z[:N, 0:1])
        th = Z[:N, 1:2]
        ct, st = np.cos(th), np.sin(th)
        ctE, stE = ct * E, st * E
        u = ctE + st * self._w  # (N, M)
        u_p = 1j * ctE  # ∂u/∂φ, (N, 1): the same for every wheel
        u_t = ct * self._w - stE  # ∂u/∂θ
        ud = u_p * dphi + u_t * dth  # u̇
        cu = u.conj()
        D = u.real * u.real + u.imag * u.imag + self._s2
        c = (cu * ud).imag / D
        return c, D, u, cu, u_p, u_t, ud, ctE, stE, dphi, dth

    def rates_z(self, Z: np.ndarray) -> np.ndarray:
        """c_i(x_k) (N, M) at Z = (P; V) of x_1..x_N."""
        return self._wheel_terms(Z)[0]

    def state_term(self, Z: np.ndarray) -> tuple[float, np.ndarray]:
        """(ψ, ∂ψ/∂Z) at Z = (P; V) of x_1..x_N: ∂ψ/∂x_k = Σ_i ∂ψ/∂c_{k,i} ∂c_{k,i}/∂x_k.

        ∂c/∂x as in :meth:`~mpc_bench.model.constraints.Limits.rates_jacobian`, contracted with
        ∂ψ/∂c as it is formed: ∂c/∂φ̇ = Im(ū u_φ)/D, ∂c/∂θ̇ = Im(ū u_θ)/D and, for q ∈ {φ, θ},
        ∂c/∂q = (Im(ū_q u̇ + ū u̇_q) − 2c Re(ū u_q))/D with u_φφ = −cos θ e^{iφ},
        u_φθ = −i sin θ e^{iφ}, u_θθ = −u.
        """
        c, D, u, cu, u_p, u_t, ud, ctE, stE, dphi, dth = self._wheel_terms(Z)
        psi, dc = self._psi(c)
        g = self._gz
        if not dc.any():  # no row active (most steps): ∂ψ/∂Z = 0, skip the contraction
            g.fill(0.0)
            return psi, g
        a = dc / D
        cup, cut = cu * u_p, cu * u_t
        ud_p = -(ctE * dphi + 1j * stE * dth)  # ∂u̇/∂φ
        ud_t = -(1j * stE * dphi + u * dth)  # ∂u̇/∂θ
        two_c = 2.0 * c
        N = self.problem.cfg.N
        g[:N, 0] = (a * ((u_p.conj() * ud + cu * ud_p).imag - two_c * cup.real)).sum(1)
        g[:N, 1] = (a * ((u_t.conj() * ud + cu * ud_t).imag - two_c * cut.real)).sum(1)
        g[N:, 0] = (a * cup.imag).sum(1)
        g[N:, 1] = (a * cut.imag).sum(1)
        return psi, g

    def rates(self, U: np.ndarray) -> np.ndarray:
        return self.rates_z(self.problem.forward(self.Z0, U))

    # ----------------------------------------------------------- L_A
    def al_cost_grad(self, U: np.ndarray) -> tuple[float, np.ndarray]:
        """(L_A(U), ∇L_A(U)), the full gradient (no box reduction)."""
        return self.problem.cost_grad_z(self.Z0, self.xdot_d, U, state_term=self.state_term)

    def _reduce(self, U: np.ndarray, g: np.ndarray) -> np.ndarray:
        # at an active bound a component of −g that points out of the box is cut by the
        # projection anyway; zeroing it makes the rules' decrease tests (|g|² in armijo and
        # nesterov) measure the step that is taken
        out = ((U >= self._umax) & (g < 0.0)) | ((U <= -self._umax) & (g > 0.0))
        return np.where(out, 0.0, g) if out.any() else g

    def cost(self, U: np.ndarray) -> float:
        # one forward pass for both terms (Z0 is free_response(x0): J(U) of Problem.cost)
        U = np.asarray(U, dtype=float)
        Z = self.problem.forward(self.Z0, U)
        psi, _ = self._psi(self.rates_z(Z))
        return self.problem.cost_of_z(Z, self.xdot_d, U) + psi

    def cost_grad(self, U: np.ndarray) -> tuple[float, np.ndarray]:
        L, g = self.al_cost_grad(U)
        return L, self._reduce(U, g)

    def grad(self, U: np.ndarray) -> np.ndarray:
        return self.cost_grad(U)[1]


class AugmentedLagrangian:
    """The multipliers and penalty of one ``pmp`` controller and their updates (module doc)."""

    def __init__(
        self,
        limits: Limits,
        problem: Problem,
        rho0: float = AL_PENALTY,
        rho_max: float = AL_PENALTY_MAX,
    ):
        self.limits = limits
        self.problem = problem
        self.rho0 = float(rho0)
        self.rho_max = max(float(rho_max), self.rho0)
        gpp, gpv, gvv = condensing_row_products(problem.cfg.N, problem.cfg.dt)
        self._gpp, self._gpv, self._gvv = gpp[:, None], gpv[:, None], gvv[:, None]
        self.reset()

    def reset(self) -> None:
        self.state = ALState(np.zeros((self.problem.cfg.N, 2 * self.limits.M)), self.rho0)

    def scales(self, x0, U) -> np.ndarray:
        """Row scales s_{k,i} = 1/max(|∂c_{k,i}/∂U|, SCALE_FLOOR) at the plan U, (N, M).

        |∂c_{k,i}/∂U|² = Σ_a c_{p,a}² |G_p,k|² + 2 c_{p,a} c_{v,a} G_p,k·G_v,k + c_{v,a}² |G_v,k|²
        with c_{p,a}, c_{v,a} the state derivatives of :meth:`Limits.rates_jacobian` and
        G_p,k, G_v,k the rows of the condensing matrices: exact, without the dense ∂c/∂U (and
        without G: :func:`~mpc_bench.model.problem.condensing_row_products`, O(N)).
        """
        _, Jx = self.limits.rates_jacobian(self.problem.predict(x0, U)[1:])
        cp, cv = Jx[..., :2], Jx[..., 2:]
        n2 = ((cp * cp).sum(-1) * self._gpp + 2.0 * (cp * cv).sum(-1) * self._gpv) + (cv * cv).sum(
            -1
        ) * self._gvv
        return 1.0 / np.maximum(np.sqrt(np.maximum(n2, 0.0)), SCALE_FLOOR)

    def oracle(self, x0, xdot_d, U_warm) -> ALOracle:
        """The oracle of this control step: λ shifted from the last step, ρ, the row scales at
        the warm start (fixed for the step, so that L_A is one function during the descent)."""
        s = self.state
        sc = self.scales(x0, U_warm)
        return ALOracle(self.limits, self.problem, x0, xdot_d, s.lam, s.rho, sc)

    def project(self, U: np.ndarray) -> np.ndarray:
        return self.limits.project_box(U)

    def update(self, oracle: ALOracle, U: np.ndarray) -> dict[str, float]:
        """Multiplier and penalty update at the plan U, then the shift; the step's info."""
        s, cfg = self.state, self.limits.cfg
        c = oracle.rates(U)
        sc = np.hstack([oracle.scale, oracle.scale])
        h = np.hstack([c - cfg.steer_rate_max, -c - cfg.steer_rate_max])
        # the scaled rows' multipliers are λ_c / s: the L1 penalty's bound w_s becomes w_s / s
        lam = np.minimum(np.maximum(s.lam + s.rho * sc * h, 0.0), cfg.slack_weight / sc)
        excess = np.maximum(np.abs(c) - cfg.steer_rate_max, 0.0)
        v = float(excess.max())
        info = {
            "viol_rate_max": v,
            "viol_box_max": float(np.maximum(np.abs(U) - cfg.u_max, 0.0).max()),
            # the penalty and multipliers this plan was computed with
            "al_penalty": s.rho,
            "al_lambda_max": float(s.lam.max()),
        }
        if v > AL_VTOL and v > AL_THETA * s.v_prev:
            s.rho = min(AL_GAMMA * s.rho, self.rho_max)
        s.v_prev = v
        # stage k of this plan is stage k − 1 of the next one, like U
        s.lam = shift_horizon(lam)
        return info
