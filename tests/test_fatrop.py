"""The compiled-tier exact references: ``fatrop``, ``ipopt-jit`` and ``fatrop-jit``.

Both minimise the cost ``ipopt`` minimises (the same multiple-shooting terms,
:func:`mpc_bench.model.casadi_nlp.multiple_shooting_terms`); here they must reach the same optimum
as ``ipopt`` and the reference J* on cold solves, stay silent, map their statuses, fall back
like ``ipopt``, and the ``-jit`` variants must give their uncompiled counterparts' plans (to
1e-10), load a second build's library from the compiled kernels' cache, and be unavailable, with
a hint, without a C compiler.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from mpc_bench.codegen import build, compiler_status, require_compiler, toolchain
from mpc_bench.codegen import nlpsol as nlpsol_mod
from mpc_bench.codegen.build import generate_source
from mpc_bench.controllers import availability, build_controller, get_controller
from mpc_bench.controllers.fatrop_ import FatropController, FatropJitController
from mpc_bench.controllers.ipopt_ import IpoptController, IpoptJitController
from mpc_bench.errors import SolverError, SolverNotFound
from mpc_bench.model import casadi_nlp as casadi_model
from mpc_bench.model.casadi_nlp import map_fatrop_status, stage_ordered_nlp
from mpc_bench.model.problem import Problem
from mpc_bench.model.reference import ReferenceSolver, gap
from mpc_bench.model.robot import cob3
from mpc_bench.sim.scenario import load_scenario
from mpc_bench.sim.settings import problem_config, resolve

ROBOT = cob3()
C = ROBOT.singular_points()
SETTINGS = resolve({"tol": "high"})
CFG = problem_config(SETTINGS)
PROBLEM = Problem(CFG, C)


def _cases(n: int, seed: int = 1):
    """States next to singular points with set points across them (several iterations), and
    two far from every potential (one Newton step)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        i = rng.integers(len(C))
        x0 = np.r_[C[i] + rng.normal(0, [0.3, 0.1]), rng.normal(0, 1.5, 2)]
        out.append((x0, C[i] + rng.normal(0, [0.8, 0.3])))
    out.append((np.array([0.2, 0.1, 0.0, 0.0]), (1.0, 0.3)))
    out.append((np.array([-2.0, -0.4, 1.0, -0.5]), (2.5, 0.6)))
    return out


@pytest.fixture(scope="module")
def reference():
    return ReferenceSolver(CFG, C)


@pytest.fixture(scope="module")
def ipopt():
    return IpoptController(SETTINGS, ROBOT)


@pytest.fixture(scope="module")
def jit():
    return build_controller("ipopt-jit", SETTINGS, ROBOT)


def _agree_cold(ctrl, ipopt, reference, cases):
    for x0, target in cases:
        ctrl.reset()
        ipopt.reset()
        reference.reset()
        a, b = ctrl.step(x0, target), ipopt.step(x0, target)
        assert a.status == b.status == "ok", a.info
        ref = reference.solve(x0, a.xdot_d, [a.U, b.U])
        assert ref.status == "ok"
        assert abs(gap(b.cost, ref.J_star)[1]) < 1e-8  # ipopt is at the reference here...
        assert abs(gap(a.cost, ref.J_star)[1]) < 1e-8  # ...and so is the new solver
        assert a.cost == pytest.approx(b.cost, rel=1e-8)
        np.testing.assert_allclose(a.U, b.U, atol=1e-5)


def _same_optimum(ctrl, other, cases):
    """Cold steps of ``ctrl`` and ``other`` on ``cases`` reach the same optimum; the pairs of
    step results."""
    out = []
    for x0, target in cases:
        ctrl.reset()
        other.reset()
        a, b = ctrl.step(x0, target), other.step(x0, target)
        assert a.status == b.status == "ok"
        assert a.cost == pytest.approx(b.cost, rel=1e-8)
        np.testing.assert_allclose(a.U, b.U, atol=1e-6)
        out.append((a, b))
    return out


# ----------------------------------------------------------------------------- fatrop
def test_registry_builds_fatrop():
    assert get_controller("fatrop") is FatropController
    c = build_controller("fatrop", SETTINGS, ROBOT)
    assert c.name == "fatrop" and c.tol == 1e-9 and c.build_time_s > 0
    assert c.scopes == ("nlp", "limits") and "nlp" in IpoptController.scopes


def test_fatrop_agrees_with_ipopt_and_reference(ipopt, reference):
    _agree_cold(FatropController(SETTINGS, ROBOT), ipopt, reference, _cases(6))


def test_stage_ordered_layout_and_structure():
    """w = (u_0, x_1, …): pack/unpack invert each other, g is the defects in stage order, and
    fatrop's structure detection finds N stages of 4 states and 2 inputs."""
    c = FatropController(SETTINGS, ROBOT)
    rng = np.random.default_rng(0)
    U, X = rng.normal(size=(CFG.N, 2)), rng.normal(size=(CFG.N, 4))
    w = c.nlp.pack(U, X)
    np.testing.assert_array_equal(w[:6], np.r_[U[0], X[0]])
    U2, X2 = c.nlp.unpack(w)
    np.testing.assert_array_equal(U2, U)
    np.testing.assert_array_equal(X2, X)
    prob = stage_ordered_nlp(CFG, C)
    x0, xd = rng.normal(size=4), rng.normal(size=2)
    import casadi as ca

    f = ca.Function("fg", [prob.x, prob.p], [prob.f, prob.g])
    Jv, gv = f(c.nlp.pack(U, PROBLEM.predict(x0, U)[1:]), np.r_[x0, xd])
    assert float(Jv) == pytest.approx(PROBLEM.cost(x0, xd, U), rel=1e-13)
    assert np.abs(np.asarray(gv)).max() < 1e-12  # predicted states: no defect
    c.step(*_cases(1)[0])
    st = c._call.stats()
    assert st["N"] == CFG.N and st["nx"][1:] == [4] * CFG.N and st["nu"][1:-1] == [2] * (CFG.N - 1)


def test_nlp_problem_merges_subexpressions_without_changing_a_number():
    """casadi_model.nlp_problem: the cse'd f, its gradient and its Hessian evaluate fewer SX
    instructions than the cost as built; f is the same bit for bit (the same operations), its
    derivatives the same to rounding (reverse mode sums a merged node's adjoints in another
    order: measured 1 ulp here)."""
    import casadi as ca

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    a = ca.sin(x[0] * p) + x[1]
    f_raw = ca.sin(x[0] * p) * ca.sin(x[0] * p) + a * a  # sin(x0 p) built three times
    prob = casadi_model.nlp_problem(x, p, f_raw, x[0] - x[1])
    rng = np.random.default_rng(3)
    for f_expr, name in ((f_raw, "raw"), (prob["f"], "cse")):
        H = ca.hessian(f_expr, x)[0]
        fn = ca.Function(name, [x, p], [f_expr, ca.gradient(f_expr, x), H])
        if name == "raw":
            raw, n_raw = fn, fn.n_instructions()
        else:
            assert fn.n_instructions() < n_raw
            for _ in range(20):
                xv, pv = rng.normal(size=2), rng.normal()
                (f_a, *d_a), (f_b, *d_b) = raw(xv, pv), fn(xv, pv)
                assert float(f_b) == float(f_a)
                for a_, b_ in zip(d_a, d_b, strict=True):
                    np.testing.assert_allclose(
                        np.asarray(b_), np.asarray(a_), rtol=1e-14, atol=1e-15
                    )


def test_fatrop_warm_start_by_shift():
    warm, cold = FatropController(SETTINGS, ROBOT), FatropController(SETTINGS, ROBOT)
    n_warm = n_cold = 0
    for x0, target in _cases(6):
        warm.reset()
        first = warm.step(x0, target)
        x1 = PROBLEM.A @ x0 + PROBLEM.B @ first.u
        np.testing.assert_array_equal(warm._U, first.U)
        w = warm.step(x1, target)
        cold.reset()
        c = cold.step(x1, target)
        assert w.status == c.status == "ok"
        n_warm += w.iterations
        n_cold += c.iterations
    assert n_warm < n_cold


def test_fatrop_warm_start_from_the_buffer_is_the_shift_of_the_solution():
    """After a successful step the next warm start is one product from the solution buffer:
    the definition (shift_plan of the plan, warm_states of the states) applied to the
    solution, to rounding; on any vector, too."""
    from mpc_bench.controllers.base import shift_plan
    from mpc_bench.controllers.ipopt_ import warm_start_of, warm_states

    c = FatropController(SETTINGS, ROBOT)
    (x0, target), (x1, _) = _cases(2)[:2]
    assert c.step(x0, target).status == "ok" and c._X is not None
    U, X = c.nlp.unpack(c._call.x)
    U_warm = shift_plan(U)
    want = c.nlp.pack(U_warm, warm_states(PROBLEM, X, x1, U_warm))
    c.step(x1, target)
    np.testing.assert_allclose(c._call.x0, want, rtol=1e-15, atol=1e-15)
    v = np.random.default_rng(5).normal(size=c.nlp.n_w)
    np.testing.assert_allclose(c._warm_shift @ v, warm_start_of(c.nlp, PROBLEM, v), atol=1e-15)


def test_fatrop_status_mapping():
    assert map_fatrop_status(0) == "ok"
    assert map_fatrop_status(1) == "max_iter"
    for raw in (-1, 2, 3, "exception: RuntimeError", None):
        assert map_fatrop_status(raw) == "failed"


def test_fatrop_iteration_limit_is_recorded_not_raised():
    c = FatropController(SETTINGS, ROBOT, options={"fatrop": {"max_iter": 1}})
    res = c.step(*_cases(1)[0])
    assert res.status == "max_iter" and res.ok and res.info["solver_status"] == "1"
    assert np.isfinite(res.u).all() and math.isfinite(res.cost)


def test_fatrop_failure_falls_back_to_shifted_plan():
    """An exception inside the solve (here: an option fatrop rejects, checked only when it
    solves) is a failed step that returns the shifted previous plan."""
    c = FatropController(SETTINGS, ROBOT, options={"fatrop": {"no_such_option": 1.0}})
    plan = np.arange(2.0 * CFG.N).reshape(CFG.N, 2)
    c._U = plan.copy()
    res = c.step(*_cases(1)[0])
    assert res.status == "failed" and not res.ok
    assert res.info["solver_status"].startswith("exception")
    assert res.info["fallback"] == "shifted previous plan"
    np.testing.assert_array_equal(res.U[:-1], plan[1:])


def test_fatrop_non_finite_solution_is_a_failed_step(monkeypatch):
    """fatrop reports success (0) on a NaN iterate: the controller must not believe it."""
    c = FatropController(SETTINGS, ROBOT)
    x0, target = _cases(1)[0]
    solve = c._call._eval

    def from_nan():  # a NaN start makes fatrop return NaN with status 0
        given = c._call.x0.copy()
        c._call.x0[:] = np.nan
        solve()
        c._call.x0[:] = given  # a solver leaves its input buffer as it was given

    monkeypatch.setattr(c._call, "_eval", from_nan)
    res = c.step(x0, target)
    assert res.info["solver_status"] == "0"
    assert res.status == "failed" and np.isfinite(res.u).all()
    bad = c.step(np.array([np.nan, 0.0, 0.0, 0.0]), target)
    assert bad.status == "failed" and np.isfinite(bad.u).all()


def test_fatrop_nothing_is_printed(capfd):
    c = FatropController(SETTINGS, ROBOT)
    limited = FatropController(SETTINGS, ROBOT, options={"fatrop": {"max_iter": 1}})
    x0, target = _cases(1)[0]
    c.step(x0, target)
    c.step(PROBLEM.A @ x0, target)
    limited.step(x0, target)
    c.step(np.array([np.nan, 0.0, 0.0, 0.0]), target)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_fatrop_prints_without_print_level_0(capfd):
    """The silence above is the print level's doing: fatrop's default level prints."""
    c = FatropController(SETTINGS, ROBOT, options={"fatrop": {"print_level": 5}})
    c.step(*_cases(1)[0])
    out, err = capfd.readouterr()
    assert out + err != ""


# ----------------------------------------------------------------------------- ipopt-jit
needs_cc = pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler")


@pytest.fixture()
def fresh_cache(tmp_path, monkeypatch):
    """A private, empty compiled-kernel cache (not the user's) and the compiles run in it."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    compiled = []
    real = build._compile

    def counting(entry, *args, **kwargs):
        compiled.append(entry.key)
        return real(entry, *args, **kwargs)

    monkeypatch.setattr(build, "_compile", counting)
    return compiled


def _scenario_cases(names=("fig4_four_targets", "fig5_singular_passes", "trap")):
    """(x0, target) of shipped scenarios: the initial pose at rest with each of its first two
    set points."""
    out = []
    for name in names:
        sc = load_scenario(name)
        _, phi, theta = sc.initial
        for sp in sc.setpoints[:2]:
            out.append((np.array([phi, theta, 0.0, 0.0]), (sp.phi, sp.theta)))
    return out


def _same_plans(compiled, uncompiled, cases, steps=3):
    """From a cold start on each case, ``steps`` steps (the later ones warm-started from the
    one before, the state moved by the plan's first input) give the same plans to 1e-10: the
    same solver on the same functions, evaluated compiled instead of in CasADi's SX machine."""
    for x0, target in cases:
        compiled.reset()
        uncompiled.reset()
        x = x0
        for _ in range(steps):
            a, b = compiled.step(x, target), uncompiled.step(x, target)
            assert a.status == b.status == "ok", (a.info, b.info)
            assert a.iterations == b.iterations
            np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-10)
            assert a.cost == pytest.approx(b.cost, rel=1e-12, abs=1e-12)
            x = PROBLEM.A @ x + PROBLEM.B @ a.u


@pytest.mark.slow
def test_ipopt_jit_agrees_with_ipopt_and_reference(jit, ipopt, reference):
    assert jit.name == "ipopt-jit" and jit.nlp.shooting == "multiple"
    _agree_cold(jit, ipopt, reference, _cases(4))


@needs_cc
@pytest.mark.slow
def test_ipopt_jit_plans_are_ipopts_on_scenario_states(jit, ipopt):
    _same_plans(jit, ipopt, _scenario_cases())


@needs_cc
@pytest.mark.slow
def test_ipopt_jit_silent_and_leaves_no_files(jit, capfd, tmp_path, monkeypatch, fresh_cache):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    x0, target = _cases(1)[0]
    res = jit.step(x0, target)
    again = IpoptJitController({**SETTINGS, "N": 4}, ROBOT)  # compiled here, in the fresh cache
    assert not again.jit_cached and len(fresh_cache) == 1
    again.step(x0, target)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert res.status == "ok" and list(work.iterdir()) == []


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("name", ["ipopt-jit", "fatrop-jit"])
def test_second_jit_build_is_a_cache_hit(name, fresh_cache):
    """The second build of a problem loads the library the first compiled (one compile, one
    key); a tolerance is a solver option, not a function: the same library; another horizon
    is another source: compiled anew.  The entry was built by the project's toolchain with
    -O1 in place of -O3 and -Wall on (its manifest)."""
    small = {**SETTINGS, "N": 4}
    first = build_controller(name, small, ROBOT)
    second = build_controller(name, small, ROBOT)
    (lib1,), (lib2,) = first.jit_libraries, second.jit_libraries
    assert lib1.compiled and not first.jit_cached
    assert not lib2.compiled and second.jit_cached and lib2.key == lib1.key
    assert fresh_cache == [lib1.key]
    assert second.nlp is not first.nlp and second._call is not first._call
    looser = build_controller(name, {**small, "tol": "low"}, ROBOT)
    assert looser.jit_cached and looser.jit_libraries[0].key == lib1.key
    longer = build_controller(name, {**small, "N": 5}, ROBOT)
    assert not longer.jit_cached and longer.jit_libraries[0].key != lib1.key
    assert len(fresh_cache) == 2
    manifest = json.loads(lib1.path.with_suffix(".json").read_text())
    want = require_compiler().with_optimisation(nlpsol_mod.OPTIMISATION).identity()
    assert manifest["toolchain"] == want
    assert "-O1" in want and "-O3" not in want and "-Wall" in want
    # and the compiled solver answers as the uncompiled one
    ref = get_controller(name.removesuffix("-jit"))(small, ROBOT)
    _same_plans(second, ref, _scenario_cases(("fig4_four_targets",)), steps=2)


@pytest.mark.parametrize("name", ["ipopt-jit", "fatrop-jit"])
def test_jit_source_tells_the_derivatives_apart(name, monkeypatch):
    """The closed-form and the AD build of one problem are two libraries: the generated
    source (which names the cache entry) differs, and is the same again for the same build
    (no compile here: the functions are caught on their way to the compiler)."""
    sources = []

    class Caught(Exception):
        pass

    def catch(functions, optimisation=None):
        sources.append(generate_source(functions))
        raise Caught

    monkeypatch.setattr(nlpsol_mod, "build_external_library", catch)
    small = {**SETTINGS, "N": 4}
    for derivatives in ("closed", "ad", "closed"):
        with pytest.raises(Caught):
            build_controller(name, {**small, "derivatives": derivatives}, ROBOT)
    assert sources[0] != sources[1] and sources[0] == sources[2]


def _without_compiler(monkeypatch, how):
    """No usable C compiler: none on PATH, or a CC that does not exist."""
    toolchain._probe.cache_clear()
    if how == "path":
        monkeypatch.delenv("CC", raising=False)
        monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    else:
        monkeypatch.setenv("CC", "/nonexistent/bin/cc")


@pytest.mark.parametrize("how", ["path", "cc"])
def test_ipopt_jit_unavailable_without_a_compiler(monkeypatch, how):
    _without_compiler(monkeypatch, how)
    ok, hint = availability("ipopt-jit")
    assert not ok and "compiler" in hint and "cc" in hint and "\n" not in hint
    assert hint == compiler_status()[1]  # the compiled kernels' own hint
    with pytest.raises(SolverNotFound, match="ipopt-jit.*unavailable"):
        build_controller("ipopt-jit", SETTINGS, ROBOT)
    with pytest.raises(SolverNotFound):
        IpoptJitController(SETTINGS, ROBOT)  # built directly, past the availability check
    assert availability("ipopt")[0] and availability("fatrop")[0]  # they need no compiler
    toolchain._probe.cache_clear()


def test_fatrop_jit_unavailable_without_a_compiler(monkeypatch):
    _without_compiler(monkeypatch, "path")
    ok, hint = availability("fatrop-jit")
    assert not ok and hint == availability("ipopt-jit")[1]  # the same hint as ipopt-jit's
    with pytest.raises(SolverNotFound, match="fatrop-jit.*unavailable"):
        build_controller("fatrop-jit", SETTINGS, ROBOT)
    with pytest.raises(SolverNotFound, match="fatrop-jit"):
        FatropJitController(SETTINGS, ROBOT)  # built directly, past the availability check


def test_compiled_solver_must_evaluate_the_library_functions():
    """check_compiled refuses a solver whose functions are not all from a library, or not
    those of the uncompiled solver (here: the uncompiled solver itself)."""
    plain = FatropController({**SETTINGS, "N": 4}, ROBOT).nlp.solver
    with pytest.raises(SolverError, match="not from the library: .*nlp_f"):
        nlpsol_mod.check_compiled(plain, plain)


# ----------------------------------------------------------------------------- fatrop-jit
@pytest.fixture(scope="module")
def fatrop_jit():
    return build_controller("fatrop-jit", SETTINGS, ROBOT)


def test_fatrop_jit_is_registered():
    assert get_controller("fatrop-jit") is FatropJitController
    assert issubclass(FatropJitController, FatropController)
    assert FatropJitController.scopes == FatropController.scopes


@pytest.mark.slow
def test_fatrop_jit_agrees_with_fatrop_ipopt_and_reference(fatrop_jit, ipopt, reference):
    """The compiled NLP's optimum is fatrop's (same iterates up to rounding) and ipopt's."""
    assert fatrop_jit.name == "fatrop-jit"
    cases = _cases(4)
    _agree_cold(fatrop_jit, ipopt, reference, cases)
    _same_optimum(fatrop_jit, FatropController(SETTINGS, ROBOT), cases)


@needs_cc
@pytest.mark.slow
def test_fatrop_jit_plans_are_fatrops_on_scenario_states(fatrop_jit):
    _same_plans(fatrop_jit, FatropController(SETTINGS, ROBOT), _scenario_cases())


@pytest.mark.slow
def test_fatrop_jit_constrained_variant_is_fatrops():
    """constraints=limits: the compiled constrained NLP reaches fatrop's optimum and slack.
    At N = 8: the property is the same at every horizon, and its build takes 9 s there
    against 23 s at N = 16 in a fresh cache (no other test needs that library)."""
    s = resolve({"tol": "high", "constraints": "limits", "N": 8})
    jit = build_controller("fatrop-jit", s, ROBOT)
    # the constrained NLP is another problem than the plain one: another library
    assert len(jit.jit_libraries) == 1
    plain = build_controller("fatrop-jit", SETTINGS, ROBOT)
    assert jit.jit_libraries[0].key != plain.jit_libraries[0].key
    for a, b in _same_optimum(jit, FatropController(s, ROBOT), _cases(3)):
        assert a.info["solver_slack_sum"] == pytest.approx(b.info["solver_slack_sum"], abs=1e-8)


@pytest.mark.slow
def test_fatrop_jit_failed_solve_is_recorded(fatrop_jit, capfd, tmp_path, monkeypatch):
    """A failed solve (here: a non-finite x0, then an iterate fatrop calls a success but is
    NaN) is a recorded failed step with the shifted previous plan; no files are left."""
    monkeypatch.chdir(tmp_path)
    fatrop_jit.reset()
    x0, target = _cases(1)[0]
    good = fatrop_jit.step(x0, target)
    assert good.status == "ok"
    bad = fatrop_jit.step(np.array([np.nan, 0.0, 0.0, 0.0]), target)
    assert bad.status == "failed" and not bad.ok
    assert bad.info["fallback"] == "shifted previous plan"
    np.testing.assert_array_equal(bad.U[:-1], good.U[1:])
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    # the NaN iterate below makes CasADi warn on stderr ("Failed to calculate multipliers"),
    # uncompiled fatrop as well: silence is checked only up to here
    solve = fatrop_jit._call._eval

    def from_nan():
        given = fatrop_jit._call.x0.copy()
        fatrop_jit._call.x0[:] = np.nan
        solve()
        fatrop_jit._call.x0[:] = given  # a solver leaves its input buffer as it was given

    monkeypatch.setattr(fatrop_jit._call, "_eval", from_nan)
    nan = fatrop_jit.step(x0, target)
    assert nan.status == "failed" and np.isfinite(nan.u).all()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cls", [FatropController, IpoptController])
def test_records_of_a_successful_solve_are_filled_after_the_clocks(cls):
    """A successful solve is known from the call itself (error_on_fail); the iteration count
    and status text come from stats() in StepResult.bookkeeping, after the timed region."""
    c = cls(SETTINGS, ROBOT)
    seen = []
    read = c._read_stats
    c._read_stats = lambda res: (seen.append(math.isfinite(res.wall_time_s)), read(res))[1]
    res = c.step(*_cases(1)[0])
    assert res.status == "ok" and res.bookkeeping is None
    assert seen == [True]  # called once, with the wall time already taken
    stats = c._call.stats()
    assert res.iterations == stats["iter_count"] > 0
    assert res.info["solver_status"] == str(stats["return_status"])
