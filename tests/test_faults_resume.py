"""Fault injection on ``--resume``: a cell is reused only with its current inputs, and only
when its files are as valid as a fresh run's.

Two tables, so that the cases can be counted (docs/faults.md): :data:`CHANGED_CASES`, inputs
changed since the cell ran (it reruns, and the command line says how many and what changed),
and :data:`INVALID_CASES`, files doctored into values no run writes (the cell reruns, one line
says why, and the doctored value never reaches results.csv).
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import pytest

from mpc_bench.cli import main

sys.path.insert(0, str(Path(__file__).parent))
from conftest import TINY_SCENARIO  # noqa: E402

pytestmark = pytest.mark.usefixtures("figures_not_drawn")


def _bench_argv(scenario, out, *extra):
    return ["bench", "--scenarios", str(scenario), "--controllers", "pf", "--out", str(out),
            "--no-progress", "--gap-every", "0", "--jobs", "1", "--backends", "numpy",
            *extra]  # fmt: skip


ROBOT_TOML = """name = "cob3-file"
positions = [[0.235, 0.185], [-0.235, 0.185], [-0.235, -0.185], [0.235, -0.185]]
wheel_radius = 0.075
steer_offset = 0.022
steer_drive_coupling = 0.5
steer_rate_max = 10.0
steer_acc_max = 40.0
drive_rate_max = 12.267
drive_acc_max = 25.6
d_max = 0.29908
"""


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    """One finished bench of one short pf cell, on a scenario with its own robot file."""
    d = tmp_path_factory.mktemp("resume")
    (d / "robot.toml").write_text(ROBOT_TOML)
    text = TINY_SCENARIO.replace('robot = "cob3"', f'robot = "{d / "robot.toml"}"')
    assert text != TINY_SCENARIO
    (d / "tiny.toml").write_text(text)
    assert main(_bench_argv(d / "tiny.toml", d / "out")) == 0
    return d


@pytest.fixture()
def copy(bench_dir, tmp_path):
    """A private copy of the bench: its scenario and result folder (the robot file stays the
    module's, unedited: a scenario names its robot file by its path)."""
    shutil.copy(bench_dir / "tiny.toml", tmp_path / "tiny.toml")
    shutil.copytree(bench_dir / "out", tmp_path / "out")
    return tmp_path


def _resume(d: Path, capsys) -> str:
    capsys.readouterr()
    assert main(_bench_argv(d / "tiny.toml", d / "out", "--resume")) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _run_json(d: Path) -> Path:
    return d / "out" / "runs" / "tiny__pf" / "run.json"


def _trace(d: Path) -> Path:
    return d / "out" / "runs" / "tiny__pf" / "trace.csv"


def _edit_json(d: Path, fn) -> None:
    p = _run_json(d)
    data = json.loads(p.read_text())
    fn(data)
    p.write_text(json.dumps(data))


def _results(d: Path) -> dict[str, str]:
    with (d / "out" / "results.csv").open() as f:
        return {r["metric"]: r["value"] for r in csv.DictReader(f)}


# ----------------------------------------------------------------------------- changed inputs
def _edit_scenario(d: Path) -> None:
    p = d / "tiny.toml"
    text = p.read_text()
    assert "rho = 0.3\nphi = 0.0" in text
    p.write_text(text.replace("rho = 0.3\nphi = 0.0", "rho = 0.1\nphi = 0.2", 1))


def _set_input(key, value):
    def edit(d: Path) -> None:
        _edit_json(d, lambda data: data["inputs"].__setitem__(key, value))

    return edit


def _drop_inputs(d: Path) -> None:  # a record written before the inputs were kept
    _edit_json(d, lambda data: data.pop("inputs"))


#: (case, change, what the line names)
CHANGED_CASES = [
    ("scenario_initial_state_edited", _edit_scenario, "scenario"),
    ("other_package_version", _set_input("version", "0.0.1"), "version"),
    ("other_controller_code", _set_input("code", "0" * 64), "code"),
    ("other_settings_hash", _set_input("settings", "0" * 64), "settings"),
    ("record_without_inputs", _drop_inputs, "scenario"),
]


@pytest.mark.parametrize(
    "change,what", [c[1:] for c in CHANGED_CASES], ids=[c[0] for c in CHANGED_CASES]
)
def test_changed_inputs_rerun_the_cell(copy, capsys, change, what):
    before = json.loads(_run_json(copy).read_text())
    change(copy)
    err = _resume(copy, capsys)
    assert "(1 to run, 0 resumed)" in err
    (line,) = [ln for ln in err.splitlines() if "because their inputs changed" in ln]
    assert line.startswith("bench: 1 cell(s) rerun") and what in line, line
    after = json.loads(_run_json(copy).read_text())
    assert after["inputs"]["version"] and after["environment"]["date"] != ""
    # the rerun cell is what results.csv reports, and a second resume reuses it
    assert float(_results(copy)["r_min"]) == pytest.approx(after["metrics"]["r_min"])
    if change is _edit_scenario:
        assert after["scenario_def"]["initial"] != before["scenario_def"]["initial"]
        assert after["inputs"]["scenario"] != before["inputs"]["scenario"]
    assert "(0 to run, 1 resumed)" in _resume(copy, capsys)


def test_an_edited_robot_file_reruns_the_cell(tmp_path, capsys):
    """The robot file is an input of its own: an edited one reruns the cell, naming it."""
    (tmp_path / "robot.toml").write_text(ROBOT_TOML)
    text = TINY_SCENARIO.replace('robot = "cob3"', f'robot = "{tmp_path / "robot.toml"}"')
    (tmp_path / "tiny.toml").write_text(text)
    assert main(_bench_argv(tmp_path / "tiny.toml", tmp_path / "out")) == 0
    p = tmp_path / "robot.toml"
    p.write_text(p.read_text().replace("steer_rate_max = 10.0", "steer_rate_max = 8.0"))
    err = _resume(tmp_path, capsys)
    assert "(1 to run, 0 resumed)" in err
    assert "bench: 1 cell(s) rerun because their inputs changed (robot)" in err
    assert json.loads(_run_json(tmp_path).read_text())["robot"]["steer_rate_max"] == 8.0


def test_unchanged_inputs_are_reused(copy, capsys):
    before = _run_json(copy).read_bytes()
    err = _resume(copy, capsys)
    assert "(0 to run, 1 resumed)" in err and "inputs changed" not in err
    assert "rerunning" not in err
    assert _run_json(copy).read_bytes() == before


def test_the_code_input_follows_the_tier_files(tmp_path):
    """The ``code`` hash changes with any file of the tier, and the compiled tier's covers
    the generators of its C source, which the numpy tier's does not."""
    from mpc_bench.jobs import inputs

    root = tmp_path / "pkg"
    for folder in ("controllers", "model", "codegen"):
        shutil.copytree(inputs.ROOT / folder, root / folder)
    numpy_h, c_h = inputs.code_digest("numpy", root), inputs.code_digest("c", root)
    assert numpy_h != c_h
    assert inputs.code_digest("numpy", root) == numpy_h  # deterministic
    gen = root / "codegen" / "pmp_step.py"
    gen.write_text(gen.read_text() + "\n# edited\n")
    assert inputs.code_digest("c", root) != c_h
    assert inputs.code_digest("numpy", root) == numpy_h
    ctrl = root / "controllers" / "pf.py"
    ctrl.write_text(ctrl.read_text() + "\n# edited\n")
    assert inputs.code_digest("numpy", root) != numpy_h


def test_a_run_records_its_current_inputs(copy):
    from mpc_bench import __version__
    from mpc_bench.jobs import inputs

    rec = json.loads(_run_json(copy).read_text())
    assert rec["inputs"]["version"] == __version__
    assert rec["inputs"]["code"] == inputs.code_digest("numpy")
    content = {k: v for k, v in rec["scenario_def"].items() if k != "path"}
    assert rec["inputs"]["scenario"] == inputs.digest(content)
    assert rec["inputs"]["robot"] == inputs.digest(rec["robot"])


@pytest.mark.slow
def test_tune_resume_reruns_a_cell_whose_scenario_changed(copy, capsys):
    out = copy / "tune"
    argv = ["tune", "--K", "0.065", "--scenario", str(copy / "tiny.toml"),
            "--gap-every", "0", "--jobs", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    _edit_scenario(copy)
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    err = capsys.readouterr().err
    assert "1 run in" in err and "rerun because their inputs changed (scenario)" in err


# ----------------------------------------------------------------------------- invalid files
def _trace_cell(column, value, row=3):
    def edit(d: Path) -> None:
        p = _trace(d)
        lines = p.read_text().splitlines(keepends=True)
        header = lines[0].rstrip("\n").split(",")
        cells = lines[row].rstrip("\n").split(",")
        cells[header.index(column)] = value
        lines[row] = ",".join(cells) + "\n"
        p.write_text("".join(lines))

    return edit


def _metric_text(name, literal):
    """run.json with ``metrics.<name>`` set to a JSON-like literal (NaN, Infinity, -5.0)."""

    def edit(d: Path) -> None:
        p = _run_json(d)
        data = json.loads(p.read_text())
        data["metrics"][name] = "@@"
        p.write_text(json.dumps(data).replace('"@@"', literal))

    return edit


def _set_field(fn):
    return lambda d: _edit_json(d, fn)


def _trace_elsewhere(d: Path) -> None:
    """trace.csv a symbolic link to a copy outside the cell's folder (another cell's)."""
    other = d / "out" / "runs" / "other__pf"
    other.mkdir()
    shutil.copy(_trace(d), other / "trace.csv")
    _trace(d).unlink()
    _trace(d).symlink_to(other / "trace.csv")


def _counts(data):
    data["status_counts"] = {"ok": data["n_steps"] - 1, "excellent": 1}


def _counts_short(data):
    data["status_counts"] = {"ok": data["n_steps"] - 1}


#: (case, damage, words of the line; the results.csv metric that must not take the doctored
#: value, with it)
INVALID_CASES = [
    ("trace_wall_time_nan", _trace_cell("wall_time_s", "nan"), "wall_time_s", None),
    ("trace_wall_time_inf", _trace_cell("wall_time_s", "inf"), "wall_time_s", None),
    ("trace_wall_time_negative", _trace_cell("wall_time_s", "-0.5"), "wall_time_s", None),
    ("trace_cpu_time_negative", _trace_cell("cpu_time_s", "-1e-3"), "cpu_time_s", None),
    ("trace_solver_time_inf", _trace_cell("solver_time_s", "inf"), "solver_time_s", None),
    ("trace_unknown_status", _trace_cell("status", "great"), "status", None),
    ("json_nan_time", _metric_text("time_p50_s", "NaN"), "NaN", ("time_p50_s", "nan")),
    ("json_infinity_r_min", _metric_text("r_min", "Infinity"), "Infinity", ("r_min", "inf")),
    ("json_negative_time", _metric_text("time_p50_s", "-5.0"), "time_p50_s",
     ("time_p50_s", "-5.0")),
    ("json_negative_r_min", _metric_text("r_min", "-5.0"), "r_min", ("r_min", "-5.0")),
    ("json_negative_count", _metric_text("deadline_misses", "-5"), "deadline_misses",
     ("deadline_misses", "-5.0")),
    ("json_unknown_status", _set_field(_counts), "excellent", None),
    ("json_counts_not_n_steps", _set_field(_counts_short), "status_counts", None),
    ("json_trace_csv_up", _set_field(lambda d: d.update(trace_csv="../other__pf/trace.csv")),
     "trace_csv", None),
    ("json_trace_csv_absolute", _set_field(lambda d: d.update(trace_csv="/etc/passwd")),
     "trace_csv", None),
    ("trace_symlink_out_of_folder", _trace_elsewhere, "leads out of the cell's folder", None),
]  # fmt: skip


@pytest.mark.parametrize(
    "damage,words,metric", [c[1:] for c in INVALID_CASES], ids=[c[0] for c in INVALID_CASES]
)
def test_an_invalid_cell_is_rerun_with_one_line(copy, capsys, damage, words, metric):
    damage(copy)
    err = _resume(copy, capsys)
    assert "(1 to run, 0 resumed)" in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("bench: rerunning")]
    assert "tiny__pf" in line and words in line, line
    if metric is not None:
        name, bad = metric
        assert float(_results(copy)[name]) != float(bad)
    # rerun whole: the next resume keeps it, and report.md was written from it
    assert "(0 to run, 1 resumed)" in _resume(copy, capsys)
    assert not _trace(copy).is_symlink()


def test_a_negative_wall_time_no_longer_stops_later_resumes(copy, capsys):
    """A negative step time used to make every later resume exit 2 naming no file and leave
    report.md stale: it now reruns the cell and rewrites the report."""
    report = copy / "out" / "report.md"
    report.write_text("stale\n")
    _trace_cell("wall_time_s", "-1.0")(copy)
    _resume(copy, capsys)
    assert report.read_text() != "stale\n"
    assert "(0 to run, 1 resumed)" in _resume(copy, capsys)


@pytest.mark.parametrize(
    "damage,words", [c[1:3] for c in INVALID_CASES if c[0].startswith("json_")],
    ids=[c[0] for c in INVALID_CASES if c[0].startswith("json_")],
)  # fmt: skip
def test_an_invalid_record_is_one_line_in_compare(copy, capsys, damage, words):
    damage(copy)
    capsys.readouterr()
    assert main(["compare", str(copy / "out")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "run.json" in err[0] and words in err[0], err


def test_resume_removes_stale_temporary_files(copy, capsys):
    stale = [
        copy / "out" / ".results.csv.x1y2.tmp",
        copy / "out" / "runs" / "tiny__pf" / ".trace.csv.k9z.tmp",
    ]
    for p in stale:
        p.write_text("half")
    keep = copy / "out" / "notes.tmp"  # not one of ours (no leading dot): left alone
    keep.write_text("mine")
    err = _resume(copy, capsys)
    assert "removed 2 stale temporary file(s)" in err
    assert not any(p.exists() for p in stale) and keep.exists()
    assert "(0 to run, 1 resumed)" in err
