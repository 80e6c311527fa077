"""`mpc-bench tune`: value lists, the table, outputs, divergence marks, resume, CLI errors, Dask."""

from __future__ import annotations

import builtins
import csv
import math
import re

import pytest

from mpc_bench import tune
from mpc_bench.cli import build_parser, main
from mpc_bench.cli import tune as cli_tune
from mpc_bench.errors import ConfigError
from mpc_bench.jobs import executor, sweep
from mpc_bench.report import tune_figures as tune_plots
from mpc_bench.store.results import ResultsStore


def _sweep(args):
    return sweep.build_sweep(cli_tune.spec_from_args(args))


def _argv(scenario, out, *extra):
    return ["tune", "--scenario", scenario, "--out", str(out), "--no-progress", *extra]


def _rows(out):
    with (out / "tune.csv").open(newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- value lists
def test_comma_list_is_typed_sorted_and_deduplicated():
    assert sweep.parse_values("K", "0.1,0.01,0.065,0.1") == [0.01, 0.065, 0.1]
    assert sweep.parse_values("N", "16,4,8") == [4, 8, 16]
    assert all(isinstance(v, int) for v in sweep.parse_values("iterations", "5,10.0"))
    assert sweep.parse_values("potential", "original,smoothed") == ["original", "smoothed"]


def test_linear_and_log_ranges():
    assert sweep.parse_values("K", "0.1:0.5:n5") == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    log = sweep.parse_values("K", "0.01:10:log4")
    assert log == pytest.approx([0.01, 0.1, 1.0, 10.0])
    assert len(sweep.parse_values("K", "0.01:10:log25")) == 25
    # the preset's range has 0.065 as its geometric midpoint: the paper value is on the grid
    assert 0.065 in sweep.parse_values("K", "0.0065:0.65:log9,0.065")
    assert sweep.parse_values("K", "0.0065:0.65:log9")[0] == 0.0065


def test_int_ranges_round_and_deduplicate():
    assert sweep.parse_values("N", "4:32:log4") == [4, 8, 16, 32]
    assert sweep.parse_values("N", "1:3:n5") == [1, 2, 3]


@pytest.mark.parametrize(
    ("key", "spec", "needle"),
    [
        ("K", "0,0.1", "must be > 0"),
        ("K", "-1:1:n3", "must be > 0"),
        ("K", "0:1:log3", "log range"),
        ("N", "0,4", "must be >= 1"),
        ("N", "4.5", "integer"),
        ("K", "abc", "must be a number"),
        ("K", "abc:1:n2", "not a number"),
        ("K", "0.1:1", "a:b:nN"),
        ("K", "0.1:1:x3", "a:b:nN"),
        ("K", "0.1:1:n0", "a:b:nN"),
        ("K", ",", "empty"),
        ("K", "nan", "finite"),
        ("potential", "a:b:n2", "names"),
        ("potential", "wiggly", "not one of"),
        ("nonsense", "1,2", "unknown setting"),
    ],
)
def test_bad_value_lists_are_one_line_config_errors(key, spec, needle):
    with pytest.raises(ConfigError) as exc:
        sweep.parse_values(key, spec)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


# ----------------------------------------------------------------------------- the table
def test_one_column_per_swept_setting_named_as_the_setting(scenario, tmp_path):
    args = build_parser().parse_args(
        _argv(scenario, tmp_path, "--K", "0.05,0.1", "--sweep", "mu=100,200", "--set", "r=0.1")
    )
    sw = _sweep(args)
    header = tune.table_header(sw)
    assert header[:2] == ["K", "mu"]
    assert header[2:6] == ["scenario", "controller", "member", "status"]
    assert {"gap_rel_median", "time_p99_s", "steer_rate_peak_cmd", "reach_times"} <= set(header)
    assert len(sw.cells) == 4
    names = {c.name for c in sw.cells}
    assert "tiny__pmp__K0.05_mu100.0" in names
    c = sw.cells[0]
    assert c.settings["r"] == 0.1 and c.settings["gap_every"] == sweep.TUNE_GAP_EVERY


def test_preset_default_is_the_documented_grid():
    args = build_parser().parse_args(["tune", "--preset", "default", "--N", "16"])
    sw = _sweep(args)
    assert sw.axes["N"] == [16]  # an explicit option overrides its part of the preset
    assert 0.065 in sw.axes["K"] and min(sw.axes["K"]) <= 0.0065
    assert max(sw.axes["K"]) >= 0.65 and sw.axes["iterations"] == [5, 10, 20]
    assert sw.scenarios == ["fig4_four_targets", "fig5_singular_passes"]
    assert sw.fixed["gap_every"] == 10


#: the tiny local sweep's axes: K = 50 makes pmp diverge
TINY_AXES = ("--K", "0.065,50", "--N", "4,8", "--iterations", "5")


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """(scenario path, output folder) of one local sweep over :data:`TINY_AXES` (``--jobs 1``),
    run once for the tests that read it: the local outputs and resume, and the Dask table
    compared with this local one.  A test that writes into it works on a copy."""
    from conftest import TINY_SCENARIO

    d = tmp_path_factory.mktemp("tune")
    scenario = d / "tiny.toml"
    scenario.write_text(TINY_SCENARIO)
    out = d / "local"
    assert main(_argv(str(scenario), out, *TINY_AXES, "--jobs", "1")) == 0
    return str(scenario), out


@pytest.mark.slow
def test_tiny_local_sweep_outputs_diverged_marks_and_resume(tiny_sweep, tmp_path, monkeypatch):
    import shutil

    scenario, local = tiny_sweep
    out = tmp_path / "out"
    shutil.copytree(local, out)  # the resume below rewrites its files
    argv = _argv(scenario, out, *TINY_AXES)
    rows = _rows(out)
    assert len(rows) == 4 and list(rows[0])[:3] == ["K", "N", "iterations"]
    assert all(r["status"] == "ok" for r in rows)
    by_k = {}
    for r in rows:
        by_k.setdefault(float(r["K"]), set()).add(r["diverged"])
        float(r["gap_rel_median"]), float(r["time_p99_s"]), float(r["closed_loop_cost"])
    assert by_k == {0.065: {"False"}, 50.0: {"True"}}  # K = 50 makes pmp diverge
    for stem in [h[1] for h in tune_plots.HEATMAPS] + ["pareto_time_p99_vs_gap"]:
        png = out / "figures" / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = re.sub(r" +", " ", (out / "summary.md").read_text())  # the renderer pads cells
    assert "## Divergence boundary in K" in text and "lowest gap median" in text
    assert "lowest gap p99" in text
    assert "| pmp | 4 | 5 | 50 | 0.065 |" in text
    assert (
        "Cheapest configuration (lowest p99 step time) with a gap p99 below 0.001: K = 0.065"
        in text
    )

    # the heatmaps mark exactly the diverged cells
    sw = _sweep(build_parser().parse_args([*argv, "--jobs", "1"]))
    assert tune.mark_resumed(sw, ResultsStore(out)) == len(sw.cells)
    table = [tune.cell_row(sw, c, c.record) for c in sw.cells]
    grids = tune_plots.heatmap_cells(sw, table, tune.configurations(sw, table), "gap_rel_median")
    g, x = grids[("tiny", "pmp", (5,))]
    assert x.tolist() == [[False, True], [False, True]]  # rows N = 4, 8; columns K = 0.065, 50
    assert (g > 0).all()

    # resume: nothing runs again, even where trace.csv was dropped (only run.json is kept)
    (out / "runs" / "tiny__pmp__K0.065_N4_iterations5" / "trace.csv").unlink()

    def boom(*a, **k):
        raise AssertionError("a finished cell ran again")

    monkeypatch.setattr(executor, "execute", boom)
    assert main([*argv, "--jobs", "1", "--resume"]) == 0
    assert [{k: v for k, v in r.items() if k not in tune.TIMING_COLUMNS} for r in _rows(out)] == [
        {k: v for k, v in r.items() if k not in tune.TIMING_COLUMNS} for r in rows
    ]


def test_failed_cell_is_recorded_and_the_sweep_goes_on(scenario, tmp_path, monkeypatch):
    calls = []

    def fake(task):
        calls.append(task.config)
        return executor.CellResult(task.name, "failed", "SolverError: nope", 0.0, None)

    monkeypatch.setattr(executor, "execute", fake)
    out = tmp_path / "out"
    assert main(_argv(scenario, out, "--K", "0.05,0.1", "--jobs", "1")) == 0
    rows = _rows(out)
    assert len(calls) == 2 and [r["status"] for r in rows] == ["failed", "failed"]
    assert rows[0]["error"] == "SolverError: nope"
    assert "## Failed cells" in (out / "summary.md").read_text()


# ----------------------------------------------------------------------------- CLI errors
@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--sweep", "nonsense=1,2"], "unknown setting 'nonsense'"),
        (["--K", "0"], "must be > 0"),
        (["--N", "0,4"], "must be >= 1"),
        (["--sweep", "mu"], "KEY=VALUES"),
        (["--K", "0.1", "--set", "K=0.2"], "both swept and fixed"),
        (["--K", "0.1", "--controller", "nope"], "unknown controller"),
        ([], "nothing to sweep"),
        (["--K", "0.1", "--jobs", "0"], "--jobs"),
    ],
)
def test_bad_input_exits_2_with_one_line(scenario, tmp_path, capsys, extra, needle):
    assert main(_argv(scenario, tmp_path / "out", *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out" / "tune.csv").exists()


def test_dask_missing_names_the_extra(scenario, tmp_path, capsys, monkeypatch):
    real_import = builtins.__import__

    def no_dask(name, *a, **k):
        if name == "dask" or name.startswith("dask."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    argv = _argv(scenario, tmp_path / "out", "--K", "0.1", "--dask", "tcp://127.0.0.1:1")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install 'mpc_bench[dask]'" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_dask_cluster_gives_the_local_table(tiny_sweep, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    scenario, local_out = tiny_sweep
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        dask_out = tmp_path / "dask"
        argv = _argv(scenario, dask_out, *TINY_AXES, "--dask", cluster.scheduler_address)
        assert main(argv) == 0

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in tune.TIMING_COLUMNS} for r in rows]

    local, remote = _rows(local_out), _rows(dask_out)
    assert strip(remote) == strip(local)
    assert all(not math.isnan(float(r["time_p99_s"])) for r in remote)


@pytest.mark.slow
def test_string_axis_step_rule_gives_one_panel_column_per_rule(scenario, tmp_path):
    out = tmp_path / "out"
    argv = _argv(scenario, out, "--K", "0.065,6.5", "--N", "8", "--sweep", "step=fixed,bb")
    assert main([*argv, "--jobs", "1"]) == 0
    rows = _rows(out)
    assert {r["step"] for r in rows} == {"fixed", "bb"} and "gap_rel_p99" in rows[0]
    div = {(r["step"], float(r["K"])): r["diverged"] for r in rows}
    assert div[("bb", 6.5)] == "False" and div[("bb", 0.065)] == "False"
    sw = _sweep(build_parser().parse_args([*argv, "--jobs", "1"]))
    tune.mark_resumed(sw, ResultsStore(out))
    table = [tune.cell_row(sw, c, c.record) for c in sw.cells]
    grids = tune_plots.heatmap_cells(sw, table, tune.configurations(sw, table), "gap_rel_p99")
    assert {k[2] for k in grids} == {("fixed",), ("bb",)}
    assert (out / "figures" / "heatmap_gap_rel_p99.png").exists()
