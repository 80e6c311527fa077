"""Compiled kernels (mpc_bench.codegen): compile, cache, verify before load, call, availability."""

from __future__ import annotations

import os
import re
import shutil
import stat
from collections.abc import Callable
from functools import partial
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from mpc_bench.codegen import (
    Library,
    build,
    build_c_library,
    build_library,
    compiler_status,
    plant_kernel,
    pmp_hand,
    pmp_rules,
    pmp_step,
    require_compiler,
    sqp_hand,
    toolchain,
)
from mpc_bench.codegen.cache import cache_dir
from mpc_bench.codegen.nlpsol import CompiledNlpsol
from mpc_bench.controllers.ipopt_ import IpoptController
from mpc_bench.errors import SolverError, SolverNotFound
from mpc_bench.model import casadi_nlp as cm
from mpc_bench.model.robot import cob3
from mpc_bench.sim.settings import problem_config, resolve

needs_cc = pytest.mark.skipif(not compiler_status()[0], reason="no usable C compiler")


def _tiny(name="tiny", scale=2.0) -> ca.Function:
    x = ca.SX.sym("x", 3)
    M = ca.SX.sym("M", 2, 3)
    return ca.Function(name, [x, M], [scale * x, ca.sin(M @ x), ca.sumsqr(x)])


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A fresh private cache under a temporary XDG_CACHE_HOME."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "mpc_bench" / "codegen"


@pytest.fixture()
def compiles(monkeypatch):
    """Counts the compiles build_library runs (the availability probe is not one)."""
    calls = []
    real = build._compile

    def counting(*args, **kwargs):
        calls.append(args[0].key)
        return real(*args, **kwargs)

    monkeypatch.setattr(build, "_compile", counting)
    return calls


def _inputs():
    rng = np.random.default_rng(1)
    return rng.normal(size=3), rng.normal(size=(2, 3))


# ---------------------------------------------------------------------------- build and call
@needs_cc
def test_kernel_equals_casadi(cache):
    f = _tiny()
    k = build_library([f]).kernel("tiny")
    x, M = _inputs()
    out = k(x, M)
    ref = f(x, M)
    for got, want in zip(out, ref, strict=True):
        np.testing.assert_allclose(np.reshape(got, want.shape), np.array(want), rtol=1e-15)
    assert out[1].shape == (2,) and out[2].shape == (1,)


@needs_cc
def test_kernel_buffers_are_allocated_once(cache):
    k = build_library([_tiny()]).kernel("tiny")
    x, M = _inputs()
    out1 = k(x, M)
    ptrs = list(k.c_args[0]), list(k.c_args[1])
    bufs = [o.ctypes.data for o in out1]
    out2 = k(2 * x, M)
    assert all(a is b for a, b in zip(out1, out2, strict=True))  # the same arrays, overwritten
    assert [o.ctypes.data for o in out2] == bufs
    assert (list(k.c_args[0]), list(k.c_args[1])) == ptrs
    np.testing.assert_allclose(out2[0], 4 * x)


@needs_cc
def test_matrix_input_is_column_major(cache):
    x = ca.SX.sym("x", 2, 3)
    k = build_library([ca.Function("flat", [x], [ca.vec(x)])]).kernel("flat")
    A = np.arange(6.0).reshape(2, 3)
    (out,) = k(A)
    np.testing.assert_array_equal(out, A.ravel(order="F"))


@needs_cc
def test_two_kernels_of_one_library_are_independent(cache):
    lib = build_library([_tiny("a", 2.0), _tiny("b", 3.0)])
    ka, kb = lib.kernel("a"), lib.kernel("b")
    x, M = _inputs()
    ya = ka(x, M)[0].copy()
    yb = kb(x, M)[0]
    np.testing.assert_allclose(ya, 2 * x)
    np.testing.assert_allclose(yb, 3 * x)
    with pytest.raises(KeyError):
        lib.kernel("c")


@needs_cc
def test_sparse_output_is_rejected(cache):
    x = ca.SX.sym("x", 2)
    f = ca.Function("sparse", [x], [ca.diag(x)])
    with pytest.raises(SolverError, match="sparse"):
        build_library([f]).kernel("sparse")


@needs_cc
def test_wrong_number_of_inputs(cache):
    k = build_library([_tiny()]).kernel("tiny")
    with pytest.raises(TypeError, match="2 inputs"):
        k(np.zeros(3))


# ---------------------------------------------------------------------------- cache
@needs_cc
def test_second_build_compiles_nothing(cache, compiles):
    a = build_library([_tiny()])
    b = build_library([_tiny()])
    assert a.compiled and not b.compiled
    assert len(compiles) == 1
    assert a.path == b.path and a.path.parent == cache
    assert a.path.name == f"{a.key}.so" and len(a.key) == 64


@needs_cc
def test_a_different_source_is_a_different_entry(cache, compiles):
    a = build_library([_tiny(scale=2.0)])
    b = build_library([_tiny(scale=2.5)])
    assert a.key != b.key and len(compiles) == 2


@needs_cc
@pytest.mark.slow
def test_an_edit_of_a_c_file_builds_a_new_library(cache, compiles, monkeypatch, tmp_path):
    """A hand kernel's cache key hashes the text of every C file it is made of: the shared
    core as well as the kernel's own file (a copy of the package's files, one edited)."""
    copy = tmp_path / "pkg"
    shutil.copytree(_C_DIR, copy / "c")
    real_files = build.resources.files
    monkeypatch.setattr(
        build.resources,
        "files",
        lambda package: copy if package == "mpc_bench.codegen" else real_files(package),
    )
    n_points = len(cob3().singular_points())
    first = build_c_library(pmp_hand.c_source(n_points), {})
    assert first.compiled
    assert not build_c_library(pmp_hand.c_source(n_points), {}).compiled
    keys = {first.key}
    for name in ("hand_core.h", "pmp_hand.c"):
        with open(copy / "c" / name, "a", encoding="utf-8") as f:
            f.write("/* edited */\n")
        assert pmp_hand.c_source(n_points).endswith("/* edited */\n") == (name == "pmp_hand.c")
        edited = build_c_library(pmp_hand.c_source(n_points), {})
        assert edited.compiled and edited.key not in keys
        keys.add(edited.key)
    assert len(compiles) == 3


@needs_cc
def test_cache_is_private(cache):
    build_library([_tiny()])
    for d in (cache, cache.parent):
        assert stat.S_IMODE(os.stat(d).st_mode) & 0o077 == 0


def test_relative_xdg_cache_home_is_ignored(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/dir")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_dir() == tmp_path / ".cache" / "mpc_bench" / "codegen"


def test_group_writable_cache_is_refused(cache):
    cache_dir()
    os.chmod(cache, 0o770)
    with pytest.raises(SolverError, match="refusing the compiled-kernel cache .*writable"):
        cache_dir()


def test_cache_of_another_user_is_refused(cache, monkeypatch):
    cache_dir()
    monkeypatch.setattr(os, "geteuid", lambda: os.stat(cache).st_uid + 1)
    with pytest.raises(SolverError, match="refusing the compiled-kernel cache .*owned by uid"):
        cache_dir()


@needs_cc
def test_planted_library_is_rebuilt_not_loaded(cache, compiles):
    a = build_library([_tiny()])
    other = build_library([_tiny("tiny", scale=5.0)])  # a valid library of another source
    # planted by replacing the file: writing into it in place would change the pages of the
    # library this process has mapped already (the cache itself only ever replaces files)
    planted = a.path.with_name("planted.so")
    shutil.copyfile(other.path, planted)
    os.replace(planted, a.path)
    b = build_library([_tiny()])
    assert b.compiled and len(compiles) == 3
    x, M = _inputs()
    np.testing.assert_allclose(b.kernel("tiny")(x, M)[0], 2 * x)


@needs_cc
@pytest.mark.parametrize("damage", ["source", "manifest", "missing_manifest", "symlink"])
def test_stale_or_broken_entry_is_rebuilt(cache, compiles, damage):
    a = build_library([_tiny()])
    src, manifest = a.path.with_suffix(".c"), a.path.with_suffix(".json")
    if damage == "source":
        src.write_text(src.read_text() + "/* another source */\n")
    elif damage == "manifest":
        manifest.write_text(manifest.read_text().replace('"library_sha256": "', '"x": "'))
    elif damage == "missing_manifest":
        manifest.unlink()
    else:
        real = a.path.with_name("elsewhere.so")
        os.replace(a.path, real)
        a.path.symlink_to(real)
    b = build_library([_tiny()])
    assert b.compiled and len(compiles) == 2
    assert not b.path.is_symlink()
    x, M = _inputs()
    np.testing.assert_allclose(b.kernel("tiny")(x, M)[0], 2 * x)


@needs_cc
def test_compile_error_is_one_solver_error_and_leaves_no_entry(cache):
    with pytest.raises(SolverError, match="compiling .* failed"):
        build_library([_tiny()], extra_c="this is not C;\n")
    assert not list(cache.glob("*.so")) and not list(cache.glob("*.json"))
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no temporary left


# ---------------------------------------------------------------------------- availability
@pytest.fixture()
def no_probe_cache():
    toolchain._probe.cache_clear()
    yield
    toolchain._probe.cache_clear()


def test_missing_compiler_from_cc_is_unavailable(monkeypatch, no_probe_cache):
    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    ok, hint = compiler_status()
    assert not ok and "/nonexistent/bin/cc" in hint and "apt-get install gcc" in hint
    with pytest.raises(SolverNotFound, match="backend=c.*apt-get install gcc") as exc:
        require_compiler()
    assert "\n" not in str(exc.value)
    with pytest.raises(SolverNotFound):
        build_library([_tiny()])


def test_no_cc_on_path_is_unavailable(monkeypatch, no_probe_cache):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    ok, hint = compiler_status()
    assert not ok and hint == "no C compiler (cc) on PATH; " + toolchain.INSTALL_HINT


@pytest.mark.skipif(shutil.which("false") is None, reason="no `false` program")
def test_compiler_failing_the_probe_is_unavailable(monkeypatch, no_probe_cache):
    monkeypatch.setenv("CC", "false")
    ok, hint = compiler_status()
    assert not ok and "failed a test compile" in hint and "apt-get install gcc" in hint


@needs_cc
def test_native_flags_are_dropped_when_rejected(monkeypatch, no_probe_cache):
    monkeypatch.setattr(toolchain, "NATIVE_FLAGS", ("-fno-such-flag-anywhere",))
    tc = require_compiler()
    assert tc.flags == toolchain.FLAGS and tc.cpu == ""
    assert not any(w.startswith("cpu=") for w in tc.identity())


@needs_cc
def test_a_library_tuned_for_one_cpu_is_not_loaded_on_another(cache, compiles, monkeypatch):
    if toolchain.NATIVE_FLAGS[0] not in require_compiler().flags:
        pytest.skip("the compiler does not tune for this CPU")
    a = build_library([_tiny()])
    toolchain._probe.cache_clear()
    monkeypatch.setattr(toolchain, "cpu_identity", lambda: "other-cpu")
    b = build_library([_tiny()])
    toolchain._probe.cache_clear()
    assert a.key != b.key and b.compiled and len(compiles) == 2


@needs_cc
def test_time_kernel_reports_every_number(cache):
    from mpc_bench.codegen.timing import time_kernel

    k = build_library([_tiny()]).kernel("tiny")
    k(*_inputs())
    t = time_kernel(k, n=20, repeats=3, step=k.call)
    assert set(t) == {"c_us", "c_min_us", "python_call_us", "ctypes_noop_us", "step_call_us"}
    assert all(v > 0 for v in t.values())


# ---------------------------------------------------------------------------- warnings
#: the codegen modules that build a library, each covered by the test below
_BUILDERS = {"pmp_hand", "sqp_hand", "pmp_rules", "pmp_step", "nlpsol", "plant_kernel", "timing"}
#: the package's hand-written C files (mpc_bench/codegen/c)
_C_DIR = Path(build.__file__).parent / "c"


def _nlp_library(builder, *args, **kwargs):
    """The one library of an NLP builder's solver, made by the -jit controllers' maker."""
    make = CompiledNlpsol()
    builder(*args, make_solver=make, **kwargs)
    (library,) = make.libraries
    return library


def _project_libraries(N: int = 2) -> dict[str, Callable[[], Library]]:
    """name -> a call building one library the project builds, for the shortest horizon with
    a stage-to-stage link (multiple shooting's continuity constraint between two stages): every
    kind of code a generator emits, which a longer N only repeats (the NLP libraries' build
    time grows with N: 13 s for all of them here, 19 s at N = 3): the
    hand-written kernels (their one N-free source each: pmp_rules holds every rule and both
    potentials, run-time inputs), the CasADi-generated kernels (both
    potentials) and the -jit controllers' NLP libraries (every builder, shooting and
    derivative variant), through the functions the kernels and controllers call."""
    robot = cob3()
    C = robot.singular_points()
    out: dict[str, Callable[[], Library]] = {
        "pmp_hand": partial(build_c_library, pmp_hand.c_source(len(C)), {}),
        "pmp_rules": partial(build_c_library, pmp_rules.c_source(len(C)), {}),
        "sqp_hand": partial(build_c_library, sqp_hand.c_source(len(C)), {}),
        "plant_kernel": partial(build_c_library, plant_kernel.plant_source(), {}),
        "timing/timer": partial(build_c_library, build.c_file("timer.c"), {}),
        "timing/calibration": partial(build_c_library, build.c_file("calibration.c"), {}),
    }
    for potential in ("smoothed", "original"):
        cfg = problem_config(resolve({"N": N, "potential": potential}))
        out[f"pmp_step/{potential}"] = partial(
            build_library, [pmp_step.pmp_step_function(cfg, C, 2)]
        )
    cfg = problem_config(resolve({"N": N}))
    limits = IpoptController(resolve({"N": N, "constraints": "limits"}), robot).limits
    nlp = _nlp_library
    out["nlpsol/ipopt/single"] = partial(nlp, cm.build_ipopt_nlp, cfg, C, "single")
    for shooting in cm.SHOOTINGS:
        out[f"nlpsol/ipopt/limits/{shooting}"] = partial(
            nlp, cm.build_ipopt_limits_nlp, cfg, C, limits, shooting
        )
    out["nlpsol/fatrop/limits"] = partial(nlp, cm.build_fatrop_limits_nlp, cfg, C, limits)
    for d in cm.DERIVATIVES:
        out[f"nlpsol/ipopt/multiple/{d}"] = partial(nlp, cm.build_ipopt_nlp, cfg, C, derivatives=d)
        out[f"nlpsol/fatrop/{d}"] = partial(nlp, cm.build_fatrop_nlp, cfg, C, derivatives=d)
    return out


def test_every_library_builder_is_covered():
    """A new codegen module that builds a library must join the -Werror test below."""
    folder = Path(build.__file__).parent
    builders = {
        p.stem
        for p in folder.glob("*.py")
        if re.search(r"\bbuild_(c_|external_)?library\(", p.read_text())
    }
    assert builders - {"build", "__init__"} == _BUILDERS
    assert {name.split("/")[0] for name in _project_libraries()} == _BUILDERS


@needs_cc
@pytest.mark.slow
def test_every_library_builds_with_wall_werror(cache, compiles, monkeypatch, no_probe_cache):
    """Every library the project builds compiles warning-free under -Wall -Werror (a fresh
    cache: each one is really compiled here).  No warning is switched off for any of them:
    GCC finds none in CasADi's generated code either (codegen/toolchain.py)."""
    assert "-Wall" in toolchain.FLAGS
    monkeypatch.setattr(toolchain, "FLAGS", (*toolchain.FLAGS, "-Werror"))
    assert "-Werror" in require_compiler().flags
    failed = {}
    for name, make in _project_libraries().items():
        try:
            library = make()
        except SolverError as exc:
            failed[name] = str(exc)
            continue
        assert library.compiled, name
    assert failed == {}
    assert len(compiles) == len(_project_libraries())
    # every hand-written C file went whole into a source compiled here
    compiled = [(cache / f"{key}.c").read_text(encoding="utf-8") for key in compiles]
    c_files = sorted(_C_DIR.glob("*.[ch]"))
    assert len(c_files) >= 7
    texts = {f.name: f.read_text(encoding="utf-8") for f in c_files}
    unused = [name for name, text in texts.items() if not any(text in s for s in compiled)]
    assert unused == []


@needs_cc
def test_a_warning_fails_only_under_werror(cache, monkeypatch, no_probe_cache):
    """-Wall is on (an unused variable is reported), a warning alone does not fail a build,
    and -Werror turns it into the one-line compile error the test above would report."""
    source = "int mpc_bench_warns(void) { int unused = 1; return 0; }\n"
    assert build_c_library(source, {}).compiled  # warned, built
    monkeypatch.setattr(toolchain, "FLAGS", (*toolchain.FLAGS, "-Werror"))
    toolchain._probe.cache_clear()  # the toolchain found above has the flags of then
    with pytest.raises(SolverError, match="compiling .* failed: .*unused") as exc:
        build_c_library(source + "/* another entry */\n", {})
    assert "\n" not in str(exc.value)
