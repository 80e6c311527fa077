"""The benchmark problem: one MPC solve of the paper's spherical ICM controller (docs/problem.md).

Owns the dynamics (eq. 9), the held desired velocity (eq. 18-22), the cost (eq. 6, 10-14) with the
original and the smoothed repulsive potentials, and its exact gradient, both by the costate
recursion of the discrete Pontryagin minimum principle (eq. 16, 17, 24) and in condensed,
vectorised form for the hot path.  Every controller and every reference solver evaluates *this*
cost, so optimality gaps compare like with like.

Condensed form.  With c1 = c2 = 1 the two axes decouple and, for the input sequence
U = (u_0 ... u_{N-1}) of shape (N, 2), the predicted positions and velocities at k = 1..N are

    P = p_0 + k dt v_0 + G_p U,      G_p[k-1, j] = dt² (k - j - 1/2)   for j < k,
    V = v_0 + G_v U,                 G_v[k-1, j] = dt                  for j < k,

and ∇J(U) = U R + G_pᵀ ∇_P ℓ + G_vᵀ ∇_V ℓ.  G_p and G_v are lower-triangular Toeplitz, so
neither is ever formed: G_v U = dt·S with S the prefix sums of U, G_p U = dt²(ΣS − S/2) (the
forward recursion of eq. 9 summed), and the transposed products are reversed cumulative sums,
which is exactly the backward costate recursion of eq. (16), (17), (24) (:meth:`Problem.forward`,
:meth:`Problem.costate_sum`; :meth:`Problem.gradient_costate` is its step-by-step reference).
Time and memory per evaluation are O(N) (an N × N matrix is 8 N² bytes: 74.5 GiB at
N = 100000), and np.cumsum adds sequentially without BLAS, so these numbers do not depend on
the CPU's BLAS kernels.  :func:`condensing_matrix` builds the dense G for the dense condensed
QP of the numpy ``sqp`` and for tests.

One source each (tests/test_definitions.py checks every other path against it): the
potentials' algebra is :func:`potential_of_s`, the receding-horizon shift :func:`shift_horizon`;
the angle wrap is :func:`mpc_bench.model.robot.wrap_angle`, with :func:`wrap_fast` its hot-path
form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields

import numpy as np

from ..errors import ConfigError
from .robot import wrap_angle, wrap_scalar

POTENTIALS = ("smoothed", "original")

#: |θ_d| within this of π/2 means the set point is a pure rotation: φ is undefined there, so its
#: error is taken as zero (docs/problem.md).
POLE_BAND = 0.05
#: below this measured ρ [m/s] the measured (φ, θ) are undefined: a controller keeps its own
#: (the simulator's MPC state) and the metrics skip the sample (docs/simulation.md)
RHO_HOLD = 1e-3

#: floor on r_i in the original potential, which is infinite at r_i = 0: there it stays finite
#: (μ·1e18) with a zero gradient, instead of turning every later number into NaN
R_FLOOR = 1e-9


def wrap_fast(a, xp=np):
    """Wrap to (-π, π] up to one rounding at the interval ends: the hot-path wrap of Δφ.

    The one fast path of :func:`mpc_bench.model.robot.wrap_angle` (the source of the wrap): bit for
    bit the same result, except where that result is within a few ulp(a) of ±π, where this one
    may differ by those ulp or return the other end (tests/test_definitions.py checks exactly
    that).  It skips wrap_angle's end fix-ups, which would cost ~20 % of a PMP iteration, and
    uses ``xp.ceil`` only, so that ``xp=casadi`` gives the symbolic wrap of
    :mod:`mpc_bench.model.casadi_nlp` (AD derivative 1).  The ends never matter here because every
    potential vanishes for |Δφ| > a·r0 < π (docs/problem.md).
    """
    return a - 2.0 * np.pi * xp.ceil((a - np.pi) * (0.5 / np.pi))


def shift_horizon(v: np.ndarray, block: int = 1) -> np.ndarray:
    """Receding-horizon shift of a stage-ordered array: drop stage 0, repeat the last stage.

    The one definition of the warm-start shift.  Stages are the first ``block`` entries along
    axis 0 each: rows of a plan U (N, 2) with ``block = 1``, or blocks of a flat vector such as
    IPOPT's multipliers (``block`` = 2 per input, 4 per state).  Returns a new array; ``v`` is
    not modified.  Callers that want another last stage (e.g. the states propagated by eq. 9)
    overwrite it.
    """
    out = np.empty_like(v)
    out[:-block] = v[block:]
    out[-block:] = v[-block:]
    return out


@dataclass(frozen=True)
class ProblemConfig:
    """Every number of one MPC problem (docs/problem.md).  Units: rad, s.

    The paper publishes N, dt, K (solver side), x_max, r0, a, b but not Q, R, μ; the defaults
    below are this suite's documented choice (docs/overview.md, "Default weights"):

    - ``kp`` = q11/q33 = q22/q44 = 6 [1/s], the gain of eq. (18)-(19), Fig. 3's k_p;
    - ``q33`` = ``q44`` = 200 [s²/rad²·(1/s)²]: with these a, b the Hessian of J w.r.t. U is
      roughly q33·0.04 + R, so with R = 10 its eigenvalues lie in about [10, 20] and the paper's
      K = 0.065 contracts every mode (0.35 ≤ |1 - Kλ| < 1); q33 ≈ 1 would make K = 0.065 about
      100 times too small (docs/solvers.md);
    - ``r`` = 10: R = r·I; sqrt(r/q33) ≈ 0.22 s is the time constant of velocity tracking,
      inside the 0.32 s horizon;
    - ``mu`` = 200: the potentials have to compete with the tracking term (q33 · 1 (rad/s)² per
      stage) to bend the predicted path around the r0 ellipses at x_max = π.  Chosen from a
      closed-loop sweep with `pmp` over every shipped scenario (docs/overview.md, "Default
      weights"):
      μ = 100 passes the Fig. 5 singular points at r ≈ 0.4; μ = 200 at r ≈ 0.85 with no
      diverged step anywhere; μ = 300 already diverges at one step of Fig. 5 (deep inside a
      potential the gradient ∝ μ/b² is too steep for a fixed K, the paper's own warning).
    """

    dt: float = 0.02  #: control period and MPC step [s]
    N: int = 16  #: horizon [steps]
    kp: float = 6.0  #: q11/q33 = q22/q44, gain of the desired velocity, eq. (18)-(19) [1/s]
    q33: float = 200.0  #: weight on the φ̇ tracking error
    q44: float = 200.0  #: weight on the θ̇ tracking error
    r: float = 10.0  #: R = r·I, weight on the input (ICM acceleration)
    mu: float = 200.0  #: scale μ of the repulsive potentials, eq. (13)
    r0: float = 1.4  #: influence radius of the potentials (normalised), eq. (13)
    a: float = 0.5  #: φ half-axis of the normalised distance, eq. (14) [rad]
    b: float = 0.15  #: θ half-axis of the normalised distance, eq. (14) [rad]
    eps: float = 0.1  #: smoothing ε of the smoothed potential (normalised)
    delta: float = 0.1  #: smoothing δ of the smoothed potential
    x_max: float = math.pi  #: ICM speed limit, eq. (21)-(22) [rad/s]
    potential: str = "smoothed"  #: which potential the *controller* descends on

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "potential":
                if v not in POTENTIALS:
                    raise ConfigError(
                        f"potential = {v!r} is unknown; use one of {', '.join(POTENTIALS)}"
                    )
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{f.name} = {v!r} must be a finite number")
        if int(self.N) != self.N or self.N < 1:
            raise ConfigError(f"N = {self.N} must be an integer >= 1 (the horizon in steps)")
        object.__setattr__(self, "N", int(self.N))
        for name in ("dt", "r", "r0", "a", "b", "x_max"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} = {getattr(self, name)} must be > 0")
        for name in ("kp", "q33", "q44", "mu", "eps", "delta"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} = {getattr(self, name)} must be >= 0")

    @property
    def Q(self) -> np.ndarray:
        """Q = diag(q11, q22, q33, q44) of eq. (11); q11, q22 only set the desired velocity."""
        return np.diag([self.kp * self.q33, self.kp * self.q44, self.q33, self.q44])

    @property
    def R(self) -> np.ndarray:
        """R of eq. (12)."""
        return self.r * np.eye(2)

    @classmethod
    def from_settings(cls, settings) -> ProblemConfig:
        """The config named by a flat settings mapping (:func:`mpc_bench.sim.settings.resolve`):
        its fields, picked by name, other keys ignored.  Here, not in the settings module, so
        that the controllers build their problem without importing a higher layer."""
        return cls(**{f.name: settings[f.name] for f in fields(cls)})

    def replace(self, **changes) -> ProblemConfig:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise TypeError(f"unknown ProblemConfig field(s): {', '.join(sorted(unknown))}")
        d.update(changes)
        return ProblemConfig(**d)


def dynamics_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂f/∂x and B = ∂f/∂u of eq. (9) with c1 = c2 = 1."""
    A = np.eye(4)
    A[0, 2] = A[1, 3] = dt
    B = np.zeros((4, 2))
    B[0, 0] = B[1, 1] = 0.5 * dt * dt
    B[2, 0] = B[3, 1] = dt
    return A, B


def simulate(x0, U, dt: float) -> np.ndarray:
    """States x_0..x_N (N+1, 4) under eq. (9), step by step (reference for the condensed form)."""
    A, B = dynamics_matrices(dt)
    U = np.asarray(U, dtype=float)
    X = np.empty((U.shape[0] + 1, 4))
    X[0] = x0
    for k in range(U.shape[0]):
        X[k + 1] = A @ X[k] + B @ U[k]
    return X


def condensing_matrix(N: int, dt: float) -> np.ndarray:
    """The dense condensing matrix G = (G_p; G_v), shape (2N, N), of the module docstring.

    Rows 0..N-1 give the positions, N..2N-1 the velocities of x_1..x_N.  O(N²) memory, so
    :class:`Problem` never builds it: only the dense condensed QP of the numpy ``sqp`` (whose
    Hessian is 2N × 2N anyway), the dense ∂c/∂U of
    :meth:`mpc_bench.model.constraints.Limits.jacobian_u` and tests that check the O(N) recursions
    against it use it.
    """
    k = np.arange(1, N + 1)[:, None]
    j = np.arange(N)[None, :]
    lower = j < k
    return np.vstack([np.where(lower, dt * dt * (k - j - 0.5), 0.0), np.where(lower, dt, 0.0)])


def condensing_row_products(N: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(|G_p,k|², G_p,k·G_v,k, |G_v,k|²) for the rows k = 1..N of G, each (N,), in O(N).

    Row k of G_p holds dt²(m − ½) for m = 1..k and row k of G_v holds dt k times, so the three
    are prefix sums of dt⁴(m − ½)², dt³(m − ½) and dt².
    """
    gp = dt * dt * (np.arange(1, N + 1) - 0.5)
    return np.cumsum(gp * gp), dt * np.cumsum(gp), dt * dt * np.arange(1.0, N + 1)


def set_point_error(phi, theta, target):
    """(e_φ, e_θ) = (wrap(φ_d − φ), θ_d − θ) toward the set point, broadcasting over φ, θ.

    e_φ is 0 when the target is a pure rotation (|θ_d| within ``POLE_BAND`` of π/2), where
    φ is undefined (docs/problem.md).  Shared by the desired velocity and the potential-field
    controller.
    """
    phi_d, theta_d = float(target[0]), float(target[1])
    e_theta = theta_d - np.asarray(theta, dtype=float)
    if abs(theta_d) > 0.5 * math.pi - POLE_BAND:
        return np.zeros(np.broadcast_shapes(np.shape(phi), e_theta.shape)), e_theta
    return np.asarray(wrap_angle(phi_d - np.asarray(phi, dtype=float))), e_theta


def desired_velocity(x0, target, cfg: ProblemConfig) -> np.ndarray:
    """Held desired ICM velocity ẋ_d, eq. (18)-(22), pointing *toward* the set point.

    The φ error is wrapped (the short way round) and set to zero when the target is a pure
    rotation (|θ_d| within ``POLE_BAND`` of π/2), where φ is undefined.  The numbers of
    :func:`set_point_error`, computed on Python floats: every controller's timed step starts
    here, and the array version took tens of µs (tests/test_problem.py checks it bit for bit).
    """
    phi_d, theta_d = float(target[0]), float(target[1])
    e_theta = theta_d - float(x0[1])
    if abs(theta_d) > 0.5 * math.pi - POLE_BAND:
        e_phi = 0.0
    else:
        e_phi = wrap_scalar(phi_d - float(x0[0]))
    v_phi, v_theta = cfg.kp * e_phi, cfg.kp * e_theta
    n = math.hypot(v_phi, v_theta)
    if n > cfg.x_max:
        s = cfg.x_max / n
        v_phi, v_theta = v_phi * s, v_theta * s
    return np.array((v_phi, v_theta))


#: np.cumsum without its Python wrapper (half its cost on the (N, 2) arrays of the hot path);
#: a sequential sum in index order, no BLAS
_prefix_sum = np.add.accumulate


def potential_of_s(s, cfg: ProblemConfig, kind: str = "smoothed", order: int = 0, xp=np):
    """One repulsive potential J_i = F(s) as a function of s = r_i² (eq. 14), and F', F''.

    The one source of the potentials' algebra; everything else is built from it or tested
    against it (tests/test_definitions.py):

    - ``"original"``, eq. (13): F = μ w², w = max(0, 1/r − 1/r0), r = √s floored at ``R_FLOOR``;
      F' = −μ w / r³ (the floor only keeps the centre finite: there ∇J = F'·∇s vanishes with ∇s);
    - ``"smoothed"`` (§4, docs/problem.md): F = μ w³/(w + δ), w = max(0, 1/ρ − 1/r0),
      ρ = √(s + ε²); with J_w = μ w²(2w + 3δ)/(w + δ)², J_ww = 2μ w(w² + 3δw + 3δ²)/(w + δ)³ and
      dw/ds = −1/(2ρ³):  F' = −J_w/(2ρ³),  F'' = J_ww/(4ρ⁶) + 3 J_w/(4ρ⁵).

    Gradient and Hessian with respect to z = (φ, θ) follow by the chain rule through
    s = (Δφ/a)² + (Δθ/b)²: ∇J = F'·∇s, ∇s = 2S, S = (Δφ/a², Δθ/b²), and
    ∇²J = F''·∇s∇sᵀ + F'·diag(2/a², 2/b²) (:meth:`Problem.potential_grad`,
    :meth:`Problem.potential_hessian`; the costate recursion of eq. 16-17 and 24 carries ∇J).

    ``order`` 0 returns F, 1 (F, F'), 2 (F, F', F''; smoothed only: the original potential is
    not C² at r = r0).  ``xp`` supplies ``sqrt`` and ``maximum``: numpy by default; at order 0
    an object with CasADi's ``sqrt`` and ``fmax`` gives the symbolic F of
    :func:`mpc_bench.model.casadi_nlp.potential_expr` by the same operations.
    """
    mu, inv_r0 = cfg.mu, 1.0 / cfg.r0
    if kind == "original":
        inv_r = 1.0 / xp.sqrt(xp.maximum(s, R_FLOOR**2))
        w = xp.maximum(0.0, inv_r - inv_r0)
        F = mu * w * w
        if order == 0:
            return F
        if order == 1:
            return F, -mu * w * inv_r**3
        raise ValueError("the original potential has no second derivative at r = r0")
    if kind != "smoothed":
        raise ConfigError(f"potential = {kind!r} is unknown; use one of {', '.join(POTENTIALS)}")
    rho = xp.sqrt(s + cfg.eps**2)
    w = xp.maximum(0.0, 1.0 / rho - inv_r0)
    dl = cfg.delta
    F = mu * w**3 / (w + dl)
    if order == 0:
        return F
    Jw = mu * w * w * (2.0 * w + 3.0 * dl) / (w + dl) ** 2
    F1 = -Jw / (2.0 * rho**3)
    if order == 1:
        return F, F1
    Jww = 2.0 * mu * w * (w * w + 3.0 * dl * w + 3.0 * dl * dl) / (w + dl) ** 3
    return F, F1, Jww / (4.0 * rho**6) + 3.0 * Jw / (4.0 * rho**5)


class Problem:
    """Cost J(U) and its gradient for one robot's singular points and one :class:`ProblemConfig`.

    Built once per controller; every per-step method takes x_0 and ẋ_d so that nothing is
    rebuilt inside the control loop.  Arrays are float64; U has shape (N, 2).
    """

    def __init__(self, cfg: ProblemConfig, singular_points):
        self.cfg = cfg
        C = np.asarray(singular_points, dtype=float)
        if C.ndim != 2 or C.shape[1] != 2 or C.shape[0] < 1:
            raise ConfigError(f"singular_points must have shape (2M, 2), got {C.shape}")
        self.C = C
        N, dt = cfg.N, cfg.dt
        self.A, self.B = dynamics_matrices(dt)
        # G U and Gᵀ gz are formed by the O(N) recursions of forward and costate_sum, never
        # as products with the (2N × N) G (module docstring)
        self._kdt = np.concatenate([np.arange(1, N + 1) * dt, np.zeros(N)])[:, None]  # × v_0
        self._dt2 = dt * dt
        self._pos_mask = np.concatenate([np.ones(N), np.zeros(N)])[:, None]  # multiplies p_0
        self._inv_ab2 = np.array([1.0 / cfg.a**2, 1.0 / cfg.b**2])
        self._qv = np.array([cfg.q33, cfg.q44])
        self._rdiag = np.array([cfg.r, cfg.r])
        self._inv_r0 = 1.0 / cfg.r0
        # hot-path copies: singular-point coordinates as rows, scaled by 1/a and 1/b
        self._Cphi = C[:, 0][None, :]
        self._Cth_b = (C[:, 1] / cfg.b)[None, :]
        self._gz = np.empty((2 * N, 2))

    # ------------------------------------------------------------------ trajectory
    def free_response(self, x0) -> np.ndarray:
        """Positions and velocities of x_1..x_N for U = 0, shape (2N, 2); (..., 2N, 2) for a
        batch x0 (..., 4)."""
        x0 = np.asarray(x0, dtype=float)[..., None, :]
        p0, v0 = x0[..., :2], x0[..., 2:]
        return self._pos_mask * p0 + self._kdt * v0 + (1.0 - self._pos_mask) * v0

    def forward(self, Z0, U) -> np.ndarray:
        """Z = Z0 + G U: positions and velocities of x_1..x_N, shape (2N, 2), in O(N).

        The forward recursion of eq. (9), v_{k+1} = v_k + dt u_k and
        p_{k+1} = p_k + dt v_k + ½dt² u_k, summed in closed form: with the prefix sums
        S_k = u_0 + … + u_{k−1}, V_k = v_0 + dt S_k and P_k = p_0 + k dt v_0 + dt²(S_1 + … + S_k
        − S_k/2), the products G_v U and G_p U of the module docstring without the (2N × N) G.
        np.cumsum adds in order without BLAS, so the numbers do not depend on the CPU's BLAS
        kernels.  Z0 is :meth:`free_response` (x_0).  The stage axis comes first: U of shape
        (N, ..., 2) is a batch of plans along its middle axes (Z0 (2N, ..., 2)), each summed
        alone; the hot path's single plan (N, 2) pays nothing for that.
        """
        N = self.cfg.N
        Z = np.empty((2 * N,) + U.shape[1:])
        S = _prefix_sum(U, 0, None, Z[N:])  # S_k, k = 1..N
        P = _prefix_sum(S, 0, None, Z[:N])  # S_1 + … + S_k
        P -= 0.5 * S
        P *= self._dt2
        S *= self.cfg.dt
        Z += Z0
        return Z

    def costate_sum(self, gz) -> np.ndarray:
        """Gᵀ gz, shape (N, 2), by the backward costate recursion of eq. (16), (17), (24), in O(N).

        gz = (∇_P ℓ; ∇_V ℓ) of x_1..x_N (2N, 2).  With A, B of eq. (9): λ_N = ∇ℓ(x_N),
        λ_k = ∇ℓ(x_k) + Aᵀλ_{k+1}, i.e. λ_p,k = Σ_{m≥k} ∇_P ℓ_m (a reversed cumulative sum) and
        λ_v,k = Σ_{m≥k} (∇_V ℓ_m + dt λ_p,m+1) (another one), and the input part of
        ∂H/∂u_k = R u_k + Bᵀλ_{k+1} is Bᵀλ_{k+1} = ½dt² λ_p,k+1 + dt λ_v,k+1 — the rows of Gᵀ gz
        without the (N × 2N) Gᵀ; sequential sums without BLAS, so the numbers do not depend on
        the CPU's BLAS kernels.  :meth:`gradient_costate` is the step-by-step reference.
        """
        N, dt = self.cfg.N, self.cfg.dt
        lam_p = _prefix_sum(gz[N - 1 :: -1], 0)  # λ_p,N … λ_p,1 (reversed order)
        lam_v = np.empty((N, 2))
        np.multiply(lam_p[:-1], dt, out=lam_v[1:])  # dt λ_p,m+1 beside ∇_V ℓ_m, λ_p,N+1 = 0
        lam_v[0] = 0.0
        lam_v += gz[: N - 1 : -1]
        _prefix_sum(lam_v, 0, None, lam_v)
        lam_v *= dt
        lam_p *= 0.5 * dt * dt
        lam_v += lam_p
        return lam_v[::-1]

    def predict(self, x0, U) -> np.ndarray:
        """States x_0..x_N, shape (N+1, 4), by the O(N) forward recursion (:meth:`forward`).

        Leading axes are a batch: x0 (..., 4) and U (..., N, 2) give (..., N+1, 4), each plan
        by the same operations as alone, so bit for bit its own prediction (the closed loop
        predicts a chunk's plans in one call to measure their violations)."""
        x0 = np.asarray(x0, dtype=float)
        Z0, U = self.free_response(x0), np.asarray(U, dtype=float)
        # forward sums along its first axis: a batch's stage axis goes there and back (views;
        # for a single plan swapaxes(0, 0) is the array itself)
        Z = self.forward(Z0.swapaxes(0, -2), U.swapaxes(0, -2)).swapaxes(0, -2)
        N = self.cfg.N
        X = np.empty(Z.shape[:-2] + (N + 1, 4))
        X[..., 0, :] = x0
        X[..., 1:, :2] = Z[..., :N, :]
        X[..., 1:, 2:] = Z[..., N:, :]
        return X

    # ------------------------------------------------------------------ potentials
    def _deltas(self, P):
        D = P[..., None, :] - self.C  # (..., 2M, 2)
        D[..., 0] = wrap_fast(D[..., 0])
        return D

    def normalised_distance(self, phi_theta) -> np.ndarray:
        """r_i of eq. (14) for points (..., 2) against every singular point: shape (..., 2M)."""
        D = self._deltas(np.asarray(phi_theta, dtype=float))
        return np.sqrt((D * D * self._inv_ab2).sum(-1))

    def potential(self, P, kind: str | None = None) -> np.ndarray:
        """Σ_i J_i at each point of P (..., 2): eq. (13) ('original') or the smoothed form.

        Σ_i F(s_i) of :func:`potential_of_s`, the source of the potentials' algebra.
        """
        kind = kind or self.cfg.potential
        D = self._deltas(np.asarray(P, dtype=float))
        r2 = (D * D * self._inv_ab2).sum(-1)
        return potential_of_s(r2, self.cfg, kind).sum(-1)

    def potential_grad(self, P, kind: str | None = None):
        """(Σ_i J_i, ∇_(φ,θ) Σ_i J_i) at each point of P (N, 2): shapes (N,) and (N, 2).

        ∇J_i = F'(s_i)·2S_i (:func:`potential_of_s`).  The original potential takes F and F'
        from there; the smoothed one is the hot path of :meth:`cost_grad_z` (every PMP step and
        every SQP line-search trial) and keeps its fused arrangement of the same algebra,
        J = μw²·w/(w+δ), 2F' = −μw²(2w+3δ)/((w+δ)²ρ³): one reciprocal instead of three
        divisions, and the numbers every recorded run was made with (tests/test_definitions.py
        checks it against the source).
        """
        kind = kind or self.cfg.potential
        D = self._deltas(P)
        S = D * self._inv_ab2  # ½ ∂(r²)/∂(φ, θ)
        r2 = (D * S).sum(-1)
        if kind == "original":
            J, F1 = potential_of_s(r2, self.cfg, kind, 1)
            c = 2.0 * F1  # ∇J = F'·2S; the doubling is exact in binary floating point
        else:
            mu = self.cfg.mu
            inv_rho = 1.0 / np.sqrt(r2 + self.cfg.eps**2)
            w = np.maximum(0.0, inv_rho - self._inv_r0)
            wd = 1.0 / (w + self.cfg.delta)
            w2 = w * w
            J = mu * w2 * w * wd
            c = -mu * w2 * (2.0 * w + 3.0 * self.cfg.delta) * wd * wd * inv_rho**3
        g = (c[..., None] * S).sum(-2)
        return J.sum(-1), g

    def potential_hessian(self, P) -> np.ndarray:
        """Exact Hessian of the smoothed Σ_i J_i w.r.t. (φ, θ) at each point of P: (N, 2, 2).

        H = Σ_i F''·∇s∇sᵀ + F'·diag(2/a², 2/b²), ∇s = 2S, with F', F'' of
        :func:`potential_of_s`.  Indefinite across the ring around a singular point (a maximum
        sits at its centre), so SQP must project it (docs/solvers.md).
        """
        D = self._deltas(np.asarray(P, dtype=float))
        S = D * self._inv_ab2
        r2 = (D * S).sum(-1)
        _, F1, F2 = potential_of_s(r2, self.cfg, "smoothed", 2)
        gs = 2.0 * S
        H = (F2[..., None, None] * gs[..., :, None] * gs[..., None, :]).sum(-3)
        H += F1.sum(-1)[..., None, None] * np.diag(2.0 * self._inv_ab2)
        return H

    # ------------------------------------------------------------------ cost and gradient
    def cost(self, x0, xdot_d, U, kind: str | None = None) -> float:
        """J(U) of docs/problem.md (the k = 0 state term left out) on the given potential."""
        U = np.asarray(U, dtype=float)
        return self.cost_of_z(self.forward(self.free_response(x0), U), xdot_d, U, kind)

    def cost_of_z(self, Z, xdot_d, U, kind: str | None = None) -> float:
        """:meth:`cost` given the predicted states Z = :meth:`forward` (free response, U): the
        same operations, for a caller that has Z already (pmp's augmented Lagrangian, whose
        rate terms need it too)."""
        N = self.cfg.N
        ev = Z[N:] - xdot_d
        J = 0.5 * float((U * U * self._rdiag).sum()) + 0.5 * float((ev * ev * self._qv).sum())
        return J + float(self.potential(Z[:N], kind).sum())

    def cost_grad(self, x0, xdot_d, U, kind: str | None = None) -> tuple[float, np.ndarray]:
        """(J(U), ∂J/∂U) in condensed form."""
        return self.cost_grad_z(self.free_response(x0), xdot_d, U, kind)

    def cost_grad_z(
        self,
        Z0,
        xdot_d,
        U,
        kind: str | None = None,
        state_term: Callable[[np.ndarray], tuple[float, np.ndarray]] | None = None,
    ) -> tuple[float, np.ndarray]:
        """(J(U), ∂J/∂U) given the free response Z0 = :meth:`free_response` (x_0): the hot path.

        The PMP controller computes Z0 once per control step and calls this every iteration.

        ``state_term`` adds a further function ψ of the predicted states: called with
        Z = (P; V) of x_1..x_N (2N, 2), it returns (ψ, ∂ψ/∂Z), which is added to J and to the
        state gradient before the one costate pass Gᵀ·gz (:meth:`costate_sum`, eq. 16), so
        ∇(J + ψ) = U R + Gᵀ (∇_Z ℓ + ∂ψ/∂Z).  O(N) in time and memory (:meth:`forward`).
        The augmented Lagrangian of the steering-rate limit is such a term (docs/constraints.md).
        """
        N = self.cfg.N
        Z = self.forward(Z0, U)
        ev = Z[N:] - xdot_d
        Jp, gP = self.potential_grad(Z[:N], kind)
        gz = np.empty((2 * N, 2))
        gz[:N] = gP
        np.multiply(ev, self._qv, out=gz[N:])
        J = 0.5 * float((U * U * self._rdiag).sum()) + 0.5 * float((ev * gz[N:]).sum())
        if state_term is not None:
            psi, gpsi = state_term(Z)
            J += psi
            gz += gpsi
        grad = self.costate_sum(gz)
        grad += U * self._rdiag
        return J + float(Jp.sum()), grad

    def cost_z(self, Z0, xdot_d, U) -> float:
        """J(U) only, on the controller's potential, given Z0 = :meth:`free_response` (x_0).

        The cost-only evaluation of the step rules' line searches: :meth:`cost`'s terms with the
        free response computed once per control step and the potentials (eq. 13 or the smoothed
        form, :func:`potential_of_s`) evaluated on (N, 2M) arrays of normalised offsets, as in
        :meth:`grad_z`, instead of (N, 2M, 2) differences: equal to :meth:`cost` to rounding
        (tests/test_definitions.py).
        """
        cfg = self.cfg
        N = cfg.N
        U = np.asarray(U, dtype=float)
        Z = self.forward(Z0, U)
        dx = wrap_fast(Z[:N, 0:1] - self._Cphi) * (1.0 / cfg.a)
        dy = Z[:N, 1:2] * (1.0 / cfg.b) - self._Cth_b
        ev = Z[N:] - xdot_d
        J = 0.5 * float((U * U * self._rdiag).sum()) + 0.5 * float((ev * ev * self._qv).sum())
        return J + float(potential_of_s(dx * dx + dy * dy, cfg, cfg.potential).sum())

    def grad_z(self, Z0, xdot_d, U) -> np.ndarray:
        """∂J/∂U only (no cost), given Z0: the inner loop of the PMP controller.

        The same numbers as :meth:`cost_grad_z` for the controller's own potential up to
        rounding, with the arithmetic arranged on (N, 2M) arrays in normalised units to save
        numpy calls: c = 2F'(s) of :func:`potential_of_s` fused, ∇J = c·S (eq. 16-17, 24).  A
        fast path, checked against the source in tests/test_definitions.py.
        """
        cfg = self.cfg
        N = cfg.N
        Z = self.forward(Z0, U)
        # normalised offsets to every singular point: (N, 2M)
        dx = wrap_fast(Z[:N, 0:1] - self._Cphi) * (1.0 / cfg.a)
        dy = Z[:N, 1:2] * (1.0 / cfg.b) - self._Cth_b
        r2 = dx * dx + dy * dy
        if cfg.potential == "original":
            inv_r = 1.0 / np.sqrt(np.maximum(r2, R_FLOOR**2))
            w = np.maximum(inv_r - self._inv_r0, 0.0)
            c = (-2.0 * cfg.mu) * w * inv_r**3
        else:
            inv_rho = 1.0 / np.sqrt(r2 + cfg.eps**2)
            w = np.maximum(inv_rho - self._inv_r0, 0.0)
            wd = 1.0 / (w + cfg.delta)
            c = (-cfg.mu) * (w * w * (2.0 * w + 3.0 * cfg.delta)) * (wd * wd * inv_rho**3)
        gz = self._gz
        gz[:N, 0] = (c * dx).sum(1) * (1.0 / cfg.a)
        gz[:N, 1] = (c * dy).sum(1) * (1.0 / cfg.b)
        np.multiply(Z[N:] - xdot_d, self._qv, out=gz[N:])
        grad = self.costate_sum(gz)
        grad += U * self._rdiag
        return grad

    def gradient_costate(self, x0, xdot_d, U, kind: str | None = None) -> np.ndarray:
        """∂J/∂U by the PMP costate recursion, eq. (16), (17), (24); a loop over k (reference).

        λ_N = ∇ℓ(x_N),  λ_k = ∇ℓ(x_k) + Aᵀλ_{k+1},  ∂H/∂u_k = R u_k + Bᵀλ_{k+1}.
        """
        U = np.asarray(U, dtype=float)
        X = simulate(x0, U, self.cfg.dt)
        N = self.cfg.N
        _, gP = self.potential_grad(X[1:, :2], kind)
        grads_l = np.zeros((N + 1, 4))
        grads_l[1:, :2] = gP
        grads_l[1:, 2:] = (X[1:, 2:] - xdot_d) * self._qv
        lam = grads_l[N].copy()
        out = np.empty_like(U)
        for k in range(N - 1, -1, -1):
            out[k] = self.cfg.R @ U[k] + self.B.T @ lam
            lam = grads_l[k] + self.A.T @ lam
        return out

    def hessian_quadratic(self) -> np.ndarray:
        """Hessian of the quadratic (non-potential) part of J w.r.t. vec(U) (2N × 2N, dense).

        vec(U) orders the inputs axis-major: [u_φ,0 … u_φ,N-1, u_θ,0 … u_θ,N-1].  Each axis'
        block is q G_vᵀG_v + r I with (G_vᵀG_v)[i, j] = dt²(N − max(i, j)) (u_i and u_j both
        move the velocities of the N − max(i, j) later stages): written from that closed form,
        without G.  O(N²) memory: only the dense condensed SQP uses it.
        """
        N, dt = self.cfg.N, self.cfg.dt
        i = np.arange(N)
        GvTGv = dt * dt * (N - np.maximum(i[:, None], i[None, :]))
        H = np.zeros((2 * N, 2 * N))
        for ax, q in enumerate(self._qv):
            H[ax * N : (ax + 1) * N, ax * N : (ax + 1) * N] = q * GvTGv + self.cfg.r * np.eye(N)
        return H

    def config_dict(self) -> dict:
        """Every number of the problem, as `mpc-bench solve --json` prints it."""
        c = self.cfg
        return {
            "dt": c.dt,
            "N": c.N,
            "Q": c.Q.tolist(),
            "R": c.R.tolist(),
            "mu": c.mu,
            "r0": c.r0,
            "a": c.a,
            "b": c.b,
            "eps": c.eps,
            "delta": c.delta,
            "x_max": c.x_max,
            "potential": c.potential,
            "singular_points": self.C.tolist(),
        }
