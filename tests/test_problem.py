"""The benchmark problem: dynamics, desired velocity, cost, gradients (docs/problem.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import STATES, TARGETS
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from mpc_bench.errors import ConfigError
from mpc_bench.model.problem import (
    Problem,
    ProblemConfig,
    condensing_matrix,
    condensing_row_products,
    desired_velocity,
    set_point_error,
    simulate,
)
from mpc_bench.sim.settings import problem_config, resolve


@pytest.fixture(scope="module")
def problems(robot):
    C = robot.singular_points()
    return {k: Problem(ProblemConfig(potential=k), C) for k in ("smoothed", "original")}


def _fd_grad(pr, x0, xd, U, kind, h=1e-6):
    g = np.zeros_like(U)
    for idx in np.ndindex(U.shape):
        Up, Um = U.copy(), U.copy()
        Up[idx] += h
        Um[idx] -= h
        g[idx] = (pr.cost(x0, xd, Up, kind) - pr.cost(x0, xd, Um, kind)) / (2 * h)
    return g


def test_dynamics_matches_eq9():
    U = np.array([[1.0, -2.0], [0.5, 0.0]])
    X = simulate([0.1, 0.2, 0.3, 0.4], U, 0.02)
    # hand-computed: phi1 = 0.1 + 0.3*0.02 + 1*0.02^2/2
    assert X[1, 0] == pytest.approx(0.1 + 0.006 + 0.0002)
    assert X[1, 1] == pytest.approx(0.2 + 0.008 - 0.0004)
    assert X[1, 2] == pytest.approx(0.3 + 0.02)
    assert X[2, 3] == pytest.approx(0.4 - 0.04)


@pytest.mark.parametrize("i", range(len(STATES)))
def test_condensed_prediction_equals_recursion(problems, i):
    pr = problems["smoothed"]
    U = np.random.default_rng(i).normal(size=(pr.cfg.N, 2)) * 10
    np.testing.assert_allclose(
        pr.predict(STATES[i], U), simulate(STATES[i], U, pr.cfg.dt), atol=1e-13
    )


@pytest.mark.parametrize("N", [1, 2, 16, 40])
def test_predict_of_a_batch_is_predict_row_by_row_bit_for_bit(N):
    """The batched prediction the closed loop measures its plans with: the same numbers as one
    plan at a time, to the last bit, also for plans of wildly different scales."""
    pr = Problem(ProblemConfig(N=N, dt=0.03), [[0.3, 0.2], [1.0, -0.4]])
    rng = np.random.default_rng(N)
    R = 9
    x0s = rng.normal(size=(R, 4)) * np.array([3.0, 1.0, 5.0, 5.0])
    Us = rng.normal(size=(R, N, 2)) * (10.0 ** rng.uniform(-6, 6, size=(R, 1, 1)))
    X = pr.predict(x0s, Us)
    assert X.shape == (R, N + 1, 4)
    for r in range(R):
        assert np.array_equal(X[r], pr.predict(x0s[r], Us[r]))
    assert np.array_equal(pr.predict(x0s[:1], Us[:1])[0], pr.predict(x0s[0], Us[0]))


def _dense_G_by_columns(N, dt):
    """The condensing matrix as the Jacobian of eq. (9) step by step: column j is the response
    of x_1..x_N (positions; velocities) to a unit input u_j from x_0 = 0 (the system is linear)."""
    G = np.empty((2 * N, N))
    for j in range(N):
        U = np.zeros((N, 2))
        U[j] = 1.0
        X = simulate(np.zeros(4), U, dt)
        G[:N, j], G[N:, j] = X[1:, 0], X[1:, 2]
    return G


@pytest.mark.parametrize("N", [1, 2, 3, 7, 16, 40])
def test_recursions_equal_the_dense_condensing_products(N):
    """forward (prefix sums) and costate_sum (reversed sums) against the dense G, which is
    itself checked against the step-by-step dynamics; likewise the O(N) row products."""
    cfg = ProblemConfig(N=N, dt=0.03)
    pr = Problem(cfg, [[0.3, 0.2], [1.0, -0.4]])
    G = condensing_matrix(N, cfg.dt)
    np.testing.assert_allclose(G, _dense_G_by_columns(N, cfg.dt), rtol=1e-13, atol=1e-16)
    rng = np.random.default_rng(N)
    U, gz, Z0 = rng.normal(size=(N, 2)), rng.normal(size=(2 * N, 2)), rng.normal(size=(2 * N, 2))
    np.testing.assert_allclose(pr.forward(Z0, U), Z0 + G @ U, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(pr.costate_sum(gz), G.T @ gz, rtol=1e-12, atol=1e-15)
    Gp, Gv = G[:N], G[N:]
    for got, ref in zip(
        condensing_row_products(N, cfg.dt),
        ((Gp * Gp).sum(1), (Gp * Gv).sum(1), (Gv * Gv).sum(1)),
        strict=True,
    ):
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0.0)
    H = pr.hessian_quadratic()
    blk = lambda q: q * Gv.T @ Gv + cfg.r * np.eye(N)  # noqa: E731
    np.testing.assert_allclose(H[:N, :N], blk(cfg.q33), rtol=1e-13)
    np.testing.assert_allclose(H[N:, N:], blk(cfg.q44), rtol=1e-13)
    assert not H[:N, N:].any() and not H[N:, :N].any()


def test_problem_holds_no_quadratic_array():
    """At N = 20000 an N × N array would be 3.2 GB: every attribute of Problem is O(N)."""
    N = 20000
    pr = Problem(ProblemConfig(N=N), [[0.3, 0.2]])
    sizes = [v.size for v in vars(pr).values() if isinstance(v, np.ndarray)]
    assert sizes and max(sizes) <= 4 * N
    U = np.full((N, 2), 1e-3)
    X = pr.predict([0.0, 0.0, 0.1, 0.2], U)
    assert X[-1, 2] == pytest.approx(0.1 + N * pr.cfg.dt * 1e-3, rel=1e-12)


@pytest.mark.parametrize("kind", ["smoothed", "original"])
@pytest.mark.parametrize("i", range(len(STATES)))
def test_gradient_condensed_costate_and_fd_agree(problems, kind, i):
    pr = problems[kind]
    x0 = STATES[i]
    xd = desired_velocity(x0, TARGETS[i], pr.cfg)
    U = np.random.default_rng(10 + i).normal(size=(pr.cfg.N, 2)) * 5
    J, g = pr.cost_grad(x0, xd, U, kind)
    assert J == pytest.approx(pr.cost(x0, xd, U, kind), rel=1e-12)
    np.testing.assert_allclose(g, pr.gradient_costate(x0, xd, U, kind), rtol=1e-9, atol=1e-9)
    fd = _fd_grad(pr, x0, xd, U, kind)
    scale = max(1.0, np.abs(g).max())
    assert np.abs(g - fd).max() / scale < 1e-6
    # grad_z, CasADi and the potentials' algebra: tests/test_definitions.py


def test_potential_hessian_is_indefinite_in_the_ring(problems):
    """Indefinite somewhere in the ring around a singular point (docs/solvers.md); its values
    against the source and finite differences: tests/test_definitions.py."""
    pr = problems["smoothed"]
    ring = np.array(
        [
            [0.9039 + 0.3 * math.cos(a), math.pi / 4 + 0.09 * math.sin(a)]
            for a in np.linspace(0, 2 * math.pi, 16)
        ]
    )
    eig = np.linalg.eigvalsh(pr.potential_hessian(ring))
    assert (eig.min(axis=1) < 0).any()


def test_smoothed_equals_original_in_the_limit(robot):
    C = robot.singular_points()
    P = np.array([[0.6, 0.7], [1.1, 0.9], [-2.0, -0.8]])
    orig = Problem(ProblemConfig(potential="original"), C).potential(P, "original")
    lim = Problem(ProblemConfig(eps=1e-7, delta=1e-7), C).potential(P, "smoothed")
    np.testing.assert_allclose(lim, orig, rtol=1e-5)


def test_potentials_vanish_outside_r0(problems):
    pr = problems["smoothed"]
    P = np.array([[0.0, 0.0], [3.0, 0.0], [1.6, 0.0]])
    assert (pr.normalised_distance(P).min(axis=1) > pr.cfg.r0).all()
    assert (pr.potential(P, "smoothed") == 0).all()
    assert (pr.potential(P, "original") == 0).all()


def test_smoothed_finite_at_singular_point(problems, robot):
    pr = problems["smoothed"]
    C = robot.singular_points()
    J = pr.potential(C, "smoothed")
    assert np.isfinite(J).all() and (J > 0).all()
    _, g = pr.potential_grad(C, "smoothed")
    np.testing.assert_allclose(g, 0.0, atol=1e-9)  # a maximum at the centre


def test_desired_velocity_cases():
    cfg = ProblemConfig()
    # small error: x_eq = kp * e, toward the target
    v = desired_velocity([0.0, 0.0, 0, 0], (0.1, -0.05), cfg)
    np.testing.assert_allclose(v, [0.6, -0.3])
    # large error: saturated to x_max, same direction
    v = desired_velocity([0.0, 0.0, 0, 0], (1.0, 1.0), cfg)
    assert np.hypot(*v) == pytest.approx(cfg.x_max)
    assert v[0] == pytest.approx(v[1])
    # wrap: the short way round through +-pi
    v = desired_velocity([3.0, 0.0, 0, 0], (-3.0, 0.0), cfg)
    assert v[0] > 0
    # pure rotation target: no phi error
    v = desired_velocity([1.0, 0.0, 0, 0], (-2.0, math.pi / 2 - 0.01), cfg)
    assert v[0] == 0.0 and v[1] > 0


@hsettings(max_examples=50, deadline=None)
@given(
    phi=st.floats(-10, 10),
    theta=st.floats(-1.5, 1.5),
    pd=st.floats(-10, 10),
    td=st.floats(-1.5, 1.5),
)
def test_desired_velocity_bounded(phi, theta, pd, td):
    cfg = ProblemConfig()
    v = desired_velocity([phi, theta, 0, 0], (pd, td), cfg)
    assert np.hypot(*v) <= cfg.x_max * (1 + 1e-12)


def test_quadratic_hessian_matches_cost(problems):
    pr = problems["smoothed"]
    x0 = np.array([0.0, 0.0, 0.0, 0.0])  # far from potentials: the cost is quadratic
    xd = np.array([0.5, -0.2])
    U = np.random.default_rng(3).normal(size=(pr.cfg.N, 2)) * 0.01
    H = pr.hessian_quadratic()
    g0 = pr.cost_grad(x0, xd, np.zeros_like(U))[1]
    g1 = pr.cost_grad(x0, xd, U)[1]
    vec = lambda A: A.T.reshape(-1)  # noqa: E731 - axis-major vec(U)
    np.testing.assert_allclose(vec(g1) - vec(g0), H @ vec(U), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "change", [{"N": 0}, {"dt": 0.0}, {"r": -1.0}, {"mu": float("nan")}, {"potential": "x"}]
)
def test_bad_config_raises(change):
    with pytest.raises(ConfigError):
        ProblemConfig(**change)


def test_settings_build_problem_config():
    cfg = problem_config(resolve({"N": 8, "K": 0.1}))
    assert cfg.N == 8
    assert cfg.Q.shape == (4, 4) and cfg.Q[0, 0] == cfg.kp * cfg.q33


def _desired_velocity_arrays(x0, target, cfg):
    """eq. 18-22 on arrays, from set_point_error (the form desired_velocity had before its
    scalar fast path)."""
    e_phi, e_theta = (float(e) for e in set_point_error(x0[0], x0[1], target))
    x_eq = np.array([cfg.kp * e_phi, cfg.kp * e_theta])
    n = math.hypot(x_eq[0], x_eq[1])
    if n > cfg.x_max:
        x_eq *= cfg.x_max / n
    return x_eq


def test_desired_velocity_is_the_array_form_bit_for_bit():
    cfg = ProblemConfig()
    rng = np.random.default_rng(11)
    cases = [((math.pi, 0.0), (-math.pi, 0.0)), ((-math.pi, 0.2), (math.pi, 0.1)),
             ((0.0, 0.0), (3 * math.pi, 0.0)), ((1e17, 0.0), (0.0, 0.0)),
             ((np.nan, 0.0), (0.0, 0.0)), ((np.inf, 0.0), (0.0, 0.0)),
             ((0.1, 0.0), (0.3, np.nan))]  # fmt: skip
    cases += [((rng.uniform(-10, 10), rng.uniform(-1.6, 1.6)),
               (rng.uniform(-10, 10), rng.choice([rng.uniform(-1.6, 1.6), 1.54, -1.53])))
              for _ in range(2000)]  # fmt: skip
    for (phi, theta), target in cases:
        x0 = np.array([phi, theta, 0.0, 0.0])
        np.testing.assert_array_equal(
            desired_velocity(x0, target, cfg), _desired_velocity_arrays(x0, target, cfg)
        )
