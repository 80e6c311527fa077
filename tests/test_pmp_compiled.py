"""``pmp`` with ``backend=c``: the compiled step equals the numpy step.

The controller's fixed step is the hand-written kernel (mpc_bench.codegen.pmp_hand: ẋ_d, the
shift, the descent and the divergence test in one C call); the CasADi-generated step
(mpc_bench.codegen.pmp_step) is its cross-check, held to the same bounds against numpy.

Tolerances, and why (measured values in the test docstrings):

- a plan equals the numpy plan to ``PLAN_RTOL`` = 1e-10 · max(1, ‖U‖∞) on every step where the
  fixed-K iteration does not amplify rounding.  Deep inside a potential the Hessian of J has
  eigenvalues far outside (0, 2/K) (down to about -3e4), so the iteration map U ↦ U − K∇J(U)
  multiplies any rounding difference by up to ‖I − K∇²J‖₂ ≈ 2e3 per iteration: there no two
  float64 implementations agree (numpy's own costate recursion lands as far from numpy's hot path
  as the compiled step does).  The bound on such a step is ``ROUNDING`` · A · max(1, ‖U‖∞) with
  A = Π_i max(1, ‖I − K∇²J(U_i)‖₂) over the numpy iterates, the first-order growth of a
  rounding difference made at the first iteration;
- costs on the same input agree to ``COST_RTOL``.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest
from conftest import STATES, TARGETS, shadowed_closed_loop

from mpc_bench.codegen import build, compiler_status
from mpc_bench.codegen.pmp_hand import PMPHandKernel
from mpc_bench.codegen.pmp_step import PMPStepKernel
from mpc_bench.controllers import build_controller
from mpc_bench.controllers.base import shift_plan
from mpc_bench.errors import ConfigError, SolverNotFound
from mpc_bench.jobs.cell import run_cell
from mpc_bench.model.casadi_nlp import cost_expr, potential_expr
from mpc_bench.model.problem import POLE_BAND, Problem, condensing_matrix, desired_velocity
from mpc_bench.sim.scenario import list_scenarios
from mpc_bench.sim.settings import resolve

pytestmark = pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler")

PLAN_RTOL = 1e-10
#: relative rounding difference one iteration may introduce, before amplification (measured at
#: most 4e-17 · A on the shipped scenarios)
ROUNDING = 1e-15
COST_RTOL = 1e-12


def _set_warm_plan(ctrl, U) -> None:
    """Make ``U`` the plan the compiled controller shifts into its next warm start."""
    ctrl._hand.U[:] = np.ravel(U)


def _hand(ctrl) -> PMPHandKernel:
    """A hand kernel of its own for the controller's problem (not the controller's buffers)."""
    return PMPHandKernel(
        ctrl.cfg,
        ctrl.problem.C,
        K=ctrl.K,
        iterations=ctrl.evaluations,
        diverge_factor=ctrl.diverge_factor,
    )


def _pair(robot, **overrides):
    s = resolve(overrides)
    return (
        build_controller("pmp", {**s, "backend": "numpy"}, robot),
        build_controller("pmp", {**s, "backend": "c"}, robot),
    )


@functools.lru_cache(maxsize=4)
def _potential_hessian_function(cfg, C_bytes: bytes):
    """∇² Σ_i J_i(φ, θ) (2 × 2) on the controller's potential, by CasADi AD, mapped over the
    N stages: (N, 2) points in, the N Hessians side by side (2, 2N) out."""
    C = np.frombuffer(C_bytes).reshape(-1, 2)
    p = ca.SX.sym("p", 2)
    H = ca.hessian(potential_expr(cfg, C, p[0], p[1], cfg.potential), p)[0]
    return ca.Function("Hpot", [p], [H]).map(cfg.N)


@functools.lru_cache(maxsize=4)
def _hessian_parts(cfg) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """G_p and the constant diagonal blocks r I + q G_vᵀG_v (φ, θ) of ∇²J, for :func:`hessian`."""
    N = cfg.N
    G = condensing_matrix(N, cfg.dt)
    Gp, Gv = G[:N], G[N:]
    GvGv = Gv.T @ Gv
    return Gp, tuple(q * GvGv + cfg.r * np.eye(N) for q in (cfg.q33, cfg.q44))


def hessian(ctrl, x0, xd, U) -> np.ndarray:
    """∇²J w.r.t. vec(U) (column-major, 2N × 2N) on the controller's potential.

    J is quadratic in the inputs and velocities and U enters the positions linearly
    (P = p_0 + k dt v_0 + G_p U, V = v_0 + G_v U), so the Hessian is
    r I + q G_vᵀG_v per coordinate plus G_pᵀ diag(H_pot,k) G_p, where the 2 × 2 Hessians of the
    potentials at the predicted points come from CasADi's AD (one mapped call).  Equal to the
    AD Hessian of the whole J to rounding (test_hessian_is_the_ad_hessian_of_j) at a fraction
    of its cost: that SX function took 0.9 ms a call, on every iterate of every replayed step.
    """
    cfg, pr = ctrl.cfg, ctrl.problem
    N = cfg.N
    Gp, diagonal = _hessian_parts(cfg)
    P = pr.forward(pr.free_response(x0), np.asarray(U, dtype=float))[:N]
    Hpot = np.array(_potential_hessian_function(cfg, pr.C.tobytes())(P.T)).reshape(2, N, 2)
    H = np.empty((2 * N, 2 * N))
    for a in range(2):
        for b in range(2):
            block = Gp.T @ (Hpot[a, :, b][:, None] * Gp)
            if a == b:
                block += diagonal[a]
            H[a * N : (a + 1) * N, b * N : (b + 1) * N] = block
    return H


@functools.lru_cache(maxsize=4)
def _hessian_function(cfg, C_bytes: bytes):
    """∇²J w.r.t. vec(U) (column-major) on the controller's potential, by CasADi: the reference
    of :func:`hessian`."""
    C = np.frombuffer(C_bytes).reshape(-1, 2)
    x0, xd, u = ca.SX.sym("x0", 4), ca.SX.sym("xd", 2), ca.SX.sym("u", 2 * cfg.N)
    J = cost_expr(cfg, C, x0, xd, ca.reshape(u, cfg.N, 2), cfg.potential)
    return ca.Function("H", [x0, xd, u], [ca.hessian(J, u)[0]])


def _amplification(ctrl, x0, xd, warm):
    """(numpy plan, A = Π_i max(1, ‖I − K∇²J(U_i)‖₂)) along the numpy iterates from ``warm``."""
    pr, K = ctrl.problem, ctrl.K
    Z0 = pr.free_response(x0)
    U = warm - K * pr.cost_grad_z(Z0, xd, warm)[1]
    iterates = [warm, U.copy()]
    for _ in range(ctrl.iterations - 1):
        U -= K * pr.grad_z(Z0, xd, U)
        iterates.append(U.copy())
    A = 1.0
    for Ui in iterates[:-1]:
        lam = np.linalg.eigvalsh(hessian(ctrl, x0, xd, Ui))
        A *= max(1.0, float(np.abs(1.0 - K * lam).max()))
    return U, A


def check_plan(ctrl, x0, xd, warm, U_c, U_n) -> tuple[float, float]:
    """Assert the compiled plan U_c equals the numpy plan U_n (module docstring).

    Returns (relative difference, amplification A; 1 where the plain bound holds)."""
    err = float(np.abs(U_c - U_n).max()) / max(1.0, float(np.abs(U_n).max()))
    if err <= PLAN_RTOL:
        return err, 1.0
    U_again, A = _amplification(ctrl, x0, xd, warm)
    np.testing.assert_array_equal(U_again, U_n)  # the same numpy iterates
    assert err <= ROUNDING * A, f"relative plan difference {err:.2e} > {ROUNDING:g} * A = {A:.2e}"
    return err, A


# ---------------------------------------------------------------------------- settings, build
@pytest.mark.parametrize("potential", ["smoothed", "original"])
def test_hessian_is_the_ad_hessian_of_j(robot, potential):
    """The structured Hessian the amplification bound uses equals CasADi's AD Hessian of the
    whole J, from the test states (the first one's plans deep inside a potential) and plans."""
    ctrl = build_controller("pmp", resolve({"potential": potential}), robot)
    full = _hessian_function(ctrl.cfg, ctrl.problem.C.tobytes())
    rng = np.random.default_rng(7)
    for x0, target in zip(STATES, TARGETS, strict=False):
        xd = desired_velocity(x0, target, ctrl.cfg)
        U = rng.normal(scale=2.0, size=(ctrl.cfg.N, 2))
        want = np.array(full(x0, xd, U.ravel(order="F")))
        got = hessian(ctrl, x0, xd, U)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_backend_setting_is_validated():
    assert resolve()["backend"] == "numpy"
    with pytest.raises(ConfigError, match="backend"):
        resolve({"backend": "fortran"})


def test_build_is_cached_and_timed(robot, monkeypatch):
    build_controller("pmp", resolve({"backend": "c"}), robot)  # compiled here or earlier
    compiles = []
    monkeypatch.setattr(build, "_compile", lambda *a, **k: compiles.append(a))
    c = build_controller("pmp", resolve({"backend": "c"}), robot)
    assert compiles == [] and not c._kernel.library.compiled
    assert c.build_time_s > 0


def test_k_is_an_input_not_a_new_library(robot):
    a = build_controller("pmp", resolve({"backend": "c"}), robot)
    b = build_controller("pmp", resolve({"backend": "c", "K": 0.03}), robot)
    assert a._kernel.library.path == b._kernel.library.path


@pytest.mark.usefixtures("no_compiler")
def test_without_compiler_the_c_backend_is_not_found(robot):
    with pytest.raises(SolverNotFound, match="apt-get install gcc") as exc:
        build_controller("pmp", resolve({"backend": "c"}), robot)
    assert "\n" not in str(exc.value)
    build_controller("pmp", resolve(), robot)  # numpy needs no compiler


@pytest.fixture()
def no_compiler(monkeypatch):
    from mpc_bench.codegen import toolchain

    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    toolchain._probe.cache_clear()
    yield
    toolchain._probe.cache_clear()


# ---------------------------------------------------------------------------- equality, unit
@pytest.mark.parametrize("i", range(len(STATES)))
def test_steps_equal_numpy(robot, i):
    """Three consecutive steps (warm start by shift) from each test state, plan and cost."""
    n, c = _pair(robot)
    warm = np.zeros((16, 2))
    for _ in range(3):
        rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
        assert rn.status == rc.status == "ok"
        assert rc.iterations == rn.iterations == 10 and rc.info == rn.info  # evaluation counts
        np.testing.assert_allclose(rc.xdot_d, rn.xdot_d, rtol=1e-15, atol=0)
        np.testing.assert_array_equal(rc.u, rc.U[0])
        _, A = check_plan(n, STATES[i], rn.xdot_d, warm, rc.U, rn.U)
        assert rc.cost == pytest.approx(c.eval_problem.cost(STATES[i], rc.xdot_d, rc.U), rel=1e-12)
        if A == 1.0:  # plans equal to 1e-10: so are the predictions and the costs
            scale = max(1.0, float(np.abs(rn.U).max()))
            np.testing.assert_allclose(rc.X, rn.X, rtol=0, atol=PLAN_RTOL * scale)
            assert rc.cost == pytest.approx(rn.cost, rel=1e-9)
        warm = shift_plan(rn.U)
        _set_warm_plan(c, rn.U)  # the same warm start for the next step, as in the replay


@pytest.mark.parametrize("overrides", [{"iterations": 3, "potential": "original"}, {"K": 0.02}])
def test_other_settings_equal_numpy(robot, overrides):
    n, c = _pair(robot, **overrides)
    for i in (1, 3):
        n.reset(), c.reset()
        rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
        assert rc.iterations == rn.iterations == overrides.get("iterations", 10)
        check_plan(n, STATES[i], rn.xdot_d, np.zeros((16, 2)), rc.U, rn.U)
        assert rc.cost == pytest.approx(rn.cost, rel=1e-9)


def test_hand_desired_velocity_equals_numpy(robot):
    """ẋ_d of eq. 18-22 in C: the wrap (across ±π too), the pole band, the saturation."""
    c = build_controller("pmp", resolve({"backend": "c"}), robot)
    hand = _hand(c)
    rng = np.random.default_rng(7)
    pole = 0.5 * math.pi - POLE_BAND
    cases = [((3.1, 0.2, 0, 0), (-3.1, 0.1)), ((-3.1, 0.2, 0, 0), (3.1, 0.3)),
             ((0.0, 0.0, 0, 0), (math.pi, 0.0)), ((0.0, 0.0, 0, 0), (-math.pi, 0.0)),
             ((1.0, 1.0, 0, 0), (2.0, pole)), ((1.0, 1.0, 0, 0), (2.0, np.nextafter(pole, 2))),
             ((0.1, 0.0, 0, 0), (0.2, 0.05))]  # fmt: skip
    for _ in range(300):
        x = (rng.uniform(-4, 4), rng.uniform(-1.6, 1.6), 0.0, 0.0)
        cases.append((x, (rng.uniform(-4, 4), rng.choice([rng.uniform(-1.6, 1.6), 1.55]))))
    for x0, target in cases:
        xd_n = desired_velocity(np.array(x0), target, c.cfg)
        xd_h = hand(np.array(x0, dtype=float), target, np.zeros((16, 2)))[1]
        np.testing.assert_array_max_ulp(xd_h, xd_n, maxulp=1)  # hypot: libm against Python's


@pytest.mark.parametrize("i", range(len(STATES)))
def test_hand_kernel_and_generated_kernel_agree_with_numpy(robot, i):
    """The cross-check: both compiled fixed steps, from one warm start, against numpy."""
    n, c = _pair(robot)
    generated = PMPStepKernel(c.cfg, c.problem.C, c.evaluations)
    U_prev = np.random.default_rng(i).normal(size=(16, 2))
    xd = desired_velocity(STATES[i], TARGETS[i], c.cfg)
    U_h, _, Jw_h, Jf_h, diverged = _hand(c)(STATES[i], TARGETS[i], U_prev)
    U_g, warm, Jw_g, Jf_g = generated(STATES[i], xd, U_prev, c.K)
    n._U = U_prev
    U_n, warm_n, Jw_n = n._descend(STATES[i], xd)[:3]
    np.testing.assert_array_equal(warm, warm_n)
    assert not diverged
    for U, Jw, Jf in ((U_h, Jw_h, Jf_h), (U_g, Jw_g, Jf_g)):
        check_plan(n, STATES[i], xd, warm_n, U, U_n)
        assert Jw == pytest.approx(Jw_n, rel=COST_RTOL)
        assert Jf == pytest.approx(n.smoothed_cost(STATES[i], xd, U), rel=COST_RTOL)


def test_non_finite_state_diverges_like_numpy(robot):
    n, c = _pair(robot)
    _set_warm_plan(c, n.step(STATES[1], TARGETS[1]).U)
    x0 = np.array([np.nan, 0.2, 0.0, 0.0])
    rn, rc = n.step(x0, TARGETS[1]), c.step(x0, TARGETS[1])
    assert rn.status == rc.status == "diverged"
    np.testing.assert_array_equal(rc.U, rn.U)  # both: the shifted previous plan
    np.testing.assert_array_equal(rc.u, rn.u)


def test_original_potential_at_a_singular_point_is_floored_like_numpy(robot):
    """R_FLOOR: a predicted state on a singular point keeps the original potential finite."""
    n, c = _pair(robot, potential="original", iterations=3)
    C = n.problem.C
    x0 = np.array([C[1, 0], C[1, 1], 0.0, 0.0])
    rn, rc = n.step(x0, (C[1, 0], C[1, 1])), c.step(x0, (C[1, 0], C[1, 1]))
    assert rn.status == rc.status
    check_plan(n, x0, rn.xdot_d, np.zeros((16, 2)), rc.U, rn.U)


def test_divergence_falls_back_like_numpy(robot):
    n, c = _pair(robot, K=50.0)
    rn, rc = n.step(STATES[2], TARGETS[2]), c.step(STATES[2], TARGETS[2])
    assert rn.status == rc.status == "diverged"
    np.testing.assert_array_equal(rc.U, np.zeros((16, 2)))  # the shifted warm start
    assert np.isfinite(rc.u).all()


def test_solver_time_is_the_time_inside_the_kernel(robot):
    """The kernel times itself: a positive time inside the wall time of the step around it,
    and the record made after the clocks stop still holds the step's plan and u_0."""
    c = build_controller("pmp", resolve({"backend": "c"}), robot)
    for x0, target in zip(STATES, TARGETS, strict=True):
        res = c.step(x0, target)
        assert 0.0 < res.solver_time_s <= res.wall_time_s
        np.testing.assert_array_equal(res.u, res.U[0])
        np.testing.assert_array_equal(res.U, c._hand.U_rows)


def test_reset_forgets_the_warm_start(robot):
    _, c = _pair(robot)
    r1 = c.step(STATES[1], TARGETS[1])
    c.step(STATES[1], TARGETS[1])
    c.reset()
    np.testing.assert_array_equal(c.step(STATES[1], TARGETS[1]).U, r1.U)


# ---------------------------------------------------------------------------- replay, slow
def replay(scenario: str) -> dict:
    """Run numpy ``pmp`` in closed loop on ``scenario``; on every step run the hand kernel
    (from the step's state and set point: ẋ_d too is its own) and the CasADi-generated step
    (from numpy's ẋ_d), both from the numpy controller's warm start just before that step."""
    worst = {
        "scenario": scenario,
        "steps": 0,
        "plain_max": 0.0,
        "amplified": [],
        "errs": [],
        "generated_plain_max": 0.0,
    }
    kernels: list = []  # (hand, generated), built with the controller's problem
    numpy_step: list = []  # what numpy's _descend returned on this step

    def shadow(n, x0, target, xd, solve):
        if not kernels:
            kernels.extend((_hand(n), PMPStepKernel(n.cfg, n.problem.C, n.evaluations)))
            own_descend = n._descend

            def descend(x0_, xd_):
                numpy_step.append(own_descend(x0_, xd_))
                return numpy_step[-1]

            n._descend = descend
        hand, generated = kernels
        k = worst["steps"]
        worst["steps"] += 1
        U_prev = n._U
        result = solve(x0, target, xd)
        U_n, warm_n, Jw_n = numpy_step.pop()[:3]
        assert result.status in ("ok", "diverged")
        U_h, xd_h, Jw_h, Jf_h, diverged = hand(x0, target, U_prev)
        U_g, warm_g, Jw_g, Jf_g = generated(x0, xd, U_prev, n.K)
        np.testing.assert_allclose(xd_h, xd, rtol=1e-15, atol=0)
        np.testing.assert_array_equal(warm_g, warm_n)
        for Jw, Jf, U_c in ((Jw_h, Jf_h, U_h if not diverged else None), (Jw_g, Jf_g, U_g)):
            assert Jw == pytest.approx(Jw_n, rel=COST_RTOL)
            if U_c is not None:
                assert Jf == pytest.approx(n.smoothed_cost(x0, xd, U_c), rel=COST_RTOL)
        err_g, A_g = check_plan(n, x0, xd, warm_n, U_g, U_n)
        if A_g == 1.0:
            worst["generated_plain_max"] = max(worst["generated_plain_max"], err_g)
        if diverged != (result.status == "diverged"):
            # rounding decided the divergence test: only where the iteration amplifies it
            A = _amplification(n, x0, xd, warm_n)[1]
            assert A > 1.0
            worst["amplified"].append((k, math.nan, A))
        elif diverged:  # the kernel returns the warm start: the same fallback as numpy's
            np.testing.assert_array_equal(U_h, warm_n)
        else:
            err, A = check_plan(n, x0, xd, warm_n, U_h, U_n)
            worst["errs"].append(err)
            if A == 1.0:
                worst["plain_max"] = max(worst["plain_max"], err)
            else:
                worst["amplified"].append((k, err, A))
        return result

    shadowed_closed_loop(scenario, "pmp", {}, shadow)
    assert worst["steps"] > 0
    return worst


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list_scenarios())
def test_replay_every_step_of_the_shipped_scenarios(scenario):
    """Every recorded step (x0, ẋ_d, warm start) of a numpy closed loop, through the kernel.

    Measured (7 shipped scenarios, 4200 steps): on 4191 steps the plans agree to ≤ 8.7e-11
    relative (median 1.7e-16, 99th percentile 7.6e-13); the other 9 steps (8 in trap, 1 in
    joystick_random) all lie inside potentials where the iteration amplifies rounding by
    A = 5e7 … 1e14; there the worst relative difference is 1.7e-6 (trap, step 8) and
    err / A never exceeds 4e-17.
    """
    r = replay(scenario)
    assert r["plain_max"] <= PLAN_RTOL
    assert r["generated_plain_max"] <= PLAN_RTOL
    # amplified steps must be rare, not a systematic disagreement
    assert len(r["amplified"]) <= 0.05 * r["steps"]


# ---------------------------------------------------------------------------- closed loop, slow
def _departure(a, b, tau: float) -> int:
    """First step at which the two runs' MPC states x0 differ by more than ``tau``."""
    d = np.abs(a.trace.x0 - b.trace.x0).max(1)
    return int(np.argmax(d > tau)) if (d > tau).any() else len(d)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["fig4_four_targets", "fig5_singular_passes"])
def test_closed_loop_agrees_as_long_as_numpy_agrees_with_itself(scenario, monkeypatch):
    """Closed loops of both backends stay together as long as numpy's own rounding allows.

    These closed loops amplify rounding: at one step inside a potential (fig4 t = 5.2 s, fig5
    t = 2.1 s) the fixed-K iteration turns a 1e-12 difference into 1e-6, and the runs part.
    numpy with a mathematically identical gradient of other rounding (cost_grad_z instead of
    grad_z) parts from numpy at the very same steps as the compiled backend does, for every
    threshold from 1e-12 to 1e-3 (measured; with the robot's wheel kinematics on fig4 the
    1e-9 crossing of the compiled run came at step 132 against the variant's 259, both within
    the same amplifying stretch 129-261).  So the test asserts: the compiled run departs
    from numpy by more than 1e-12 and by more than 1e-6 no earlier than that variant does (margin
    2 control periods), the set points reached before are reached at the same time (1 control
    period), and no run goes non-finite.  After the departure the runs are different closed
    loops, and any of them may hit a diverged step there (measured with the robot's wheel
    kinematics: the compiled runs of fig4 and fig5 each have one diverged step after parting,
    fig4 closed-loop cost numpy / c = 154998 / 406976): what is asserted is only what
    rounding cannot change.
    """
    a = run_cell(scenario, "pmp", keep_steps=True)
    c = run_cell(scenario, "pmp", {"backend": "c"}, keep_steps=True)
    with monkeypatch.context() as m:
        m.setattr(Problem, "grad_z", lambda self, Z0, xd, U: self.cost_grad_z(Z0, xd, U)[1])
        v = run_cell(scenario, "pmp", keep_steps=True)
    for run in (a, c, v):
        assert run.metrics.finite and set(run.trace.status) <= {"ok", "diverged"}
    k_c = _departure(a, c, 1e-6)
    assert set(c.trace.status[:k_c]) == {"ok"}  # clean for as long as the runs agree
    for tau in (1e-12, 1e-6):
        assert _departure(a, c, tau) >= _departure(a, v, tau) - 2
    dt = a.settings["dt"]
    k = min(_departure(a, c, 1e-6), _departure(a, v, 1e-6))
    done = int(a.trace.setpoint_index[min(k, len(a.trace.t) - 1)])
    assert done >= 1  # something to compare
    for t_a, t_c in zip(
        a.metrics.reach_times_s[:done], c.metrics.reach_times_s[:done], strict=True
    ):
        assert t_a is not None and t_c is not None and abs(t_a - t_c) <= dt


@pytest.mark.slow
def test_native_and_portable_builds_round_alike(robot, monkeypatch):
    """-march=native with -ffp-contract=off changes instructions, not results: bitwise equal."""
    from mpc_bench.codegen import toolchain

    if toolchain.NATIVE_FLAGS[0] not in toolchain.require_compiler().flags:
        pytest.skip("the compiler does not tune for this CPU")
    ctrl = build_controller("pmp", resolve({"backend": "c"}), robot)
    native = ctrl._hand
    toolchain._probe.cache_clear()
    monkeypatch.setattr(toolchain, "NATIVE_FLAGS", ())
    try:
        portable = _hand(ctrl)
    finally:
        toolchain._probe.cache_clear()
    assert portable.library.key != native.library.key
    rng = np.random.default_rng(3)
    for _ in range(500):
        x0 = np.r_[rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.normal(size=2)]
        target, U = (rng.uniform(-3.5, 3.5), rng.uniform(-1.6, 1.6)), 3 * rng.normal(size=(16, 2))
        a, b = native(x0, target, U), portable(x0, target, U)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2:] == b[2:]


def test_one_library_serves_every_horizon(robot):
    """N is a run-time input: the hand kernels for N = 5, 40, 300 are one cached library (one
    source) and each step equals numpy's (K small enough to contract at N = 300)."""
    keys, compiled = set(), []
    for N in (5, 40, 300):
        n, c = _pair(robot, N=N, K=1e-4)
        keys.add(_hand(c).library.key)
        compiled.append(_hand(c).library.compiled)
        rn, rc = n.step(STATES[1], TARGETS[1]), c.step(STATES[1], TARGETS[1])
        assert rc.status == rn.status == "ok" and rc.U.shape == (N, 2)
        scale = max(1.0, float(np.abs(rn.U).max()))
        np.testing.assert_allclose(rc.U, rn.U, rtol=0, atol=PLAN_RTOL * scale)
        assert rc.cost == pytest.approx(rn.cost, rel=1e-9)
    assert len(keys) == 1 and not any(compiled[1:])
    sqp_keys = {
        build_controller("sqp-rti", resolve({"N": N, "backend": "c"}), robot)._kernel.library.key
        for N in (5, 40)
    }
    assert len(sqp_keys) == 1
