"""Ensembles (docs/ensembles.md): seeded perturbation members, distributions, verdicts over
members, and results that hold under another CPU's BLAS kernels."""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from mpc_bench.errors import ConfigError
from mpc_bench.jobs.cell import run_cell, run_settings
from mpc_bench.jobs.claims import over_members
from mpc_bench.jobs.executor import CellResult
from mpc_bench.model.robot import load_undercarriage
from mpc_bench.sim.loop import ClosedLoop
from mpc_bench.sim.perturb import MODELS, PerturbSpec, parse_models, perturbed_scenario
from mpc_bench.sim.scenario import Scenario, load_scenario
from mpc_bench.sim.settings import resolve
from mpc_bench.store.atomic import json_bytes, to_jsonable
from mpc_bench.store.ensemble_stats import (
    distribution,
    fixed_step_sensitive,
    intervals_overlap,
    rounding_sensitive,
    verdict,
    verdicts_agree,
    wilson_interval,
)
from mpc_bench.store.records import RunRecord
from mpc_bench.store.results import RUN_JSON


# ---------------------------------------------------------------------------- verdicts
@pytest.mark.parametrize(("n", "yes_from", "no_upto"), [(16, 16, 0), (64, 58, 6)])
def test_verdict_thresholds_of_the_wilson_rule(n, yes_from, no_upto):
    words = [verdict(k, n) for k in range(n + 1)]
    assert [k for k, w in enumerate(words) if w == "yes"] == list(range(yes_from, n + 1))
    assert [k for k, w in enumerate(words) if w == "no"] == list(range(no_upto + 1))
    assert words[n // 2] == f"mixed ({n // 2}/{n})"


def test_wilson_interval_against_the_closed_form():
    lo, hi = wilson_interval(8, 10)
    # Wilson (1927), p = 0.8, n = 10, z = 1.96: [0.4902, 0.9433]
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    assert intervals_overlap((15, 16), (14, 16)) and not intervals_overlap((16, 16), (2, 16))
    assert verdicts_agree((1, 4), (0, 4)) and verdicts_agree((16, 16), (16, 16))
    assert verdicts_agree((7, 16), (9, 16)) and not verdicts_agree((16, 16), (0, 16))


def test_over_members_counts_each_claim():
    def v(holds):
        return {"scenario": "s", "claim": "c", "holds": holds, "evidence": "e"}

    members = [[v(True)]] * 15 + [[v(False)]]
    (one,) = over_members(members)
    assert (one["k"], one["n"], one["word"]) == (15, 16, "mixed (15/16)")
    (all_,) = over_members([[v(True)]] * 16)
    assert all_["word"] == "yes" and all_["holds"] is True
    (none,) = over_members([[v(None)]] * 16)  # undecidable counts as not holding
    assert none["word"] == "no" and none["holds"] is False


def test_distribution_and_sensitivity():
    d = distribution([1.0, 2.0, 3.0, math.nan])
    assert (d.n, d.median, d.min, d.max) == (3, 2.0, 1.0, 3.0)
    assert d.p5 == pytest.approx(1.1) and d.p95 == pytest.approx(2.9)
    assert rounding_sensitive(d)
    assert not rounding_sensitive(distribution([5.0, 5.0 * (1 + 1e-9)]))
    assert not rounding_sensitive(distribution([7.0]))  # one member: nothing to judge
    assert distribution([]).n == 0 and distribution([2.0]).text() == "2"


# ---------------------------------------------------------------------------- members
def test_perturb_models_parse_and_refuse():
    assert parse_models("none") == () and parse_models("all") == MODELS
    assert parse_models("model+initial") == ("initial", "model")  # canonical order
    with pytest.raises(ConfigError, match="unknown model 'inital'"):
        parse_models("inital")
    with pytest.raises(ConfigError, match="member = 3 must be < members = 3"):
        from mpc_bench.sim.settings import check_together

        check_together(resolve({"member": 3, "members": 3}))


def _spec(member, models="all", **kw):
    return PerturbSpec.from_settings(
        resolve({"member": member, "members": 8, "perturb": models, **kw})
    )


def test_member_zero_draws_nothing_and_members_draw_their_own():
    sc = load_scenario("fig4_four_targets")
    assert perturbed_scenario(sc, _spec(0)) is sc
    a, b = perturbed_scenario(sc, _spec(1)), perturbed_scenario(sc, _spec(2))
    assert a.initial != sc.initial and a.initial != b.initial
    assert np.abs(np.subtract(a.initial, sc.initial)).max() < 1e-7  # eps_initial = 1e-9
    # the same member gives the same draws; another seed others
    assert perturbed_scenario(sc, _spec(1)) == a
    assert perturbed_scenario(sc, _spec(1, seed=5)).initial != a.initial
    # a model's draws do not depend on which other models run
    assert perturbed_scenario(sc, _spec(1, "initial")).initial == a.initial
    # timing: the set points keep their order and their targets
    t0 = [sp.t for sp in sc.setpoints]
    t1 = [sp.t for sp in a.setpoints]
    assert t1 != t0 and all(x < y for x, y in zip(t1, t1[1:], strict=False))
    assert [(sp.phi, sp.theta) for sp in a.setpoints] == [(sp.phi, sp.theta) for sp in sc.setpoints]


def test_model_mismatch_scales_the_plant_only():
    robot = load_undercarriage("cob3")
    sc = load_scenario("fig4_four_targets")
    loop = ClosedLoop(sc, robot, resolve({"member": 1, "members": 2, "perturb": "model"}))
    plant = loop.perturbation.plant_robot(robot)
    rel = np.abs(plant.positions / robot.positions - 1.0)
    assert 0 < rel.max() <= 0.02
    assert plant.wheel_radius != robot.wheel_radius and plant.d_max == robot.d_max
    assert ClosedLoop(sc, robot, resolve({})).perturbation.plant_robot(robot) is robot


def test_member_zero_of_an_ensemble_is_the_plain_run_bit_for_bit():
    sc = load_scenario("fig5_singular_passes").truncated(2.0)
    plain = run_cell(sc, "pmp", {"gap_every": 0}, keep_steps=True)
    m0 = run_cell(sc, "pmp", {"gap_every": 0, "member": 0, "members": 4, "perturb": "all"},
                  keep_steps=True)  # fmt: skip
    assert np.array_equal(plain.trace.x0, m0.trace.x0)
    assert np.array_equal(plain.trace.u, m0.trace.u)


@pytest.mark.parametrize("model", MODELS)
def test_every_model_moves_the_closed_loop(model):
    sc = load_scenario("fig4_four_targets").truncated(3.0)
    ov = {"gap_every": 0, "members": 2, "perturb": model}
    a = run_cell(sc, "pf", {**ov, "member": 0}, keep_steps=True)
    b = run_cell(sc, "pf", {**ov, "member": 1}, keep_steps=True)
    assert not np.array_equal(a.trace.meas, b.trace.meas)
    assert b.record.settings["perturb"] == model and b.record.settings["member"] == 1


# ------------------------------------------------------- shared closed loops of this process
#: members of the ensembles below (the spreads, the claims, the nominal runs of the BLAS test)
MEMBERS = 4

#: resolved settings of a run -> its record: each closed loop once per process, whichever
#: tests need it (the claims on fig5 run the very members the spreads judge)
_RECORDS: dict[str, RunRecord] = {}


def _record(scenario: str | Scenario, controller: str, overrides: dict) -> RunRecord:
    """``run_cell(scenario, controller, overrides).record``, run once per process for each
    scenario, controller and resolved settings: a closed loop is determined by these (and
    the kernels this process runs under), so a second call is given the first's record."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    settings = run_settings(sc, overrides, controller)
    key = json.dumps([sc.to_dict(), controller, to_jsonable(settings)], sort_keys=True)
    if key not in _RECORDS:
        _RECORDS[key] = run_cell(sc, controller, overrides).record
    return _RECORDS[key]


class _SharedRunsExecutor:
    """An executor (mpc_bench.jobs.executor) running each cell in this process through
    :func:`_record`: what ``LocalExecutor(1, in_process=True)`` hands back (the run.json of
    the cell, ``execute``), without running a closed loop this process has run already."""

    description = "this process, closed loops shared with the other tests"

    def run(self, tasks, done, progress) -> bool:
        for t in tasks:
            rec = replace(_record(t.source, t.controller, t.overrides), config_name=t.config)
            done(CellResult(t.name, "ok", "", 0.0, {RUN_JSON: json_bytes(rec.to_dict())}))
        return False


def _member(m: int, **overrides) -> dict:
    """The overrides of member ``m`` of :data:`MEMBERS` under ``perturb = initial``."""
    return {"gap_every": 0, **overrides, "member": m, "members": MEMBERS, "perturb": "initial"}


# ------------------------------------------------------- well posed or rounding-sensitive
def _spread(scenario, controller, overrides):
    peaks, costs = [], []
    for m in range(MEMBERS):
        met = _record(scenario, controller, _member(m, **overrides)).metrics
        peaks.append(met.steer_rate_peak_cmd)
        costs.append(met.closed_loop_cost)
    return distribution(peaks), distribution(costs)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["fig4_four_targets", "fig5_singular_passes"])
@pytest.mark.parametrize(
    ("controller", "overrides"),
    [("ipopt", {}), ("sqp", {}), ("pmp", {"step": "gbb"})],
)
def test_exact_references_and_gbb_have_no_spread_under_initial(scenario, controller, overrides):
    """Measured (4 members): peaks agree to < 1e-9 relative, costs to < 1e-8 (fatrop, the
    other exact reference, likewise over 16 members in results/ensemble)."""
    peak, cost = _spread(scenario, controller, overrides)
    assert not rounding_sensitive(peak) and not rounding_sensitive(cost)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["fig4_four_targets", "fig5_singular_passes"])
def test_fixed_step_pmp_has_a_spread_under_initial(scenario):
    """Measured (4 members): fig5 peaks 7.9-14.7 rad/s, costs 3.5e5-6.1e5; fig4 costs
    1.5e5-2.9e5 (its peak, reached early, tied in three members).  The closed-loop cost, a
    sum over the whole run, is what every member moves."""
    _, cost = _spread(scenario, "pmp", {})
    assert rounding_sensitive(cost) and cost.max / cost.min > 1.05
    assert fixed_step_sensitive("pmp", resolve({}))
    assert not fixed_step_sensitive("pmp", resolve({"step": "gbb"}))


# ---------------------------------------------------------- another CPU's BLAS kernels
#: OpenBLAS core types every x86-64 CPU can execute (the kernels the CPU would not pick)
CORETYPES = ("Prescott", "Sandybridge")

#: the cells of the well-posed BLAS test on fig5: (label, controller, overrides), each the
#: nominal member 0 of the ensembles above (the unperturbed run)
WELL_POSED = [
    ("ipopt", "ipopt", _member(0)),
    ("pmp-gbb", "pmp", _member(0, step="gbb")),
    ("pf", "pf", _member(0)),
    ("pmp", "pmp", _member(0)),
]


def _figures(metrics) -> list[float]:
    return [metrics.closed_loop_cost, metrics.steer_rate_peak_cmd, metrics.r_min]


_PROBE = f"""
import json
from mpc_bench.jobs.cell import run_cell
{inspect.getsource(_figures)}
out = {{label: _figures(run_cell("fig5_singular_passes", ctrl, ov).metrics)
       for label, ctrl, ov in {WELL_POSED!r}}}
print(json.dumps(out))
"""


#: numpy's own SIMD dispatch switched off (its loops then run the baseline x86-64-v2 code):
#: the other half of what a CPU picks
NUMPY_PLAIN = "numpy-baseline"


#: probe children run side by side (the machine's two cores): each child computes alone, so
#: running two at once changes no figure, only the test's wall time
PROBE_JOBS = 2


def _probe_env(coretype: str | None) -> dict:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    env.pop("OPENBLAS_CORETYPE", None)
    if coretype == NUMPY_PLAIN:  # every group this numpy build dispatches to
        from numpy._core._multiarray_umath import __cpu_dispatch__

        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(__cpu_dispatch__)
    elif coretype:
        env["OPENBLAS_CORETYPE"] = coretype
    return env


def _run_probe(script: str, coretype: str | None):
    done = subprocess.run(
        [sys.executable, "-c", script], env=_probe_env(coretype), capture_output=True,
        text=True, check=True,
    )  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


#: the variables of the environment that _probe_env sets
_KERNEL_VARS = ("OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")


def _kernels_here(coretype: str | None) -> bool:
    """This process runs under the kernels of ``coretype`` (its environment is the probe's
    in every variable the probe sets), so its own runs are that probe's."""
    env = _probe_env(coretype)
    return all(os.environ.get(k) == env.get(k) for k in _KERNEL_VARS)


def _probes(script: str, coretypes, here=None) -> list:
    """The last JSON line of ``script`` run under each core type, in their order.  ``here``,
    when given, computes that value in this process: it stands for the probe of the core type
    this process runs under (:func:`_kernels_here`), while the others run."""
    local = [here is not None and _kernels_here(ct) for ct in coretypes]
    others = [ct for ct, loc in zip(coretypes, local, strict=True) if not loc]
    with ThreadPoolExecutor(PROBE_JOBS) as pool:
        runs = pool.map(partial(_run_probe, script), others)  # submitted now
        mine = here() if any(local) else None
        rest = iter(list(runs))
    return [mine if loc else next(rest) for loc in local]


@pytest.mark.slow
def test_well_posed_results_hold_under_other_blas_kernels():
    """The well-posed cells give the same figures under every OpenBLAS core type and with
    numpy's SIMD dispatch off (measured: costs within 1e-8 relative); fixed-step pmp is one
    draw per kernel (measured on fig5: peaks 7.9-26 rad/s), so it is reported as an ensemble
    and never compared exactly.  The CPU's own kernels are this process's when it runs under
    them (make test): its runs of these cells, shared with the spreads above."""

    def here():
        return {lab: _figures(_record("fig5_singular_passes", c, ov).metrics)
                for lab, c, ov in WELL_POSED}  # fmt: skip

    kinds = (None, *CORETYPES, NUMPY_PLAIN)
    runs = dict(zip(kinds, _probes(_PROBE, kinds, here), strict=True))
    ref = runs[None]
    for ct, got in runs.items():
        for label in ("ipopt", "pmp-gbb", "pf"):
            np.testing.assert_allclose(got[label], ref[label], rtol=1e-6, err_msg=f"{ct} {label}")
        assert math.isfinite(got["pmp"][0]) and got["pmp"][0] > 0


def test_run_records_name_the_member_and_the_models():
    sc = load_scenario("fig4_four_targets").truncated(0.2)
    out = run_cell(sc, "pf", {"member": 2, "members": 3, "perturb": "initial+delay", "seed": 4})
    s = out.record.settings
    assert (s["member"], s["members"], s["perturb"], s["seed"]) == (2, 3, "initial+delay", 4)
    # the record keeps the nominal scenario: the draws are named by the settings
    assert tuple(out.record.scenario_def["initial"].values()) == sc.initial


# ---------------------------------------------------------------- the commands' --members
def test_bench_members_write_every_member_and_the_distributions(scenario, tmp_path, capsys):
    import csv

    from mpc_bench.cli import main

    out = tmp_path / "out"
    argv = ["bench", "--scenarios", scenario, "--controllers", "pmp,pf", "--out", str(out),
            "--no-progress", "--gap-every", "0", "--jobs", "1", "--backends", "numpy",
            "--members", "3"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    with (out / "results.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["member"] for r in rows} == {"0", "1", "2"}
    assert (out / "runs" / "tiny__pmp__m002" / "run.json").is_file()
    with (out / "ensemble.csv").open(newline="") as f:
        ens = list(csv.DictReader(f))
    peak = {r["controller"]: r for r in ens if r["metric"] == "steer_rate_peak_cmd"}
    assert set(peak) == {"pmp", "pf"} and all(r["members"] == "3" for r in peak.values())
    assert float(peak["pf"]["min"]) <= float(peak["pf"]["median"]) <= float(peak["pf"]["max"])
    report = (out / "report.md").read_text()
    assert "## Ensemble: tiny" in report
    # three members under initial judge it: pf is well posed (no), the answers say so
    assert re.search(r"\| pf +\| 1 +\| .* \| no +\|", report)
    png = out / "figures" / "bench" / "ensemble.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "(figures/bench/ensemble.png)" in report
    # a resumed ensemble runs nothing again
    assert main([*argv, "--resume"]) == 0
    assert "(0 to run, 6 resumed)" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["run", "--controller", "pf", "--members", "0"], "--members 0"),
        (["bench", "--controllers", "pf", "--members", "-1", "--out", "OUT"], "--members -1"),
        (["claims", "--members", "0"], "--members 0"),
        (["tune", "--K", "0.065", "--members", "0", "--out", "OUT"], "--members 0"),
        (["run", "--controller", "pf", "--set", "perturb=inital"], "unknown model 'inital'"),
        (["run", "--controller", "pf", "--set", "member=2"], "member = 2 must be < members"),
    ],
)
def test_ensemble_mistakes_are_one_line_exit_2(scenario, tmp_path, capsys, argv, says):
    from mpc_bench.cli import main

    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    where = ["--scenario" if argv[0] in ("run", "tune") else "--scenarios", scenario]
    assert main([*argv, *where]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert says in line


def test_tune_members_judge_each_scenario_by_the_median(scenario, tmp_path, capsys):
    import csv

    from mpc_bench.cli import main

    out = tmp_path / "tune"
    argv = ["tune", "--K", "0.065", "--N", "8", "--iterations", "5", "--scenario", scenario,
            "--members", "3", "--out", str(out), "--jobs", "1", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    with (out / "tune.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["member"] for r in rows) == ["0", "1", "2"]
    assert "Ensembles of 3 members" in (out / "summary.md").read_text()


_C_PROBE = """
import json
import numpy as np
from mpc_bench.controllers import build_controller
from mpc_bench.model.robot import load_undercarriage
from mpc_bench.sim.settings import resolve
rng = np.random.default_rng(3)
out = {}
for name in ("pmp", "sqp"):
    c = build_controller(name, resolve({"backend": "c"}), load_undercarriage("cob3"))
    c.reset()
    plans = []
    for _ in range(20):
        x0 = [rng.uniform(-3, 3), rng.uniform(-1.2, 1.2), rng.normal(0, 1), rng.normal(0, 1)]
        r = c.step(np.array(x0), (rng.uniform(-3, 3), rng.uniform(-1.2, 1.2)))
        plans.append([float(v).hex() for v in np.ravel(r.U)] + [float(r.cost).hex()])
    out[name] = plans
print(json.dumps(out))
"""


@pytest.mark.slow
def test_compiled_tier_gives_the_same_bits_with_and_without_march_native(tmp_path):
    """The kernels are built with -ffp-contract=off, so -march=native (AVX encodings) changes
    no rounding: the plans of pmp [c] and sqp [c] from 20 random states are bit for bit the same
    built natively and portably (MPC_BENCH_NATIVE=0, its own cache entries)."""
    from mpc_bench.codegen import compiler_status

    if not compiler_status()[0]:
        pytest.skip("no usable C compiler")
    runs = []
    for native in ("1", "0"):
        env = {**os.environ, "MPC_BENCH_NATIVE": native, "XDG_CACHE_HOME": str(tmp_path)}
        done = subprocess.run(
            [sys.executable, "-c", _C_PROBE], env=env, capture_output=True, text=True, check=True
        )
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert runs[0] == runs[1]
    # both builds happened: each kernel once with and once without the flag, other binaries
    metas = [json.loads(p.read_text()) for p in tmp_path.rglob("*.json")]
    native = [m for m in metas if "-march=native" in str(m["toolchain"])]
    assert len(native) == len(metas) - len(native) >= 2
    assert len({m["library_sha256"] for m in metas}) == len(metas)


def _claims_words(executor, members):
    """[claim, k, n, word] of every claim on fig5 over ``members`` members, run by
    ``executor`` (in this process, or the probe's own, :data:`_CLAIMS_PROBE`)."""
    from mpc_bench.bench import select_scenarios
    from mpc_bench.jobs.claims import PF_VARIANTS, over_members, run_claims, step_verdicts

    scen = select_scenarios(["fig5_singular_passes"])
    rows, per_member, _ = run_claims(scen, executor, None, members)
    sets = [step_verdicts(m) for m in per_member]
    return [[v["claim"], v["k"], v["n"], v["word"]]
            for pf, _ in PF_VARIANTS for v in over_members([s[pf] for s in sets])]  # fmt: skip


_CLAIMS_PROBE = f"""
import json
from mpc_bench.jobs.executor import LocalExecutor
{inspect.getsource(_claims_words)}
print(json.dumps(_claims_words(LocalExecutor(1, in_process=True), {MEMBERS})))
"""


@pytest.mark.slow
def test_claims_verdicts_agree_under_another_blas_kernel():
    """The claims over 4 members on fig5 under the CPU's own kernels and under OpenBLAS
    Sandybridge: every claim gives the same word, or k/M values inside each other's Wilson
    intervals (docs/ensembles.md).  The CPU's own kernels are this process's when it runs
    under them (make test): its closed loops, shared with the spreads above."""
    here = partial(_claims_words, _SharedRunsExecutor(), MEMBERS)
    a, b = _probes(_CLAIMS_PROBE, (None, "Sandybridge"), here)
    assert [r[0] for r in a] == [r[0] for r in b] and len(a) >= 8
    for (claim, ka, na, _), (_, kb, nb, _) in zip(a, b, strict=True):
        assert verdicts_agree((ka, na), (kb, nb)), claim
