"""``sqp`` / ``sqp-rti`` with ``backend=c`` (codegen.sqp_hand) against the numpy controllers,
and the hand-written kernel's pieces against CasADi's derivatives of the symbolic cost.

The compiled step solves the Newton system by Cholesky, exactly; the numpy reference here uses
``qp_backend=quadprog`` (a dense exact solve) so that QP accuracy does not enter, and the default
OSQP (ADMM, eps 1e-9) where the closed loops are compared.  Tolerances (measured in docstrings):

- ``sqp-rti`` plans: ``RTI_RTOL`` = 1e-12 relative to max(1, ‖U‖∞);
- converged ``sqp``: costs to ``COST_RTOL`` = 1e-12 relative; plans to the rounding floor of a
  converged point, ``FLOOR`` = 2·√(2·ROUNDING·max(1, |J|)/r): both runs stop where J no longer
  resolves a decrease, anywhere in the set {J ≤ J* + ROUNDING·|J|}, whose radius is
  √(2·ROUNDING·|J|/λ_min(H)) with λ_min(H) ≥ r.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import STATES, TARGETS

from mpc_bench.codegen import compiler_status
from mpc_bench.codegen.hand_core import PARAMS
from mpc_bench.controllers import build_controller
from mpc_bench.controllers.qp import qp_backend_available
from mpc_bench.controllers.sqp import ROUNDING
from mpc_bench.errors import ConfigError
from mpc_bench.jobs.cell import run_cell
from mpc_bench.model.problem import condensing_matrix
from mpc_bench.model.robot import load_undercarriage
from mpc_bench.sim.scenario import list_scenarios
from mpc_bench.sim.settings import resolve

pytestmark = [
    pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler"),
    pytest.mark.skipif(not qp_backend_available("quadprog")[0], reason="quadprog not installed"),
]

RTI_RTOL = 1e-12
COST_RTOL = 1e-12
EXACT = {"qp_backend": "quadprog"}


def floor(J: float, r: float) -> float:
    """Plan distance within which two converged sqp runs are alike (module docstring)."""
    return 2.0 * math.sqrt(2.0 * ROUNDING * max(1.0, abs(J)) / r)


def _pair(name, robot, **over):
    s = resolve({**EXACT, **over})
    return build_controller(name, s, robot), build_controller(name, {**s, "backend": "c"}, robot)


def _set_warm_plan(c, U) -> None:
    """Make ``U`` the plan the compiled controller shifts into its next warm start (its kernel's
    plan buffer, which a step leaves in place)."""
    c._kernel.U[:] = np.ravel(U)
    c._U = np.array(U)


def _rel(U_c, U_n) -> float:
    return float(np.abs(U_c - U_n).max()) / max(1.0, float(np.abs(U_n).max()))


def test_gauss_newton_is_not_compiled(robot):
    with pytest.raises(ConfigError, match="hessian=psd only"):
        build_controller("sqp", resolve({"backend": "c", "hessian": "gauss-newton"}), robot)


def test_sqp_and_rti_share_one_library(robot):
    a = build_controller("sqp", resolve({"backend": "c"}), robot)._kernel.library
    b = build_controller("sqp-rti", resolve({"backend": "c"}), robot)._kernel.library
    assert a.path == b.path


@pytest.mark.parametrize("i", range(len(STATES)))
def test_rti_steps_equal_numpy(robot, i):
    n, c = _pair("sqp-rti", robot)
    for _ in range(3):
        rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
        assert rn.status == rc.status == "ok"
        assert rc.info["halvings"] == rn.info["halvings"]
        assert _rel(rc.U, rn.U) <= RTI_RTOL
        assert rc.cost == pytest.approx(rn.cost, rel=COST_RTOL)
        assert rc.info["grad_inf"] == pytest.approx(rn.info["grad_inf"], rel=1e-10)
        _set_warm_plan(c, rn.U)  # the same warm start next step


@pytest.mark.parametrize("i", range(len(STATES)))
def test_converged_steps_equal_numpy(robot, i):
    n, c = _pair("sqp", robot)
    for _ in range(2):
        rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
        assert rn.status == rc.status == "ok"
        assert rc.cost == pytest.approx(rn.cost, rel=COST_RTOL)
        assert np.abs(rc.U - rn.U).max() <= floor(rn.cost, c.cfg.r)
        assert rc.cost == pytest.approx(c.eval_problem.cost(STATES[i], rc.xdot_d, rc.U), rel=1e-12)
        _set_warm_plan(c, rn.U)


def test_a_failed_newton_step_falls_back_to_the_warm_start(robot):
    _, c = _pair("sqp-rti", robot)
    c.step(STATES[1], TARGETS[1])
    warm = np.concatenate([c._U[1:], c._U[-1:]])
    # a negative input weight: the recursion's first 2×2 pivot, r + BᵀP_N B, is negative
    c._kernel.kernel.inputs[3][PARAMS.index("r")] = -1e6
    res = c.step(STATES[1], TARGETS[1])
    assert res.status == "failed" and "positive definite" in res.info["error"]
    np.testing.assert_array_equal(res.U, warm)
    np.testing.assert_array_equal(c._U, warm)


def _dense_hessian(c, h) -> np.ndarray:
    """The numpy controller's dense condensed H = H_quad + Σ_k G_p,kᵀ H_pot,k G_p,k
    (axis-major) for stage Hessians ``h`` (N, 3) rows (h00, h01, h11)."""
    N = c.cfg.N
    Gp = condensing_matrix(N, c.cfg.dt)[:N]
    H = c.eval_problem.hessian_quadratic()
    for (a, b), col in {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}.items():
        H[a * N : (a + 1) * N, b * N : (b + 1) * N] += Gp.T @ (h[:, col, None] * Gp)
    return H


def _dense_newton(c, h, g) -> np.ndarray:
    """−H⁻¹∇J by numpy's dense solve, as (N, 2) rows."""
    N = c.cfg.N
    return np.linalg.solve(_dense_hessian(c, h), -g.T.reshape(-1)).reshape(2, N).T


def _random_stage_hessians(rng, N) -> np.ndarray:
    """(N, 3) rows (h00, h01, h11) of random positive definite 2×2 matrices, their scales
    spread over 1 .. 1e8 (the potentials' Hessians near a singular point reach ~1e7)."""
    M = rng.normal(size=(N, 2, 2))
    S = M @ M.transpose(0, 2, 1) + 1e-3 * np.eye(2)
    S *= 10.0 ** rng.uniform(0.0, 8.0, (N, 1, 1))
    return np.stack([S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]], 1)


@pytest.mark.parametrize("N", [1, 2, 5, 40])
def test_riccati_step_equals_the_dense_solve(robot, N):
    """The kernel's Newton step (backward Riccati recursion and rollout, entry point
    sqp_hand_newton) against numpy's dense solve of the condensed system, random positive
    definite stage Hessians and gradients.  Measured: within 3.3e-12 of max |d| at N = 40
    (cond(H) 1.2e5), ≤ 2.3e-15 at N ≤ 16."""
    c = build_controller("sqp", resolve({"backend": "c", "N": N}), robot)
    rng = np.random.default_rng(N)
    for _ in range(3):
        h = _random_stage_hessians(rng, N)
        g = rng.normal(0.0, 100.0, (N, 2))
        D, ok = c._kernel.newton(h, g)
        ref = _dense_newton(c, h, g)
        assert ok
        np.testing.assert_allclose(D, ref, rtol=0, atol=1e-10 * scale_of(ref))


def test_riccati_pivots_fail_exactly_when_h_is_not_positive_definite(robot):
    """A negative definite stage Hessian at one stage: the condensed H stays positive definite
    up to a threshold c* of its scale (found from H's smallest eigenvalue), so the recursion
    must succeed (and match the dense solve) at c*/2 and report a failed pivot at 2c*."""
    N = 16
    c = build_controller("sqp", resolve({"backend": "c", "N": N}), robot)
    rng = np.random.default_rng(3)
    h = _random_stage_hessians(rng, N) * 1e-6
    g = rng.normal(0.0, 1.0, (N, 2))
    bump = np.zeros((N, 3))
    bump[N // 2] = (-1.0, 0.3, -1.0)  # eigenvalues −0.7 and −1.3

    def lam_min(scale):
        return float(np.linalg.eigvalsh(_dense_hessian(c, h + scale * bump))[0])

    lo, hi = 0.0, 1.0
    while lam_min(hi) > 0.0:
        hi *= 2.0
    for _ in range(60):  # bisect the scale at which H stops being positive definite
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lam_min(mid) > 0.0 else (lo, mid)
    D, ok = c._kernel.newton(h + 0.5 * lo * bump, g)
    assert ok
    ref = _dense_newton(c, h + 0.5 * lo * bump, g)
    np.testing.assert_allclose(D, ref, rtol=0, atol=1e-10 * scale_of(ref))
    assert not c._kernel.newton(h + 2.0 * hi * bump, g)[1]


@pytest.mark.parametrize("name", ["sqp-rti", "sqp"])
def test_solver_time_is_the_time_inside_the_kernel(robot, name):
    """The kernel times itself: a positive time inside the wall time of the step around it."""
    c = build_controller(name, resolve({"backend": "c"}), robot)
    for x0, target in zip(STATES, TARGETS, strict=True):
        res = c.step(x0, target)
        assert 0.0 < res.solver_time_s <= res.wall_time_s


def test_max_iter_is_reported(robot):
    n, c = _pair("sqp", robot, sqp_iterations=2)
    rn, rc = n.step(STATES[2], TARGETS[2]), c.step(STATES[2], TARGETS[2])
    assert rn.status == rc.status == "max_iter" and rn.iterations == rc.iterations == 2
    assert _rel(rc.U, rn.U) <= RTI_RTOL


def scale_of(a) -> float:
    return max(1.0, float(np.abs(a).max()))


def _casadi_pieces(cfg, C):
    """CasADi's J, ∇J (reverse-mode AD) and per-stage potential Hessians of the symbolic cost
    IPOPT minimises (casadi_nlp), as Functions of (x0, ẋ_d, U)."""
    import casadi as ca

    from mpc_bench.model.casadi_nlp import cost_expr, potential_expr, step_expr

    x0, xd, U = ca.SX.sym("x0", 4), ca.SX.sym("xd", 2), ca.SX.sym("U", cfg.N, 2)
    J = cost_expr(cfg, C, x0, xd, U, "smoothed")
    x, cols = x0, []
    for k in range(cfg.N):
        x = step_expr(cfg, x, U[k, :].T)
        phi, theta = ca.SX.sym("phi"), ca.SX.sym("theta")
        H = ca.hessian(potential_expr(cfg, C, phi, theta, "smoothed"), ca.vertcat(phi, theta))[0]
        stage = ca.Function("h", [phi, theta], [ca.vertcat(H[0, 0], H[0, 1], H[1, 1])])
        cols.append(stage(x[0], x[1]))
    return ca.Function("pieces", [x0, xd, U], [J, ca.gradient(J, U), ca.horzcat(*cols).T])


def test_hand_pieces_equal_casadi_derivatives_of_the_symbolic_cost(robot):
    """The hand kernel's J, condensed ∇J and closed-form stage Hessians (entry point
    sqp_hand_pieces) against CasADi's AD of the cost IPOPT minimises, at the test states and
    random plans (some stages inside the potentials, some skipped), and its PSD clip against
    psd_clip_2x2.  Measured: J within 5.1e-15 relative, ∇J within 2.4e-14 and the Hessians
    within 2.2e-14 of their largest entry."""
    from mpc_bench.controllers.sqp import psd_clip_2x2
    from mpc_bench.model.problem import desired_velocity

    c = build_controller("sqp", resolve({"backend": "c"}), robot)
    ref = _casadi_pieces(c.cfg, c.eval_problem.C)
    rng = np.random.default_rng(7)
    inside = 0
    for x0, target in zip(STATES, TARGETS, strict=True):
        xd = desired_velocity(x0, target, c.cfg)
        for scale in (0.0, 1.0, 4.0):
            U = rng.normal(0.0, scale, (c.cfg.N, 2))
            J, g, h, h_psd = c._kernel.pieces(x0, xd, U)
            J_r, g_r, h_r = (np.array(v) for v in ref(x0, xd, U))
            assert J == pytest.approx(float(J_r.item()), rel=1e-12)
            np.testing.assert_allclose(g, g_r, rtol=0, atol=1e-11 * scale_of(g_r))
            np.testing.assert_allclose(h, h_r, rtol=0, atol=1e-10 * scale_of(h_r))
            clipped = np.stack(psd_clip_2x2(h[:, 0], h[:, 1], h[:, 2]), 1)
            np.testing.assert_allclose(h_psd, clipped, rtol=1e-12, atol=1e-13 * scale_of(h))
            inside += int(np.count_nonzero(np.abs(h_r).sum(1)))
    assert inside > 0  # some stages were inside a potential's support


# ---------------------------------------------------------------------------- replay, slow
def _replay(name: str, scenario: str):
    """Numpy closed loop (exact QP), then every recorded step through the compiled kernel."""
    out = run_cell(scenario, name, EXACT, keep_plans=True)
    tr = out.trace
    c = build_controller(
        name, {**out.settings, "backend": "c"}, load_undercarriage(out.scenario.robot)
    )
    rows, xdot_d = [], np.empty_like(tr.xdot_d)
    for k in range(len(tr.t)):
        U_prev = tr.U[k - 1] if k else np.zeros_like(tr.U[0])
        U, J, status, it, _, _, xdot_d[k] = c._kernel(tr.x0[k], tr.target[k, 1:], U_prev)
        rows.append((U, J, status, it, tr.U[k], tr.cost[k], tr.status[k], tr.iterations[k]))
    # every step's: hypot, libm against Python, an ulp in the norm and two in the saturated ẋ_d
    np.testing.assert_array_max_ulp(xdot_d, tr.xdot_d, maxulp=2)
    return c, rows


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list_scenarios())
def test_rti_replay_every_step_of_the_shipped_scenarios(scenario):
    """Measured over the 6200 steps: plans ≤ 8.7e-14 relative (median 2e-16, p99 5.3e-15),
    costs ≤ 1.1e-12 relative (the largest where J is near 0: within the absolute 1e-12), the
    same status and line-search outcome on every step.  Against the
    default OSQP backend instead, the plans differ by up to 1.9e-8: OSQP's own accuracy."""
    _, rows = _replay("sqp-rti", scenario)
    for U, J, status, it, U_n, J_n, status_n, it_n in rows:
        assert (status, it) == (status_n, it_n)
        assert _rel(U, U_n) <= RTI_RTOL
        assert J == pytest.approx(J_n, rel=COST_RTOL)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list_scenarios())
def test_converged_replay_every_step_of_the_shipped_scenarios(scenario):
    """Measured over the 6200 steps: costs ≤ 3.7e-14 relative; plans ≤ 2.4e-7 relative (p99
    1.1e-8), at most 2.9 % of the rounding floor; none with another status.  The number of
    iterations is the stopping test's verdict at the rounding floor, which the CPU's BLAS
    kernels decide: 76 steps of 6200 ended after another number on an Intel Xeon, 52 of 1000
    of one scenario on an AMD EPYC, up to 3 apart.  So the test asserts what must hold on any
    machine, the same status and the same optimum, and not the iteration count."""
    c, rows = _replay("sqp", scenario)
    for U, J, status, _it, U_n, J_n, status_n, _it_n in rows:
        assert status == status_n == "ok"
        assert J == pytest.approx(J_n, rel=COST_RTOL)
        assert np.abs(U - U_n).max() <= floor(J_n, c.cfg.r)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sqp-rti", "sqp"])
@pytest.mark.parametrize("scenario", ["fig4_four_targets", "fig5_singular_passes"])
def test_closed_loops_agree(name, scenario):
    """Both backends in closed loop, numpy with its default OSQP.  Unlike fixed-K ``pmp`` these
    loops do not amplify rounding.  Measured: sqp-rti states within 1.3e-14, closed-loop cost
    within 6e-16 relative; sqp states within 3.9e-9, cost within 2.8e-10 (numpy with quadprog
    instead of OSQP differs from numpy by as much); reach times equal."""
    # the comparison reads the whole x0 arrays: keep the steps in memory
    a = run_cell(scenario, name, keep_steps=True)
    b = run_cell(scenario, name, {"backend": "c"}, keep_steps=True)
    x_tol, cost_rtol = (1e-10, 1e-12) if name == "sqp-rti" else (1e-6, 1e-8)
    assert set(b.trace.status) == {"ok"}
    assert np.abs(a.trace.x0 - b.trace.x0).max() <= x_tol
    cost_a, cost_b = a.metrics.closed_loop_cost, b.metrics.closed_loop_cost
    assert cost_b == pytest.approx(cost_a, rel=cost_rtol)
    for t_a, t_b in zip(a.metrics.reach_times_s, b.metrics.reach_times_s, strict=True):
        assert (t_a is None) == (t_b is None)
        assert t_a is None or abs(t_a - t_b) <= a.settings["dt"]
