"""``pmp`` step rules with ``backend=c`` equal the numpy rules (mpc_bench.codegen.pmp_rules).

The approach of tests/test_pmp_compiled.py: the same step from the same state and warm start
through both backends; the plan must equal numpy's to ``PLAN_RTOL`` = 1e-10 · max(1, ‖U‖∞),
except where the descent itself amplifies rounding.  There the bound is ``ROUNDING`` · A ·
max(1, ‖U‖∞) with A = Π_i max(1, ‖I − α_i∇²J(U_i)‖₂) over the numpy iterates U_i and the steps
α_i they were left with (U_{i+1} = U_i − α_i∇J(U_i); the first-order growth of a difference made
at the first iteration; nesterov's momentum step y = x⁺ + β(x⁺ − x) adds at most a factor
1 + 2β ≤ 3 per step).  The evaluation counts (gradient and cost-only) and the accepted steps
are equal where the rules take the same branches; a branch decided by comparing two costs
equal to rounding can go the other way under another CPU's BLAS kernels (armijo on fig5 under
OpenBLAS Sandybridge: 17 against 18 cost evaluations on one step), and is then accepted on
equal costs, as below.  The kernel evaluates J and ∇J by the hand-written core of the
fixed-step kernel (codegen/hand_core.py, O(N) recursions), not by CasADi's generated code any
more; the tolerances are the ones that code was held to, unchanged (measured margins in the
docstrings below).

A third case is new with the rules: near convergence the costs the rules compare (bb's and
every rule's best point, the adaptive parabola through three costs) differ by a few ulp of J,
so which of two points of equal cost (to rounding) is returned, or where the parabola puts its
minimiser, is decided by rounding.  Measured on the test states (the kernel on the hand core):
bb at state 0, third step, returns plans 4.3e-8 apart of equal cost J = 9454.018735459493;
adaptive's parabola lands up to 1.5e-7 apart (costs equal to 2e-16 relative).  (The
CasADi-generated kernel it replaced: bb's 9th instead of 10th iterate, J = 9454.018735459491
vs …493, plans 2.6e-7 apart.)  Such a step is accepted when the two plans' costs agree to
``FLOOR_RTOL`` (the smoothed J of both plans, evaluated by numpy): equally good plans.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import STATES, TARGETS, shadowed_closed_loop
from test_pmp_compiled import PLAN_RTOL, ROUNDING, hessian

from mpc_bench.codegen import compiler_status
from mpc_bench.controllers import build_controller
from mpc_bench.controllers.base import shift_plan
from mpc_bench.controllers.step_rules import ProblemOracle, descend
from mpc_bench.sim.settings import resolve

pytestmark = pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler")

#: relative agreement of the plans' costs on a step decided at the rounding floor of J.
#: Measured: at most 1e-13 under the CPU's own BLAS kernels (3.1e-15 on the replays below with
#: the kernel on the hand core); 2.9e-13 on one step of adaptive on trap under OpenBLAS
#: Prescott (whose SSE3 kernels sum numpy's J in another order)
FLOOR_RTOL = 1e-12
#: the same on a step whose branch (a count) went the other way at a comparison of two costs
#: equal to rounding: the two paths take other trial steps, each accepted by the rule, so
#: their plans agree less closely.  Measured: armijo, fig5, OpenBLAS Sandybridge, one step of
#: 800, 4.2e-12 relative (17 against 18 cost evaluations)
BRANCH_RTOL = 1e-9

RULES = ("bb", "gbb", "armijo", "adaptive", "nesterov")


def _pair(robot, rule, **overrides):
    s = resolve({"step": rule, **overrides})
    return (
        build_controller("pmp", {**s, "backend": "numpy"}, robot),
        build_controller("pmp", {**s, "backend": "c"}, robot),
    )


def amplification(ctrl, rule, x0, xd, warm) -> tuple[np.ndarray, float]:
    """(numpy plan, A of the module docstring) of one step of ``rule`` (a copy of the rule
    object as it was before the step) from ``warm``."""
    iterates: list[tuple[np.ndarray, np.ndarray]] = []

    def observe(_rule, it, _ev):
        if not iterates or iterates[-1][0] is not it.U:  # accepted steps only
            iterates.append((it.U, it.g))

    oracle = ProblemOracle(ctrl.problem, x0, xd)
    d = descend(rule, oracle, warm, ctrl.evaluations, observe)
    A = 1.0
    for (U, g), (U_next, _) in zip(iterates, iterates[1:], strict=False):
        gg = float(np.vdot(g, g))
        alpha = float(np.vdot(U - U_next, g)) / gg if gg > 0 else 0.0
        lam = np.linalg.eigvalsh(hessian(ctrl, x0, xd, U))
        factor = float(np.abs(1.0 - abs(alpha) * lam).max())
        A *= max(1.0, 3.0 * factor if rule.name == "nesterov" else factor)
    return d.U, A


def check_step(n, rule_before, x0, xd, warm, rn, rc) -> tuple[float, float]:
    """Assert the compiled step rc equals the numpy step rn (module docstring).

    Returns (relative difference, A): A = 1 where the plain bound holds, 0 on a step decided at
    the rounding floor of J."""
    assert rc.status == rn.status
    err = float(np.abs(rc.U - rn.U).max()) / max(1.0, float(np.abs(rn.U).max()))
    counts = (
        ("iterations", rc.iterations, rn.iterations),
        *((k, rc.info[k], rn.info[k]) for k in ("evaluations", "cost_evaluations")),
    )
    if any(a != b for _, a, b in counts):
        # a comparison of two costs equal to rounding (a line search's decrease test, the
        # stop at the floor) went the other way: numpy's J is summed by the BLAS kernels the
        # CPU picks, so on another kernel the branch can differ there.  Equally good plans.
        # The two paths then end at plans of costs as good as each other to BRANCH_RTOL
        J_n, J_c = n.smoothed_cost(x0, xd, rn.U), n.smoothed_cost(x0, xd, rc.U)
        assert abs(J_c - J_n) <= BRANCH_RTOL * max(1.0, abs(J_n)), (
            f"counts {counts} differ and costs {J_n!r} (numpy) vs {J_c!r} (c) differ by more "
            f"than {BRANCH_RTOL:g} relative"
        )
        return err, 0.0
    if err <= PLAN_RTOL:
        return err, 1.0
    U_again, A = amplification(n, rule_before, x0, xd, warm)
    np.testing.assert_array_equal(U_again, rn.U)  # the same numpy iterates
    if err > ROUNDING * A:
        J_n, J_c = n.smoothed_cost(x0, xd, rn.U), n.smoothed_cost(x0, xd, rc.U)
        assert abs(J_c - J_n) <= FLOOR_RTOL * max(1.0, abs(J_n)), (
            f"relative plan difference {err:.2e} > {ROUNDING:g} * A = {A:.2e} and costs "
            f"{J_n!r} (numpy) vs {J_c!r} (c) not equal to rounding"
        )
        return err, 0.0
    assert err <= ROUNDING * A, f"relative plan difference {err:.2e} > {ROUNDING:g} * A = {A:.2e}"
    return err, A


# ---------------------------------------------------------------------------- one step, unit
@pytest.mark.parametrize("rule", RULES)
def test_steps_equal_numpy(robot, rule):
    """Three consecutive steps (warm start by shift, rule state carried) from each test state."""
    n, c = _pair(robot, rule)
    for i in range(len(STATES)):
        n.reset(), c.reset()
        warm = np.zeros((16, 2))
        for _ in range(3):
            before = copy.deepcopy(n.rule)
            rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
            _, A = check_step(n, before, STATES[i], rn.xdot_d, warm, rn, rc)
            # the rule state that persists across steps comes back out of the kernel (equal
            # where the step was; adaptive's s moves with a parabola decided at the floor)
            for attr in ("alpha", "s"):
                if hasattr(n.rule, attr) and rule != "bb":
                    if A == 1.0:
                        assert getattr(c.rule, attr) == pytest.approx(getattr(n.rule, attr))
                    setattr(c.rule, attr, getattr(n.rule, attr))
            warm = shift_plan(rn.U)
            c._U = rn.U.copy()  # the same warm start for the next step, as in the replay


@pytest.mark.parametrize("rule", RULES)
def test_budget_and_original_potential_equal_numpy(robot, rule):
    n, c = _pair(robot, rule, evaluations=4, potential="original")
    for i in (1, 3):
        n.reset(), c.reset()
        before = copy.deepcopy(n.rule)
        rn, rc = n.step(STATES[i], TARGETS[i]), c.step(STATES[i], TARGETS[i])
        assert rn.info["evaluations"] <= 4
        check_step(n, before, STATES[i], rn.xdot_d, np.zeros((16, 2)), rn, rc)
        assert rc.cost == pytest.approx(rn.cost, rel=1e-9)


def test_fixed_honours_evaluations_in_c(robot):
    """fixed with an explicit budget makes `evaluations` steps in C, as in numpy."""
    n, c = _pair(robot, "fixed", evaluations=4)
    rn, rc = n.step(STATES[1], TARGETS[1]), c.step(STATES[1], TARGETS[1])
    assert rc.iterations == rn.iterations == 4
    assert rc.info == rn.info
    np.testing.assert_allclose(rc.U, rn.U, rtol=0, atol=PLAN_RTOL * max(1, np.abs(rn.U).max()))


def test_one_library_for_all_rules_and_k(robot):
    paths = {
        build_controller(
            "pmp", resolve({"step": r, "backend": "c", "K": K}), robot
        )._kernel.library.path
        for r in RULES
        for K in (0.065, 0.03)
    }
    assert len(paths) == 1


def test_one_library_for_every_horizon_and_potential(robot):
    """N and the potential are run-time inputs of the rules' kernel (the hand core's): N = 5,
    40, 300 on both potentials are one cached library, compiled at most once, and each step
    equals numpy's (N = 300 was beyond the CasADi-generated kernel's cap of 64)."""
    keys, compiled = set(), []
    for N in (5, 40, 300):
        for potential in ("smoothed", "original"):
            n, c = _pair(robot, "gbb", N=N, potential=potential)
            keys.add(c._kernel.library.key)
            compiled.append(c._kernel.library.compiled)
            before = copy.deepcopy(n.rule)
            rn, rc = n.step(STATES[1], TARGETS[1]), c.step(STATES[1], TARGETS[1])
            assert rc.U.shape == (N, 2)
            check_step(n, before, STATES[1], rn.xdot_d, np.zeros((N, 2)), rn, rc)
    assert len(keys) == 1 and not any(compiled[1:])


def test_reset_forgets_the_remembered_step(robot):
    _, c = _pair(robot, "armijo")
    r1 = c.step(STATES[2], TARGETS[2])
    c.step(STATES[2], TARGETS[2])
    c.reset()
    assert c.rule.alpha == c.K
    np.testing.assert_array_equal(c.step(STATES[2], TARGETS[2]).U, r1.U)


# ---------------------------------------------------------------------------- replay, slow
def replay(scenario: str, rule: str) -> dict:
    """Run numpy ``pmp`` with ``rule`` in closed loop; on every step run the kernel from the
    numpy controller's warm start and rule state just before that step, and compare."""
    result: dict = {"steps": 0, "plain_max": 0.0, "amplified": [], "floor": []}
    c = None

    def shadow(n, x0, target, xd, solve):
        nonlocal c
        if c is None:
            c = build_controller("pmp", {**n.settings, "backend": "c"}, n.robot)
        U_prev, before = n._U, copy.deepcopy(n.rule)
        c.rule, c._U = copy.deepcopy(n.rule), U_prev
        rn = solve(x0, target, xd)
        rc = c._solve(x0, None, xd)  # from the same ẋ_d
        err, A = check_step(n, before, x0, xd, shift_plan(U_prev), rn, rc)
        result["steps"] += 1
        if A == 1.0:
            result["plain_max"] = max(result["plain_max"], err)
        elif A == 0.0:
            result["floor"].append((result["steps"], err))
        else:
            result["amplified"].append((result["steps"], err, A))
        return rn

    shadowed_closed_loop(scenario, "pmp", {"step": rule}, shadow)
    assert result["steps"] > 0
    return result


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["fig5_singular_passes", "trap"])
@pytest.mark.parametrize("rule", RULES)
def test_replay_equals_numpy(scenario, rule):
    """Every recorded step of a numpy closed loop through the kernel: plans, counts, steps.

    Measured (kernel on the hand core, loaded 2-core machine): the evaluation counts, accepted
    steps and statuses are equal on every step of all ten replays.  armijo and nesterov (both
    scenarios) and gbb on trap: every plan within 1e-10 (at most 4.3e-13).  Steps decided at
    the rounding floor of J (plans up to 1.2e-7 apart, their costs equal to 3.1e-15
    relative): bb 207 of 800 (fig5) and 132 of 500 (trap), adaptive 616 of 800 (fig5) and 22
    of 500 (trap): a converged bb / adaptive descent compares costs that differ by ulps on
    many steps, so these are not rare, and each is checked for equal cost.  gbb on fig5: 4
    steps at the floor (plans 7.6e-10 apart); its stop at the rounding floor of J keeps it
    from comparing costs that differ by ulps.  No amplified step.  (The CasADi-generated
    kernel this one replaced measured alike: 197, 133 and 611 floor steps, one amplified.)
    """
    r = replay(scenario, rule)
    assert r["plain_max"] <= PLAN_RTOL
    # amplification by the descent (deep in a potential) must be rare
    assert len(r["amplified"]) <= 0.05 * r["steps"]
