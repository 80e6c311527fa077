"""The regression gate (`mpc-bench regress`): it catches a slowdown and a changed figure.

The gate test is the one place where timings are asserted, as the issue asks: the baseline and the
check are measured in the same test process, and the slowdown hook makes pmp several times slower
than its own median step, far outside the 1.2× threshold; ``pmp[c]`` (the compiled tier,
where a C compiler is found) is timed the same way.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import pytest

from mpc_bench.cli import main
from mpc_bench.codegen import compiler_status
from mpc_bench.errors import ConfigError
from mpc_bench.jobs import regress
from mpc_bench.jobs.regress import (
    SLOWDOWN_ENV,
    BaselineEntry,
    Slowdown,
    baseline_data,
    combine_runs,
    compare_entry,
    gate_entries,
    load_baseline,
    measure_processes,
    nearest_state,
    normalising_groups,
    parse_slowdown,
    relative_ratios,
    same_machine,
    select,
    split_entry,
    state_offset,
)

needs_cc = pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler")


#: a baseline entry for the rule tests (no measurement behind it)
ENTRY = BaselineEntry(
    norm_time_median=1.0,
    step_cpu_s=1e-3,
    step_cpu_runs_s=(1e-3,),
    step_median_s=1e-3,
    calibration_median_s=1e-3,
    timed_steps=500,
    iterations=10,
    closed_loop_cost=100.0,
    reach_times_s=(0.5, None),
    success=True,
)


def gate(*argv: str) -> int:
    """`mpc-bench regress ARGV` measured in this process (``--processes 1``): the tests check
    the gate's logic; tests/test_regress.py::test_update_writes_every_figure runs two
    processes."""
    return main(["regress", *argv, "--processes", "1"])


#: members of pmp's ensemble band in :func:`baseline` (the gate's is BAND_MEMBERS = 8): the
#: tests read that the baseline holds a band around its own figures and judge runs by it,
#: which does not depend on how many members drew it (each is a 0.5 s closed loop)
TEST_BAND_MEMBERS = 2


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    path = tmp_path_factory.mktemp("regress") / "baseline.json"
    argv = ["regress", "--update", "--baseline", str(path), "--controllers", "pmp"]
    band = functools.partial(regress.figure_band, members=TEST_BAND_MEMBERS)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(regress, "figure_band", band)
        assert main([*argv, "--processes", "2"]) == 0
    return path


def _entry(path):
    return json.loads(path.read_text())["controllers"]["pmp"]


@pytest.fixture(scope="module")
def pmp_measurement(tmp_path_factory):
    """One gate measurement of unchanged pmp in this process (``--processes 1``), saved as
    ``--update --baseline FILE`` saves one (less the ensemble band, which only a baseline's
    entry is judged by): the tests that judge an unchanged run against doctored baselines read
    it with ``--measurement`` instead of measuring the same workload again for every verdict
    (the judging code after the measurement is the same, :func:`run_gate`)."""
    from mpc_bench.store import atomic

    now, differ = measure_processes(["pmp"], processes=1)
    assert differ == []
    path = tmp_path_factory.mktemp("measurement") / "pmp.json"
    path.write_text(json.dumps(baseline_data([now], atomic.environment())))
    return path


@pytest.fixture()
def no_bands(monkeypatch):
    """``--update`` without the ensemble band of a rounding-sensitive entry (pmp, pmp[c]:
    eight more closed loops of it, 3.9 s for pmp), for the timing tests: they measure their
    baseline in the same process as the check, whose closed loop then reproduces the
    baseline's figures exactly, so the entry is held to RTOL instead of its band."""
    monkeypatch.setattr(regress, "_with_bands", lambda now: now)


def test_update_writes_every_figure(baseline):
    data = json.loads(baseline.read_text())
    e = data["controllers"]["pmp"]
    assert e["norm_time_median"] > 0
    # two measuring processes: both step times kept, the entry's the median (of two: the mean)
    assert len(e["step_cpu_runs_s"]) == 2 and all(t > 0 for t in e["step_cpu_runs_s"])
    assert e["step_cpu_s"] == pytest.approx(sum(e["step_cpu_runs_s"]) / 2)
    assert e["iterations"] > 0 and e["closed_loop_cost"] > 0
    assert isinstance(e["reach_times_s"], list)
    assert "packages" in data["environment"]
    assert not list(baseline.parent.glob("*.tmp"))


@pytest.mark.slow
def test_unchanged_code_passes(baseline, capsys):
    assert gate("--baseline", str(baseline), "--controllers", "pmp") == 0
    assert "regress: ok" in capsys.readouterr().out


@pytest.mark.slow
def test_slowdown_fails_the_gate(baseline, monkeypatch, capsys):
    # pmp steps take ~0.35 ms here; +2 ms of busy-wait is ~6× its median step
    monkeypatch.setenv(SLOWDOWN_ENV, "pmp=0.002")
    assert gate("--baseline", str(baseline), "--controllers", "pmp") == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "norm_time_median" in out


@pytest.mark.slow
def test_rounding_sensitive_entry_is_judged_by_its_band(
    baseline, pmp_measurement, tmp_path, capsys
):
    """Fixed-step pmp amplifies rounding: its baseline holds an ensemble band, and a run is
    judged by the band (another CPU's sample passes), not to 1e-6 relative.  The run is one
    measurement of unchanged pmp (:func:`pmp_measurement`) judged against both baselines."""
    data = json.loads(baseline.read_text())
    e = data["controllers"]["pmp"]
    lo, hi = e["cost_band"]
    assert 0 < lo <= e["closed_loop_cost"] <= hi
    assert len(e["reach_band_s"]) == 2 * len(e["reach_times_s"])
    # a sample elsewhere in the band: not a changed figure
    e["closed_loop_cost"] *= 1 + 1e-4
    inside = tmp_path / "inside.json"
    inside.write_text(json.dumps(data))
    run = ("--controllers", "pmp", "--measurement", str(pmp_measurement))
    assert gate("--baseline", str(inside), *run) == 0
    # a band that the run's figure lies far outside of: a changed controller (the baseline's
    # own figure moved into it, or the baseline would be refused as inconsistent)
    e["cost_band"] = [lo * 10.0, hi * 10.0]
    e["closed_loop_cost"] = lo * 10.0
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps(data))
    assert gate("--baseline", str(outside), *run) == 1
    assert "outside the ensemble band" in capsys.readouterr().out


def test_changed_deterministic_figure_of_a_well_posed_entry_fails():
    """A well-posed entry (no band) is compared to RTOL: a 1e-4 change fails."""
    from mpc_bench.jobs.regress import figure_problems

    base = dataclasses.replace(
        ENTRY, iterations=100, closed_loop_cost=1000.0, reach_times_s=(1.0, None)
    )
    assert figure_problems(base, base) == []
    moved = dataclasses.replace(base, closed_loop_cost=1000.1)
    assert any("closed_loop_cost" in p for p in figure_problems(moved, base))
    # the same move against a band that holds it passes; a reach time outside fails
    banded = dataclasses.replace(
        base, cost_band=(900.0, 1100.0), reach_band_s=(0.9, 1.1, 2.0, None)
    )
    assert figure_problems(moved, banded) == []
    late = dataclasses.replace(moved, reach_times_s=(1.5, None))
    assert any("reach time 1" in p for p in figure_problems(late, banded))


def test_missing_baseline_is_one_line_exit_2(tmp_path, capsys):
    rc = gate("--baseline", str(tmp_path / "nope.json"), "--controllers", "pmp")
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "regress --update" in err[0]


def test_unknown_controller_is_one_line_exit_2(baseline, capsys):
    assert gate("--baseline", str(baseline), "--controllers", "nope") == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_compare_entry_rules():
    base = ENTRY

    def dict_(**kw):
        return dataclasses.replace(base, **kw)

    same = dict_(norm_time_median=1.4, closed_loop_cost=100.0 * (1 + 1e-9))
    assert compare_entry(same, base, 1.5) == []
    assert compare_entry(dict_(norm_time_median=1.6), base, 1.5)
    assert compare_entry(dict_(iterations=11), base, 1.5)
    assert compare_entry(dict_(closed_loop_cost=100.01), base, 1.5)
    assert compare_entry(dict_(reach_times_s=(0.5, 1.0)), base, 1.5)
    assert compare_entry(dict_(reach_times_s=(0.501, None)), base, 1.5)
    # the cross-normalised check: its own threshold, skipped without a ratio
    assert compare_entry(base, base, 1.5, relative=1.1, relative_threshold=1.15) == []
    (why,) = compare_entry(base, base, 1.5, relative=1.2, relative_threshold=1.15)
    assert "relative to the other entries" in why


def _cpu(**times):
    """Entries with these step CPU times: a number (one process) or a tuple (one per process)."""
    out = {}
    for n, t in times.items():
        runs = t if isinstance(t, tuple) else (t,)
        out[n] = BaselineEntry(
            1.0, sorted(runs)[len(runs) // 2], runs, 1e-3, 1e-3, 10, 1, 1.0, (), True
        )
    return out


def test_cross_normalised_check_needs_the_same_cpu():
    env = {"cpu": "Intel(R) Xeon(R) Processor", "cores": 2}
    assert same_machine(env, dict(env))
    assert not same_machine(env, {**env, "cpu": "AMD EPYC"})
    assert not same_machine(env, {**env, "cores": 8})
    assert not same_machine({}, env)  # a baseline that does not say: no cross-normalised check


def test_relative_ratios_read_a_single_slowdown_exactly():
    base = _cpu(a=1e-3, b=2e-4, c=5e-3, d=1e-4)
    # the machine runs 1.3x slower overall and entry b is 1.25x slower still
    now = _cpu(a=1.3e-3, b=1.25 * 1.3 * 2e-4, c=1.3 * 5e-3, d=1.3e-4)
    rel = relative_ratios(now, base)
    assert rel["b"] == pytest.approx(1.25)
    for n in "acd":  # the others see b in their normaliser: 1.25^(-1/3)
        assert rel[n] == pytest.approx(1.25 ** (-1 / 3))
    # entries in only one of the two are left out; too few in common: no check
    assert set(relative_ratios({**now, "e": now["a"]}, base)) == set("abcd")
    assert relative_ratios(_cpu(a=1e-3, b=1e-3), _cpu(a=1e-3, b=1e-3)) == {}


def test_each_tier_normalises_its_own_entries():
    """A machine state that speeds the numpy tier up 1.3x and the compiled one only 1.1x reads
    1.0 for every unchanged entry, and a compiled entry slowed 1.25x reads 1.25; normalised by
    every entry instead, the unchanged compiled ones would read above 1."""
    base = _cpu(a=1e-3, b=2e-4, c=5e-3, **{"x[c]": 2e-5, "y[c]": 4e-5, "z[c]": 3e-5})
    now = _cpu(
        a=1e-3 / 1.3,
        b=2e-4 / 1.3,
        c=5e-3 / 1.3,
        **{"x[c]": 1.25 * 2e-5 / 1.1, "y[c]": 4e-5 / 1.1, "z[c]": 3e-5 / 1.1},
    )
    rel = relative_ratios(now, base)
    assert rel["x[c]"] == pytest.approx(1.25)
    for n in "abc":
        assert rel[n] == pytest.approx(1.0)
    for n in ("y[c]", "z[c]"):  # x[c] is in their normaliser: 1.25^(-1/2)
        assert rel[n] == pytest.approx(1.25 ** (-1 / 2))
    assert normalising_groups(list(now)) == [
        (["a", "b", "c"],) * 2,
        (["x[c]", "y[c]", "z[c]"],) * 2,
    ]


def test_a_tier_too_small_to_normalise_itself_is_normalised_by_every_entry():
    base = _cpu(a=1e-3, b=2e-4, c=5e-3, **{"x[c]": 2e-5, "y[c]": 4e-5})
    now = _cpu(a=1e-3, b=2e-4, c=5e-3, **{"x[c]": 1.25 * 2e-5, "y[c]": 4e-5})
    rel = relative_ratios(now, base)
    assert rel["x[c]"] == pytest.approx(1.25)  # against a, b, c and y[c]
    assert rel["a"] == pytest.approx(1.0)  # the numpy tier normalises itself
    assert normalising_groups(list(now))[1] == (["x[c]", "y[c]"], list(now))


def test_relative_ratios_form_the_ratio_within_each_process():
    """Several measuring processes: a process that ran on a slower machine slows all of its
    entries alike and changes no relative time; the median over processes drops one process
    whose reading of one entry is off."""
    base = _cpu(a=1e-3, b=2e-4, c=5e-3, d=1e-4)
    # process 2 ran 1.5x slower throughout, process 3 read b 1.4x high; b is 1.25x slower
    speed, b_off = (1.0, 1.5, 1.0), (1.0, 1.0, 1.4)
    now = _cpu(
        a=tuple(1e-3 * s for s in speed),
        b=tuple(1.25 * 2e-4 * s * o for s, o in zip(speed, b_off, strict=True)),
        c=tuple(5e-3 * s for s in speed),
        d=tuple(1e-4 * s for s in speed),
    )
    rel = relative_ratios(now, base)
    assert rel["b"] == pytest.approx(1.25)
    assert rel["a"] == pytest.approx(1.25 ** (-1 / 3))
    # the medians of the raw times instead would mix processes: b's median is not 1.25x
    assert now["b"].step_cpu_s / base["b"].step_cpu_s != pytest.approx(1.25)


def _state(cal: float, **times) -> dict[str, BaselineEntry]:
    """Entries measured in a machine state whose calibration unit took ``cal`` seconds."""
    return {
        n: dataclasses.replace(e, calibration_median_s=cal, norm_time_median=e.step_cpu_s / cal)
        for n, e in _cpu(**times).items()
    }


def _write(path, states, env=None):
    from mpc_bench.store import atomic

    path.write_text(json.dumps(baseline_data(states, env or atomic.environment())))
    return path


TIMES = {"a": 1e-3, "b": 2e-4, "c": 5e-3, "d": 1e-4}


def test_the_run_is_compared_with_the_nearest_machine_state(tmp_path):
    """Two states, the second 1.7x slower by the calibration units and not alike for every
    entry; a run in the slow state is judged against the slow state."""
    fast = _state(2.5e-4, **TIMES)
    slow = _state(4.25e-4, a=1.7e-3, b=2.2 * 2e-4, c=1.5 * 5e-3, d=1.7e-4)
    base = load_baseline(_write(tmp_path / "b.json", [fast, slow]))
    assert len(base.states) == 2 and base.states[1]["b"].step_cpu_s == pytest.approx(4.4e-4)
    assert nearest_state(_state(4.0e-4, **TIMES), base) == 1
    assert nearest_state(_state(2.7e-4, **TIMES), base) == 0
    assert state_offset(_state(5e-4, **TIMES), fast) == pytest.approx(math.log(2.0))


def test_add_state_and_judge_saved_measurements(tmp_path, capsys):
    fast = _state(2.5e-4, **TIMES)
    slow = _state(4.25e-4, a=1.7e-3, b=2.2 * 2e-4, c=1.5 * 5e-3, d=1.7e-4)
    path = _write(tmp_path / "baseline.json", [fast])
    slow_file = _write(tmp_path / "slow.json", [slow])
    assert main(["regress", "--baseline", str(path), "--add-state", str(slow_file)]) == 0
    assert "2 states" in capsys.readouterr().out
    assert len(load_baseline(path).states) == 2
    # a run in the slow state, unchanged: judged against the slow state, it passes
    run = _write(tmp_path / "run.json", [_state(4.3e-4, a=1.7e-3, b=4.4e-4, c=7.5e-3, d=1.7e-4)])
    assert main(["regress", "--baseline", str(path), "--measurement", str(run)]) == 0
    assert "baseline state 2 of 2" in capsys.readouterr().out
    # the same run judged against the fast state alone: b and c read far off
    only_fast = _write(tmp_path / "fast.json", [fast])
    assert main(["regress", "--baseline", str(only_fast), "--measurement", str(run)]) == 1
    # b slowed 1.3x in the slow state: caught against the slow state
    slowed = _write(
        tmp_path / "slowed.json", [_state(4.3e-4, a=1.7e-3, b=1.3 * 4.4e-4, c=7.5e-3, d=1.7e-4)]
    )
    assert main(["regress", "--baseline", str(path), "--measurement", str(slowed)]) == 1
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("b "))
    assert "relative to the other entries" in line


@pytest.mark.parametrize("flag", ["--measurement", "--add-state"])
def test_a_missing_saved_run_is_one_line_naming_it(tmp_path, capsys, flag):
    path = _write(tmp_path / "baseline.json", [_state(2.5e-4, **TIMES)])
    assert main(["regress", "--baseline", str(path), flag, str(tmp_path / "nope.json")]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert "measurement" in err and "--update --baseline FILE" in err


def test_add_state_refuses_other_code_or_entries(tmp_path, capsys):
    fast = _state(2.5e-4, **TIMES)
    path = _write(tmp_path / "baseline.json", [fast])
    other = {n: dataclasses.replace(e, iterations=e.iterations + 1) for n, e in fast.items()}
    for bad in ({"a": fast["a"], "b": fast["b"]}, other):
        f = _write(tmp_path / "bad.json", [bad])
        assert main(["regress", "--baseline", str(path), "--add-state", str(f)]) == 1
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert len(load_baseline(path).states) == 1  # the baseline is unchanged
    rc = main(["regress", "--baseline", str(path), "--add-state", str(path), "--update"])
    assert rc == 2


def test_combine_runs_takes_medians_and_flags_differing_figures():
    (e,) = _cpu(a=1e-3).values()
    runs = [
        {"a": dataclasses.replace(e, step_cpu_s=t, step_cpu_runs_s=(t,), norm_time_median=t * 1e3)}
        for t in (3e-3, 1e-3, 2e-3)
    ]
    out, differ = combine_runs(runs)
    assert out["a"].step_cpu_runs_s == (3e-3, 1e-3, 2e-3) and differ == []
    assert out["a"].step_cpu_s == 2e-3 and out["a"].norm_time_median == pytest.approx(2.0)
    assert out["a"].timed_steps == 3 * e.timed_steps
    runs[2]["a"] = dataclasses.replace(runs[2]["a"], iterations=e.iterations + 1)
    assert combine_runs(runs)[1] == ["a"]


def test_processes_must_be_at_least_one(baseline, capsys):
    argv = ["regress", "--baseline", str(baseline), "--controllers", "pmp", "--processes", "0"]
    assert main(argv) == 2
    assert "--processes" in capsys.readouterr().err


def test_parse_slowdown():
    assert parse_slowdown("pmp=0.002, ipopt=0") == {
        "pmp": Slowdown(seconds=0.002),
        "ipopt": Slowdown(seconds=0.0),
    }
    assert parse_slowdown("sqp=x1.25") == {"sqp": Slowdown(factor=1.25)}
    assert parse_slowdown("") == {}
    for bad in ("pmp=fast", "pmp=x0.5", "pmp=-1", "pmp"):
        with pytest.raises(ConfigError):
            parse_slowdown(bad)


def test_compiled_entries():
    assert split_entry("pmp[c]") == ("pmp", {"backend": "c"})
    assert split_entry("sqp-rti") == ("sqp-rti", {})
    names = gate_entries()
    assert {"pmp[c]", "sqp[c]", "sqp-rti[c]"} <= set(names)
    assert "ipopt[c]" not in names
    with pytest.raises(ConfigError):
        select("ipopt[c]")


@needs_cc
def test_default_selection_has_the_compiled_tier():
    chosen = select(None)
    assert "pmp" in chosen and "pmp[c]" in chosen


@needs_cc
@pytest.mark.slow
def test_compiled_slowdown_fails_the_gate(tmp_path, monkeypatch, capsys, no_bands):
    # the compiled pmp step takes ~0.01-0.02 ms here (0.1 ms on a slow machine); +0.4 ms of
    # busy-wait is ~20-40× it (4× on the slow one), far above the 1.5× threshold
    path = tmp_path / "baseline.json"
    assert gate("--update", "--baseline", str(path), "--controllers", "pmp[c]") == 0
    monkeypatch.setenv(SLOWDOWN_ENV, "pmp[c]=0.0004")
    assert gate("--baseline", str(path), "--controllers", "pmp[c]") == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "norm_time_median" in out


@pytest.mark.slow
def test_cross_normalised_check_catches_one_slowed_entry(tmp_path, monkeypatch, capsys, no_bands):
    """Three interleaved entries; pmp made 2x slower (CPU burnt in proportion to its own step)
    fails the cross-normalised check while the others pass it."""
    path = tmp_path / "baseline.json"
    trio = "pmp,sqp-rti,pf"
    assert gate("--update", "--baseline", str(path), "--controllers", trio) == 0
    monkeypatch.setenv(SLOWDOWN_ENV, "pmp=x2")
    assert gate("--baseline", str(path), "--controllers", trio) == 1
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln[:1].isalpha()}
    assert "relative to the other entries" in lines["pmp"]
    assert "relative to the other entries" not in lines["pf"]


def test_calibrated_check_needs_the_baselines_blas_kernels():
    """The calibration unit is a BLAS kernel: its speed relative to the controllers moves with
    the kernels, so a baseline on other kernels is not judged by it."""
    from mpc_bench.jobs.regress import same_kernels

    own = {"kernels": {"blas_coretype": "SkylakeX", "openblas_coretype_env": None}}
    forced = {"kernels": {"blas_coretype": "Prescott", "openblas_coretype_env": "Prescott"}}
    assert same_kernels(own, own) and not same_kernels(own, forced)
    assert same_kernels(forced, forced)
    # a baseline from before the kernels were recorded: measured on the CPU's own choice
    assert same_kernels({}, own) and not same_kernels({}, forced)


# ----------------------------------------------------------------------------- consistency
def _consistent(**kw) -> BaselineEntry:
    """An entry of three measuring processes whose derived figures agree with their runs."""
    runs, cals = (1.0e-3, 1.2e-3, 1.1e-3), (2.0e-4, 2.2e-4, 2.1e-4)
    e = BaselineEntry(
        norm_time_median=sorted(s / c for s, c in zip(runs, cals, strict=True))[1],
        step_cpu_s=1.1e-3,
        step_cpu_runs_s=runs,
        step_median_s=1.2e-3,
        calibration_median_s=2.1e-4,
        calibration_runs_s=cals,
        timed_steps=2100,
        iterations=5000,
        closed_loop_cost=2.0e5,
        reach_times_s=(1.5, None),
        success=False,
        cost_band=(1.5e5, 3.0e5),
        reach_band_s=(1.4, 1.7, 2.0, None),
    )
    return dataclasses.replace(e, **kw)


def _old_style(**kw) -> BaselineEntry:
    """An entry as baselines written before ``calibration_runs_s`` hold it."""
    e = _consistent(calibration_runs_s=())
    kw.setdefault("norm_time_median", e.step_cpu_s / e.calibration_median_s)
    return dataclasses.replace(e, **kw)


#: (case, entry, words of the one line): a baseline no measurement can have written
CONSISTENCY_CASES = [
    ("norm_not_the_median_of_the_runs", _consistent(norm_time_median=5.3), "norm_time_median"),
    ("norm_off_the_medians_ratio", _old_style(norm_time_median=5.24 * 1.5), "disagrees"),
    ("step_cpu_not_the_median", _consistent(step_cpu_s=1.0e-3), "step_cpu_s"),
    ("calibration_not_the_median", _consistent(calibration_median_s=2.0e-4), "calibration"),
    ("calibration_runs_count", _consistent(calibration_runs_s=(2e-4, 2.1e-4)), "runs"),
    ("cost_outside_own_band", _consistent(closed_loop_cost=4.0e5), "cost_band"),
    ("reach_outside_own_band", _consistent(reach_times_s=(1.9, None)), "reach_band_s"),
    ("reach_band_wrong_length", _consistent(reach_band_s=(1.4, 1.7)), "reach_band_s"),
    ("reached_where_band_says_never", _consistent(reach_band_s=(1.4, 1.7, 2.0, 2.5)), "reach"),
    ("reach_band_without_cost_band", _consistent(cost_band=()), "cost_band"),
    ("band_upside_down", _consistent(cost_band=(3.0e5, 1.5e5)), "cost_band"),
    ("absurd_norm_time", _consistent(norm_time_median=1e300), "norm_time_median"),
    ("tiny_norm_time", _consistent(norm_time_median=1e-300), "norm_time_median"),
    ("absurd_step_time", _old_style(step_cpu_s=1e300, step_cpu_runs_s=(1e300,)), "step_cpu_s"),
    ("absurd_step_median", _consistent(step_median_s=1e5), "step_median_s"),
    ("negative_calibration_run", _consistent(calibration_runs_s=(2e-4, -2.1e-4, 2.2e-4)), "calib"),
    ("absurd_cost", _consistent(closed_loop_cost=1e300, cost_band=()), "closed_loop_cost"),
    ("absurd_iterations", _consistent(iterations=10**15), "iterations"),
    ("absurd_reach_time", _consistent(reach_times_s=(1e9, None)), "reach_times_s"),
]  # fmt: skip


def _file(path, entries, env=None):
    from mpc_bench.store import atomic

    data = baseline_data([entries], atomic.environment() if env is None else env)
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "entry,words", [c[1:] for c in CONSISTENCY_CASES], ids=[c[0] for c in CONSISTENCY_CASES]
)
def test_an_inconsistent_or_implausible_baseline_fails_closed(tmp_path, capsys, entry, words):
    assert load_baseline(_file(tmp_path / "ok.json", {"pmp": _consistent()})).controllers
    path = _file(tmp_path / "baseline.json", {"pmp": entry})
    assert gate("--baseline", str(path), "--controllers", "pmp") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(path) in line and "controllers.pmp" in line and words in line, line
    assert "Traceback" not in line
    # the same entry in a saved measurement is refused alike
    run = _file(tmp_path / "run.json", {"pmp": entry})
    ok = _file(tmp_path / "base.json", {"pmp": _consistent()})
    assert main(["regress", "--baseline", str(ok), "--measurement", str(run)]) == 2
    assert "measurement" in capsys.readouterr().err


def test_the_committed_baseline_is_consistent():
    """The committed baseline passes every consistency and plausibility check (with the
    10 % tolerance of an entry without per-process calibration times)."""
    from pathlib import Path

    from mpc_bench.jobs.regress import consistency_problems

    path = Path(__file__).parents[1] / "results" / "baseline.json"
    base = load_baseline(path)
    for state in base.states:
        for entry in state.values():
            assert consistency_problems(entry) == []


def test_a_measurement_keeps_what_its_normalised_time_is_derived_from():
    """combine_runs keeps each process's calibration time next to its step time, so that a
    baseline's norm_time_median can be recomputed exactly."""
    from mpc_bench.jobs.regress import consistency_problems

    (e,) = _cpu(a=1e-3).values()
    runs = [
        {
            "a": dataclasses.replace(
                e,
                step_cpu_s=t,
                step_cpu_runs_s=(t,),
                calibration_median_s=c,
                calibration_runs_s=(c,),
                norm_time_median=t / c,
            )
        }
        for t, c in ((3e-3, 1e-3), (1e-3, 0.9e-3), (2e-3, 1.1e-3))
    ]
    out, _ = combine_runs(runs)
    assert out["a"].calibration_runs_s == (1e-3, 0.9e-3, 1.1e-3)
    assert consistency_problems(out["a"]) == []
    assert consistency_problems(dataclasses.replace(out["a"], norm_time_median=2.2))


def test_a_measurement_lacking_a_baseline_entry_fails_naming_it(tmp_path, capsys):
    both = _state(2.5e-4, **TIMES)
    path = _write(tmp_path / "baseline.json", [both])
    run = _write(tmp_path / "run.json", [{n: e for n, e in both.items() if n != "c"}])
    assert main(["regress", "--baseline", str(path), "--measurement", str(run)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "no entry for c" in line and str(run) in line, line


@pytest.mark.parametrize(
    "env",
    [{}, {"cpu": "Some Other CPU"}, {"cores": 64}],
    ids=["cpu_missing", "other_cpu", "other_core_count"],
)
def test_the_calibrated_check_needs_the_baselines_cpu(tmp_path, capsys, env):
    """A baseline that does not name this CPU, or names another, is not held to the
    calibrated check (as it is not to the cross-normalised one): a run 3x slower by the
    calibrated measure passes on its figures, and the output says which checks were made."""
    from mpc_bench.jobs.regress import run_gate
    from mpc_bench.store import atomic

    here = atomic.environment()
    base_env = {**here, **env} if env else {k: v for k, v in here.items() if k != "cpu"}
    base = _state(2.5e-4, **TIMES)
    slow = {
        n: dataclasses.replace(
            e, norm_time_median=3 * e.norm_time_median, step_cpu_s=3 * e.step_cpu_s,
            step_cpu_runs_s=(3 * e.step_cpu_s,),
        )
        for n, e in base.items()
    }  # fmt: skip
    path = _write(tmp_path / "baseline.json", [base], base_env)
    run = _write(tmp_path / "run.json", [slow], here)
    res = run_gate(list(TIMES), path, 1.5, measurement=run)
    assert not res.calibrated and not res.relative and not res.failed
    # on this CPU the same run fails the calibrated check
    same = _write(tmp_path / "same.json", [base], here)
    res = run_gate(list(TIMES), same, 1.5, measurement=run)
    assert res.calibrated and res.failed
    assert main(["regress", "--baseline", str(path), "--measurement", str(run)]) == 0
    assert "the calibrated check was not made: the baseline was measured on another CPU" in (
        capsys.readouterr().out
    )


def _other_cpu(baseline, tmp_path, name="other_cpu.json", **change):
    """The fixture's baseline (pmp, this CPU) as if measured on another CPU, with the entry's
    fields in ``change`` replaced."""
    data = json.loads(baseline.read_text())
    data["environment"]["cpu"] = "Some Other CPU"
    data["controllers"]["pmp"].update(change)
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_against_another_cpus_baseline_only_the_figures_are_measured(baseline, tmp_path, capsys):
    """Neither timing check can be made against a baseline from another CPU, so the gate
    measures no time there: two processes side by side run the closed loops, whose figures
    decide (a changed figure still fails), and the output says the times were not measured."""
    from mpc_bench.jobs.regress import run_gate

    path = _other_cpu(baseline, tmp_path)
    res = run_gate(["pmp"], path, 1.5, processes=2)
    e = res.now["pmp"]
    assert not res.timed and not res.calibrated and res.relative == {} and res.state is None
    assert e.timed_steps == 0 and math.isnan(e.norm_time_median) and e.step_cpu_runs_s == ()
    assert not res.failed and res.problems == {"pmp": []}
    assert res.baseline_cpu == "Some Other CPU, 2 cores"
    # the figures are the ones a timed measurement gives (the baseline's own)
    base = load_baseline(baseline).controllers["pmp"]
    assert (e.iterations, e.closed_loop_cost) == (base.iterations, base.closed_loop_cost)
    moved = _other_cpu(baseline, tmp_path, "moved.json", iterations=base.iterations + 500)
    assert gate("--baseline", str(moved), "--controllers", "pmp") == 1
    out = capsys.readouterr().out
    assert "iterations" in out and "the step times were not measured" in out
    assert "Some Other CPU" in out


def test_time_anyway_times_against_another_cpus_baseline_without_judging(baseline, tmp_path):
    from mpc_bench.jobs.regress import run_gate

    path = _other_cpu(baseline, tmp_path)
    res = run_gate(["pmp"], path, 1.5, processes=1, time_anyway=True)
    e = res.now["pmp"]
    assert res.timed and not res.calibrated and res.relative == {}
    assert e.timed_steps > 0 and e.norm_time_median > 0 and not res.failed


@pytest.mark.parametrize(
    "argv",
    [
        ["--time-anyway", "--update"],
        ["--time-anyway", "--add-state", "x.json"],
        ["--time-anyway", "--counter", "instructions"],
    ],
)
def test_time_anyway_outside_a_measuring_time_gate_is_one_line_exit_2(argv, tmp_path, capsys):
    assert main(["regress", "--baseline", str(tmp_path / "b.json"), *argv]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--time-anyway" in line
