"""The instruction gate (`mpc-bench regress --counter instructions`, mpc_bench.jobs.regress_icount).

The fast tests check the parsing, the baseline's refusals and the CLI's one-line answers; the
tests marked slow count real entries under valgrind (skipped where valgrind is missing): the
key is measured inside valgrind, an unchanged entry reproduces its count within the threshold,
an injected 5 % of added work is caught for that entry only, another key is not judged, a
failing child is one line while the other jobs of its batch are counted, a count does not
depend on its place in the batch, and a dead zygote is one line per job.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from mpc_bench.cli import main as cli_main
from mpc_bench.errors import BaselineError, ConfigError
from mpc_bench.jobs import regress_icount as ic

_WHY = ic.unavailable()
needs_valgrind = pytest.mark.skipif(_WHY is not None, reason=f"unavailable: {_WHY}")


def _key(**over) -> ic.CountKey:
    k = ic.CountKey(
        machine="x86_64",
        blas="openblas 0.3",
        blas_coretype="Haswell",
        numpy_simd="X86_V3",
        python="3.11.7",
        packages={"numpy": "2.4"},
        compiler="cc 12",
        valgrind="valgrind-3.19.0",
    )
    return dataclasses.replace(k, **over)


def _baseline(path: Path, key: ic.CountKey, per_step: float = 1e6) -> Path:
    st = ic.ReplayStates(((0.0, 0.0, 0.0, 0.0),) * 2, ((1.0, 1.0),) * 2)
    entry = ic.CountEntry(per_step, (per_step,), 1, 3)
    base = ic.CountBaseline(
        ic.SCHEMA, ic.workload(), {"pf": st}, (ic.KeyedCounts(key, 7000.0, {"pf": entry}),)
    )
    path.write_text(json.dumps(dataclasses.asdict(base)), encoding="utf-8")
    return path


def test_parse_slowdown():
    assert ic.parse_slowdown("pmp=x1.05, sqp[c]=x1.1") == {"pmp": 1.05, "sqp[c]": 1.1}
    assert ic.parse_slowdown(None) == {}
    for bad in ("pmp=0.002", "pmp=x0.9", "pmp=xnan", "pmp=x", "pmp"):
        with pytest.raises(ConfigError):
            ic.parse_slowdown(bad)


def test_key_differences_name_the_field():
    a, b = _key(), _key(blas_coretype="Sandybridge", packages={"numpy": "2.5"})
    assert a.differences(a) == []
    assert a.differences(b) == ["blas_coretype Haswell / Sandybridge", "numpy 2.4 / 2.5"]


def test_baseline_round_trip_and_refusals(tmp_path):
    p = _baseline(tmp_path / "b.json", _key())
    base = ic.load_baseline(p)
    assert base.counts_for(_key()) is not None
    assert base.counts_for(_key(blas_coretype="Prescott")) is None
    assert base.nearest(_key(blas_coretype="Prescott")) is base.keys[0]
    assert base.states["pf"].target[0] == (1.0, 1.0)
    with pytest.raises(BaselineError, match="not found"):
        ic.load_baseline(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{", encoding="utf-8")
    with pytest.raises(BaselineError, match="not valid JSON"):
        ic.load_baseline(tmp_path / "bad.json")
    data = json.loads(p.read_text(encoding="utf-8"))
    for change, match in (
        ({"schema": 99}, "schema 99"),
        ({"workload": {**ic.workload(), "replay_states": 3}}, "another workload"),
    ):
        (tmp_path / "c.json").write_text(json.dumps({**data, **change}), encoding="utf-8")
        with pytest.raises(BaselineError, match=match):
            ic.load_baseline(tmp_path / "c.json")
    zero = _baseline(tmp_path / "z.json", _key(), per_step=0.0)
    with pytest.raises(BaselineError, match="finite and > 0"):
        ic.load_baseline(zero)


def test_select_leaves_out_the_jit_twins():
    assert not set(ic.LEFT_OUT) & set(ic.select(None))
    with pytest.raises(ConfigError, match="not counted"):
        ic.select("pmp,ipopt-jit")


@pytest.mark.parametrize(
    "argv",
    [
        ["regress", "--counter", "instructions", "--processes", "2"],
        ["regress", "--counter", "instructions", "--measurement", "x.json"],
        ["regress", "--runs", "3"],
        ["regress", "--counter", "cycles"],
    ],
)
def test_cli_mistakes_are_one_line_and_exit_2(argv, capsys):
    try:
        status = cli_main(argv)
    except SystemExit as exc:  # argparse's own refusal (an unknown choice)
        status = exc.code
    assert status == 2
    err = capsys.readouterr().err.strip()
    assert err and "Traceback" not in err


def test_without_valgrind_not_run_locally_and_failing_in_ci(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))  # no valgrind (nor anything else) on PATH
    monkeypatch.delenv("CI", raising=False)
    assert cli_main(["regress", "--counter", "instructions", "--controllers", "pf"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("regress --counter instructions: not run (valgrind is not installed")
    assert len(out.splitlines()) == 1
    monkeypatch.setenv("CI", "true")
    assert cli_main(["regress", "--counter", "instructions", "--controllers", "pf"]) == 1
    assert "FAIL, cannot run in CI" in capsys.readouterr().err


# ----------------------------------------------------------------------------- under valgrind
@pytest.mark.slow
@needs_valgrind
def test_other_key_is_not_judged_and_numpy_dispatch_has_no_avx512(tmp_path, monkeypatch, capsys):
    # the probe's key (measured inside valgrind) against a baseline under another core type
    key = ic.start_counter().key
    # valgrind emulates no AVX-512: numpy must not have dispatched to it (confirmed, not assumed)
    assert key.numpy_simd and "AVX512" not in key.numpy_simd and "X86_V4" not in key.numpy_simd
    other = dataclasses.replace(key, blas_coretype="NotThisOne")
    p = _baseline(tmp_path / "b.json", other)
    monkeypatch.delenv("CI", raising=False)
    argv = ["regress", "--counter", "instructions", "--controllers", "pf", "--baseline", str(p)]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "not judged" in out[0] and "NotThisOne" in out[0]
    monkeypatch.setenv("CI", "true")
    assert cli_main(argv) == 1  # in CI an unknown key is a failure, never a pass
    assert "not judged" in capsys.readouterr().out


@pytest.mark.slow
@needs_valgrind
def test_counts_reproduce_and_a_5_percent_slowdown_is_caught(tmp_path, monkeypatch, capsys):
    names = ["pf", "sqp-rti[c]"] if ic.select("pf") and _compiled() else ["pf", "sqp-rti"]
    p = tmp_path / "instructions.json"
    written = ic.run_gate(names, p, update=True)
    assert set(written.now) == set(names) and not written.failed
    # one more count, with 5 % of added work in the second entry: the first (unchanged code)
    # reproduces its count within the threshold and passes; the second fails, and its ratio
    # inside 1.05 ± 0.01 says that its own count reproduced too
    slowed = ic.run_gate(names, p, slowdown={names[1]: 1.05})
    assert not slowed.problems[names[0]], slowed.problems
    assert abs(slowed.ratios[names[0]] - 1.0) < ic.DEFAULT_THRESHOLD - 1.0
    assert slowed.problems[names[1]] and 1.04 < slowed.ratios[names[1]] < 1.06
    # a child that fails (a malformed stored state) is one line for its entry, and fails the gate
    data = json.loads(p.read_text(encoding="utf-8"))
    data["states"]["pf"]["x0"] = [[0.0]] * len(data["states"]["pf"]["x0"])
    p.write_text(json.dumps(data), encoding="utf-8")
    monkeypatch.delenv("CI", raising=False)
    argv = ["regress", "--counter", "instructions", "--controllers", "pf"]
    assert cli_main([*argv, "--baseline", str(p)]) == 1
    out = capsys.readouterr().out
    (line,) = [ln for ln in out.splitlines() if ln.startswith("pf ")]
    assert "the valgrind child failed" in line and "Traceback" not in out


def _compiled() -> bool:
    from mpc_bench.codegen import compiler_status

    return compiler_status()[0]


@pytest.mark.slow
@needs_valgrind
def test_microbench_instructions_per_step_and_iteration():
    from mpc_bench.jobs.microbench import instruction_bench

    backends = ("numpy", "c") if _compiled() else ("numpy",)
    rows, key_line = instruction_bench(controllers=("sqp-rti",), backends=backends)
    assert [r.backend for r in rows] == list(backends) and key_line
    for r in rows:
        assert r.instructions_per_step > 0 and r.iterations_per_step > 0
        assert r.instructions_per_iteration == pytest.approx(
            r.instructions_per_step / r.iterations_per_step
        )
    if len(rows) == 2:  # the compiled step executes far fewer instructions than numpy's
        assert rows[1].instructions_per_step < rows[0].instructions_per_step / 3


@pytest.mark.slow
@needs_valgrind
def test_a_failing_job_is_one_line_and_the_others_of_its_batch_count():
    counter = ic.start_counter()
    good = ic.record_states("pf")
    bad = ic.ReplayStates(((0.0,),) * len(good.x0), good.target)  # a malformed state
    jobs = [
        ic.Job("pf", good),
        ic.Job("pf", bad),
        ic.Job("no-such-entry", good),
        ic.Job("pf", good),
    ]
    res = counter.run(jobs, 2)
    assert [type(r) for r in res] == [ic.ChildCount, ic.ChildFailed, ic.ChildFailed, ic.ChildCount]
    for r in res[1:3]:
        (line,) = str(r).splitlines()
        assert line.startswith(("pf: the valgrind child failed", "no-such-entry: the valgrind"))
        assert "Traceback" not in line
    assert "no-such-entry" in str(res[2])  # the child's own last line: what went wrong
    assert res[0].key == res[3].key == counter.key and res[0].steps == ic.REPLAY_STATES - 1
    assert counter.alive  # the zygote serves the next batch
    (probe,) = counter.run([ic.Job(None)])
    assert isinstance(probe, ic.ChildCount) and probe.key == counter.key


@pytest.mark.slow
@needs_valgrind
def test_a_count_does_not_depend_on_its_place_in_the_batch():
    counter = ic.start_counter()
    pf, rti = ic.record_states("pf"), ic.record_states("sqp-rti")
    # pf forked first (beside sqp-rti), then after a child ended, then alone in a later batch
    first = counter.run([ic.Job("pf", pf), ic.Job("sqp-rti", rti), ic.Job("pf", pf)], 2)
    (later,) = counter.run([ic.Job("pf", pf)], 2)
    per = [r.instructions / r.steps for r in (first[0], first[2], later)]  # type: ignore[union-attr]
    # the documented spread of unchanged gate runs (docs/benchmark.md) is 1e-3 at most
    assert max(per) / min(per) < 1.001, per


@pytest.mark.slow
@needs_valgrind
def test_a_dead_zygote_is_one_line_per_job_and_start_counter_starts_another():
    import os
    import signal

    counter = ic.start_counter()
    pid = counter._proc.pid
    os.killpg(pid, signal.SIGKILL)
    res = counter.run([ic.Job("pf", ic.record_states("pf")), ic.Job("pf", None)])
    assert [type(r) for r in res] == [ic.ChildFailed, ic.ChildFailed]
    assert all("the valgrind zygote" in str(r) for r in res)
    assert not counter.alive
    again = ic.start_counter()
    assert again is not counter and again.alive and again.key == counter.key


def test_fresh_bytecode_leaves_no_module_of_the_package_to_compile():
    """Before the zygote starts, every module of the package has bytecode matching its source
    (time and size in the .pyc header), so the zygote compiles nothing (what compiling in
    the zygote allocates moved a count: :func:`~mpc_bench.jobs.regress_icount.fresh_bytecode`)."""
    import importlib.util
    import struct

    import mpc_bench

    ic.fresh_bytecode()
    root = Path(mpc_bench.__file__).parent
    stale = []
    for src in root.rglob("*.py"):
        pyc = Path(importlib.util.cache_from_source(str(src)))
        st = src.stat()
        try:
            head = pyc.read_bytes()[:16]
        except OSError:
            stale.append(str(src))
            continue
        mtime, size = struct.unpack("<II", head[8:16])
        if (mtime, size) != (int(st.st_mtime) & 0xFFFFFFFF, st.st_size & 0xFFFFFFFF):
            stale.append(str(src))
    assert stale == []


def test_fresh_bytecode_on_a_read_only_package_is_no_error(monkeypatch, tmp_path):
    """Where the package's folder cannot be written, the gate goes on (the zygote then compiles
    the same modules in every gate, so its counts still agree with each other); where it can,
    the bytecode is written."""
    import importlib.util
    import py_compile

    src = tmp_path / "module.py"
    src.write_text("X = 1\n", encoding="utf-8")
    pyc = Path(importlib.util.cache_from_source(str(src)))

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    with monkeypatch.context() as mp:
        mp.setattr(py_compile, "compile", read_only)
        ic.fresh_bytecode(tmp_path)
    assert not pyc.exists()
    ic.fresh_bytecode(tmp_path)
    assert pyc.is_file()
