"""Fault injection: damaged files, bad baselines, unwritable outputs, bad settings, dead workers.

Every case ends in one of two ways: one line on stderr without a traceback and exit status 2
(or 1 where the regression gate fails), or a failure recorded in the results.  The cases are
listed in tables so that they can be counted (docs/faults.md).
"""

from __future__ import annotations

import json
import math

import pytest

from mpc_bench.cli import main
from mpc_bench.jobs.regress import SCHEMA, workload


def one_line(capsys) -> str:
    """The single stderr line of a command that failed (asserts there is exactly one)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("mpc-bench"), lines[0]
    return lines[0]


# ----------------------------------------------------------------------------- baseline
def _entry(**kw):
    e = {
        "norm_time_median": 10.0,
        "step_cpu_s": 1e-3,
        "step_cpu_runs_s": [1e-3],
        "step_median_s": 1e-3,
        "calibration_median_s": 1e-4,
        "timed_steps": 500,
        "iterations": 5000,
        "closed_loop_cost": 1e5,
        "reach_times_s": [1.0, None],
        "success": True,
    }
    e.update(kw)
    return e


def _baseline(**kw):
    d = {"schema": SCHEMA, "workload": workload(), "environment": {}, "controllers": {}}
    d["controllers"]["pmp"] = _entry()
    d.update(kw)
    return d


def _with_entry(**kw):
    return _baseline(controllers={"pmp": _entry(**kw)})


#: (case, file text, exit status, words the one line must hold)
BASELINE_CASES = [
    ("nan_norm_time", json.dumps(_with_entry(norm_time_median=None)), 2, "norm_time_median"),
    ("negative_norm_time", json.dumps(_with_entry(norm_time_median=-1.0)), 2, "> 0"),
    ("no_process_runs", json.dumps(_with_entry(step_cpu_runs_s=[])), 2, "step_cpu_runs_s"),
    ("negative_run", json.dumps(_with_entry(step_cpu_runs_s=[1e-3, -1.0])), 2, "step_cpu_runs_s"),
    ("zero_norm_time", json.dumps(_with_entry(norm_time_median=0)), 2, "norm_time_median"),
    ("nan_calibration", json.dumps(_with_entry(calibration_median_s=None)), 2, "calibration"),
    ("string_number", json.dumps(_with_entry(iterations="many")), 2, "iterations"),
    ("bool_number", json.dumps(_with_entry(norm_time_median=True)), 2, "norm_time_median"),
    ("unknown_field", json.dumps(_with_entry(extra=1)), 2, "extra"),
    ("missing_field", json.dumps(_baseline(controllers={"pmp": {"success": True}})), 2, "missing"),
    ("other_workload", json.dumps(_baseline(workload={**workload(), "rounds": 3})), 2, "rounds"),
    (
        "no_workload",
        json.dumps({k: v for k, v in _baseline().items() if k != "workload"}),
        2,
        "workload",
    ),  # fmt: skip
    ("other_schema", json.dumps(_baseline(schema=SCHEMA + 1)), 2, "schema"),
    (
        "no_schema",
        json.dumps({k: v for k, v in _baseline().items() if k != "schema"}),
        2,
        "schema",
    ),  # fmt: skip
    ("json_list", "[]", 2, "object"),
    ("json_number", "3", 2, "object"),
    ("controllers_list", json.dumps(_baseline(controllers=[])), 2, "controllers"),
    ("entry_list", json.dumps(_baseline(controllers={"pmp": [1, 2]})), 2, "pmp"),
    ("truncated", json.dumps(_baseline())[:40], 2, "JSON"),
    ("not_utf8", b"\xff\xfe{".decode("latin-1"), 2, "UTF-8"),
    ("missing_entry", json.dumps(_baseline(controllers={"ipopt": _entry()})), 1, "no entry"),
]


@pytest.mark.parametrize(
    "text,status,words", [c[1:] for c in BASELINE_CASES], ids=[c[0] for c in BASELINE_CASES]
)
def test_bad_baseline_fails_closed(tmp_path, capsys, text, status, words):
    path = tmp_path / "baseline.json"
    if words == "UTF-8":
        path.write_bytes(b'{"schema": 1, "x": "\xff\xfe"}')
    else:
        path.write_text(text)
    rc = main(["regress", "--baseline", str(path), "--controllers", "pmp", "--processes", "1"])
    line = one_line(capsys)
    assert rc == status, line
    assert words in line and str(path) in line
    assert "regress --update" in line


def test_good_synthetic_baseline_loads(tmp_path):
    from mpc_bench.jobs.regress import load_baseline

    path = tmp_path / "baseline.json"
    path.write_text(json.dumps(_baseline()))
    b = load_baseline(path)
    assert b.controllers["pmp"].reach_times_s == (1.0, None)
    assert math.isfinite(b.controllers["pmp"].norm_time_median)


# ----------------------------------------------------------------------------- run files
def _bench_argv(scenario, out, *extra):
    return ["bench", "--scenarios", scenario, "--controllers", "pf", "--out", str(out),
            "--no-progress", "--gap-every", "0", "--jobs", "1", "--backends", "numpy",
            *extra]  # fmt: skip


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import TINY_SCENARIO

    d = tmp_path_factory.mktemp("faults")
    (d / "tiny.toml").write_text(TINY_SCENARIO)
    assert main(_bench_argv(str(d / "tiny.toml"), d / "out")) == 0
    return d


def _json_edit(fn):
    def edit(path):
        data = json.loads(path.read_text())
        path.write_text(json.dumps(fn(data)))

    return edit


def _set(data, dotted, value):
    *head, last = dotted.split(".")
    d = data
    for k in head:
        d = d[k]
    d[last] = value
    return data


def _cut(path, frac=0.5):
    b = path.read_bytes()
    path.write_bytes(b[: int(len(b) * frac)])


def _drop_rows(path, n=5):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-n]))


def _rename_column(path):
    text = path.read_text()
    path.write_text(text.replace("wall_time_s", "wall_time", 1))


def _non_numeric(path):
    lines = path.read_text().splitlines(keepends=True)
    header = lines[0].rstrip("\n").split(",")
    row = lines[3].rstrip("\n").split(",")
    row[header.index("wall_time_s")] = "fast"
    lines[3] = ",".join(row) + "\n"
    path.write_text("".join(lines))


#: (case, file, damage, words of the one line)
RUN_FILE_CASES = [
    ("json_list", "run.json", lambda p: p.write_text("[]"), "JSON object"),
    ("json_number", "run.json", lambda p: p.write_text("3"), "JSON object"),
    ("json_empty_object", "run.json", lambda p: p.write_text("{}"), "schema"),
    ("json_string_for_number", "run.json",
     _json_edit(lambda d: _set(d, "metrics.time_p50_s", "fast")), "time_p50_s"),
    ("json_other_schema", "run.json", _json_edit(lambda d: _set(d, "schema", 1)), "schema"),
    ("json_missing_field", "run.json",
     _json_edit(lambda d: {k: v for k, v in d.items() if k != "metrics"}), "metrics"),
    ("json_truncated", "run.json", _cut, "JSON"),
    ("json_not_utf8", "run.json", lambda p: p.write_bytes(b"\xff\xfe\x00{"), "JSON"),
    ("trace_cut_mid_file", "trace.csv", _cut, "trace.csv"),
    ("trace_missing_rows", "trace.csv", _drop_rows, "rows"),
    ("trace_wrong_header", "trace.csv", _rename_column, "wall_time_s"),
    ("trace_non_numeric", "trace.csv", _non_numeric, "not a number"),
    ("trace_empty", "trace.csv", lambda p: p.write_text(""), "trace.csv"),
    ("trace_not_utf8", "trace.csv", lambda p: p.write_bytes(b"t,status\n\xff\xfe\n"), "trace"),
]  # fmt: skip


def _damaged_copy(bench_dir, tmp_path, file, damage):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(bench_dir / "out", out)
    (run,) = (out / "runs").iterdir()
    damage(run / file)
    return out, run / file


@pytest.mark.parametrize(
    "file,damage,words", [c[1:] for c in RUN_FILE_CASES], ids=[c[0] for c in RUN_FILE_CASES]
)
def test_damaged_run_file_is_one_line_in_compare(bench_dir, tmp_path, capsys, file, damage, words):
    out, path = _damaged_copy(bench_dir, tmp_path, file, damage)
    rc = main(["compare", str(out)])
    line = one_line(capsys)
    assert rc == 2
    assert file in line and words in line, line


@pytest.mark.usefixtures("figures_not_drawn")
@pytest.mark.parametrize(
    "file,damage", [c[1:3] for c in RUN_FILE_CASES], ids=[c[0] for c in RUN_FILE_CASES]
)
def test_resume_reruns_a_damaged_cell(bench_dir, tmp_path, capsys, file, damage):
    out, _ = _damaged_copy(bench_dir, tmp_path, file, damage)
    assert main(_bench_argv(str(bench_dir / "tiny.toml"), out, "--resume")) == 0
    assert "(1 to run, 0 resumed)" in capsys.readouterr().err
    assert main(["compare", str(out)]) == 0  # the rerun cell reads back whole


@pytest.mark.usefixtures("figures_not_drawn")
def test_resume_keeps_an_intact_cell(bench_dir, tmp_path, capsys):
    out, _ = _damaged_copy(bench_dir, tmp_path, "run.json", lambda p: None)
    assert main(_bench_argv(str(bench_dir / "tiny.toml"), out, "--resume")) == 0
    assert "(0 to run, 1 resumed)" in capsys.readouterr().err


@pytest.mark.usefixtures("figures_not_drawn")
def test_tune_resume_reruns_a_cut_trace(bench_dir, tmp_path, capsys):
    out = tmp_path / "tune"
    argv = ["tune", "--K", "0.065", "--scenario", str(bench_dir / "tiny.toml"),
            "--gap-every", "0", "--jobs", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    (run,) = (out / "runs").iterdir()
    _drop_rows(run / "trace.csv")
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert "1 run in" in capsys.readouterr().err
    (run / "trace.csv").unlink()  # the committed sweep keeps only run.json: still finished
    assert main([*argv, "--resume"]) == 0
    assert "0 run in" in capsys.readouterr().err


# ----------------------------------------------------------------------------- OS errors
def _unwritable(kind, tmp_path, monkeypatch):
    """An output path that cannot be written, of the given kind."""
    import os

    f = tmp_path / "file.txt"
    f.write_text("x")
    if kind == "proc":
        return "/proc/mpc-bench-nope/out"
    if kind == "proc_root":
        return "/proc"
    if kind == "regular_file":
        return str(f)
    if kind == "under_file":
        return str(f / "out")
    assert kind == "read_only"  # root writes anywhere: the os.access check is what is tested
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m, **k: False if str(p) == str(ro) else real(p, m))
    return str(ro)


OUT_KINDS = ["proc", "proc_root", "regular_file", "under_file", "read_only"]


@pytest.mark.parametrize("kind", OUT_KINDS)
def test_bench_unwritable_out(bench_dir, tmp_path, monkeypatch, capsys, kind):
    out = _unwritable(kind, tmp_path, monkeypatch)
    rc = main(_bench_argv(str(bench_dir / "tiny.toml"), out))
    line = one_line(capsys)
    assert rc == 2 and "--out" in line and out in line
    if kind == "read_only":
        assert list((tmp_path / "ro").iterdir()) == []  # nothing half-written


@pytest.mark.parametrize("kind", ["proc", "regular_file", "read_only"])
def test_tune_unwritable_out(bench_dir, tmp_path, monkeypatch, capsys, kind):
    out = _unwritable(kind, tmp_path, monkeypatch)
    argv = ["tune", "--K", "0.065", "--scenario", str(bench_dir / "tiny.toml"),
            "--gap-every", "0", "--jobs", "1", "--no-progress", "--out", out]  # fmt: skip
    assert main(argv) == 2
    assert "--out" in one_line(capsys)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--scenario", "fig4_four_targets", "--controller", "pf", "--out", "/proc/x/y"],
        ["claims", "--scenarios", "fig4_four_targets", "--out", "/proc/x/claims.md"],
        ["plot", "landscape", "--out", "/proc/x/figures"],
    ],
    ids=["run", "claims", "plot"],
)
def test_other_commands_unwritable_out(capsys, argv):
    assert main(argv) == 2
    assert "--out" in one_line(capsys)


def _bad_bytes(tmp_path, name="bad.toml"):
    p = tmp_path / name
    p.write_bytes(b'description = "caf\xe9"\nduration = 1.0\n')  # latin-1, not UTF-8
    return p


def test_non_utf8_scenario_bench(tmp_path, capsys):
    p = _bad_bytes(tmp_path)
    rc = main(_bench_argv(str(p), tmp_path / "out"))
    line = one_line(capsys)
    assert rc == 2 and "UTF-8" in line and "bad.toml" in line
    assert not (tmp_path / "out").exists()  # refused before the output folder is made


def test_non_utf8_scenario_run(tmp_path, capsys):
    p = _bad_bytes(tmp_path)
    argv = ["run", "--scenario", str(p), "--controller", "pf", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "UTF-8" in one_line(capsys)


def test_non_utf8_robot(tmp_path, capsys):
    p = _bad_bytes(tmp_path, "robot.toml")
    assert main(["solve", "--controller", "pf", "--state", "0", "0", "0", "0",
                 "--target", "1", "0.5", "--robot", str(p)]) == 2  # fmt: skip
    line = one_line(capsys)
    assert "UTF-8" in line and "robot.toml" in line


def test_unreadable_scenario_a_folder(tmp_path, capsys):
    d = tmp_path / "folder.toml"
    d.mkdir()
    assert main(_bench_argv(str(d), tmp_path / "out")) == 2
    one_line(capsys)


# ----------------------------------------------------------------------------- settings
#: (case, argv after the command's fixed part, words of the one line)
SETTINGS_CASES = [
    ("plant_dt_above_dt", ["--set", "plant_dt=0.05"], "plant_dt"),
    ("delay_rounds_to_zero", ["--set", "delay=0.0001"], "delay"),
    ("trace_too_big", ["--set", "plant_dt=1e-9"], "GiB"),
]


@pytest.mark.parametrize(
    "extra,words", [c[1:] for c in SETTINGS_CASES], ids=[c[0] for c in SETTINGS_CASES]
)
@pytest.mark.parametrize("command", ["run", "bench"])
def test_contradictory_or_absurd_settings(bench_dir, tmp_path, capsys, command, extra, words):
    scen = str(bench_dir / "tiny.toml")
    out = tmp_path / "out"
    if command == "run":
        argv = ["run", "--scenario", scen, "--controller", "pf", "--out", str(out), *extra]
    else:
        argv = _bench_argv(scen, out, *extra)
    assert main(argv) == 2
    assert words in one_line(capsys)
    assert not (out / "runs").exists()  # refused before any cell ran


def test_solve_checks_settings_together(capsys):
    argv = ["solve", "--controller", "pmp", "--state", "0", "0", "0", "0",
            "--target", "1", "0.5", "--set", "plant_dt=0.05"]  # fmt: skip
    assert main(argv) == 2
    assert "plant_dt" in one_line(capsys)


def test_sim_refuses_plant_dt_above_dt(robot):
    from conftest import short_scenario

    from mpc_bench.errors import ConfigError
    from mpc_bench.sim.loop import ClosedLoop
    from mpc_bench.sim.settings import resolve

    with pytest.raises(ConfigError, match="plant_dt"):
        ClosedLoop(short_scenario(), robot, resolve({"plant_dt": 0.05}))


#: (case, tune argv part, words)
SIZE_CASES = [
    ("log_range_1e8", ["--K", "1e-3:1:log100000000"], "100,000,000"),
    ("lin_range_1e8", ["--K", "0.01:1:n100000000"], "100,000,000"),
    ("product_200k", ["--K", "1e-3:1:log1000", "--N", "1:200:n200"], "200,000"),
]


@pytest.mark.parametrize("extra,words", [c[1:] for c in SIZE_CASES], ids=[c[0] for c in SIZE_CASES])
def test_absurd_sweeps_fail_fast(bench_dir, tmp_path, capsys, extra, words):
    argv = ["tune", *extra, "--scenario", str(bench_dir / "tiny.toml"), "--jobs", "1",
            "--no-progress", "--out", str(tmp_path / "t")]  # fmt: skip
    assert main(argv) == 2
    line = one_line(capsys)
    assert words in line and "100,000" in line
    assert not (tmp_path / "t").exists()


def test_absurd_bench_matrix(monkeypatch):
    from mpc_bench import bench
    from mpc_bench.errors import ConfigError
    from mpc_bench.jobs import sweep

    monkeypatch.setattr(sweep, "MAX_CELLS", 1)
    spec = bench.BenchSpec(controllers=("pmp", "pf"), scenarios=bench.select_scenarios(None)[:1])
    with pytest.raises(ConfigError, match="2 cells"):
        bench.build_matrix(spec)


@pytest.mark.usefixtures("figures_not_drawn")
def test_unread_setting_is_a_warning(bench_dir, tmp_path, capsys):
    scen = str(bench_dir / "tiny.toml")
    argv = ["run", "--scenario", scen, "--controller", "pf", "--out", str(tmp_path),
            "--set", "qp_backend=osqp", "--set", "K=0.1"]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "qp_backend" in err and "K (pmp scope)" in err and "warning" in err
    # a bench over pmp and pf reads K (pmp): no warning for it
    assert main(_bench_argv(scen, tmp_path / "b", "--set", "K=0.1")) == 0
    assert "warning" in capsys.readouterr().err  # pf alone does not read K
    argv = _bench_argv(scen, tmp_path / "c", "--set", "K=0.1")
    argv[argv.index("pf")] = "pf,pmp"
    assert main(argv) == 0
    assert "warning" not in capsys.readouterr().err


# ----------------------------------------------------------------------------- dead worker
def test_bench_survives_a_killed_worker(bench_dir, tmp_path, monkeypatch, capsys):
    import csv

    from mpc_bench.jobs.executor import KILL_ENV

    out = tmp_path / "out"
    victim = "tiny__pf__b"
    monkeypatch.setenv(KILL_ENV, victim)
    argv = _bench_argv(str(bench_dir / "tiny.toml"), out, "--config", "a=K=0.065",
                       "--config", "b=K=0.07")  # fmt: skip
    argv[argv.index("pf")] = "pf,pmp"
    argv[argv.index("--jobs") + 1] = "2"
    assert main(argv) == 0
    capsys.readouterr()
    with (out / "results.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    failed = [r for r in rows if r["metric"] == "cell_failed"]
    assert len(failed) == 1, failed
    r = failed[0]
    assert (r["controller"], r["config"]) == ("pf", "b")
    assert "worker process died" in r["error"]
    ok = {(r["controller"], r["config"]) for r in rows if r["status"] == "ok"}
    assert ok == {("pf", "a"), ("pmp", "a"), ("pmp", "b")}
    assert (out / "report.md").is_file() and (out / "steps.csv").is_file()
    assert not (out / "runs" / victim / "run.json").exists()


@pytest.mark.skipif(
    not __import__("mpc_bench.codegen").codegen.compiler_status()[0], reason="no cc"
)
def test_baseline_without_compiled_entry_fails_closed(tmp_path, capsys):
    # a baseline from before the compiled tier was gated has no pmp[c]: fail, say how to add it
    path = tmp_path / "baseline.json"
    path.write_text(json.dumps(_baseline()))
    rc = main(
        ["regress", "--baseline", str(path), "--controllers", "pmp,pmp[c]", "--processes", "1"]
    )
    line = one_line(capsys)
    assert rc == 1, line
    assert "no entry for pmp[c]" in line and "regress --update --controllers pmp[c]" in line


@pytest.mark.slow
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_sigterm_ends_a_bench_like_ctrl_c(tmp_path, signame):
    """SIGTERM/SIGHUP (timeout, a CI cancel, docker stop) to a bench with worker processes: the
    finished cells are kept and the tables written, no temporary file is left, the exit status
    is 128 + the signal, and no process of its group outlives it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    argv = [sys.executable, "-m", "mpc_bench", "bench", "--scenarios", "paper"]
    argv += ["--controllers", "pmp,pf,sqp,ipopt", "--jobs", "2", "--gap-every", "5"]
    argv += ["--backends", "numpy", "--no-progress", "--out", str(out)]
    p = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list(out.glob("runs/*/run.json")) and time.monotonic() - t0 < 120:
        time.sleep(0.1)
    sig = getattr(signal, signame)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 128 + sig, err
    assert f"terminated by signal {int(sig)}" in err and "Traceback" not in err
    assert (out / "results.csv").is_file() and (out / "report.md").is_file()
    assert list(out.glob("runs/*/run.json")), "the finished cells are kept"
    assert not [f for f in out.rglob("*") if ".tmp" in f.name]
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:  # the workers and the resource tracker end too
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        pytest.fail("processes of the bench's group outlived it")
