"""Plugins: the controller interface, declared settings, entry points, ``module:Class`` specs.

Entry points are made as the installed distributions' metadata is: a ``*.dist-info`` folder on
``sys.path`` with an ``entry_points.txt``, which importlib.metadata reads like any other (no
install).  The slow test at the end installs the examples of examples/ into a throwaway
virtual environment (one for the three) and runs the command line there.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import venv
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_SCENARIO

import mpc_bench
from mpc_bench import controllers
from mpc_bench.cli import main
from mpc_bench.controllers import (
    availability,
    build_controller,
    controller_names,
    controller_origin,
    get_controller,
    plugin_warnings,
)
from mpc_bench.controllers.base import CONTROLLER_API
from mpc_bench.controllers.qp import _plugin_backends, make_qp_backend, qp_backend_available
from mpc_bench.errors import ConfigError, SolverError, SolverNotFound
from mpc_bench.jobs.cell import run_cell
from mpc_bench.model.robot import load_undercarriage
from mpc_bench.sim.settings import SETTINGS, parse_assignments, resolve

REPO = Path(mpc_bench.__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"
#: (folder, module:Class, entry-point name) of every example plugin
EXAMPLE_PLUGINS = [
    ("controller_template", "template_pd:TemplatePD", "template-pd"),
    ("scipy_controller", "scipy_mpc:ScipyLBFGSB", "scipy-lbfgsb"),
    ("dompc_controller", "dompc_mpc:DoMPC", "do-mpc"),
]

SCEN = TINY_SCENARIO  # one target, one second

#: a minimal plugin module: one good controller and the ways to get one wrong
PLUGIN = """
import numpy as np
from mpc_bench.controllers.base import Controller, Setting

class Hold(Controller):
    name = "hold"
    description = "holds u = 0 over the horizon"
    scopes = ("hold",)
    declared_settings = (Setting("hold_gain", 2.0, "-", "a test key", float, positive=True,
                                 scope="hold"),)

    def _reset(self):
        pass

    def _build(self):
        self.gain = float(self.settings["hold_gain"])

    def _solve(self, x0, target, xdot_d):
        return self.plan_result(x0, xdot_d, np.zeros((self.cfg.N, 2)), "ok", 1)

class Future(Hold):
    api_version = 2

class Abstract(Controller):
    name = "abstract"
    description = "no _solve"

    def _reset(self):
        pass

class Shared(Hold):
    declared_settings = (Setting("N", 3, "steps", "clashes with the horizon", int),)

class NotAController:
    pass

class Crashes(Hold):
    def _build(self):
        raise ZeroDivisionError("the build divides by zero")
"""


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """A folder with the module ``hold_plugin`` (and one that fails to import) on sys.path,
    the registries' entry-point caches emptied before and after."""
    (tmp_path / "hold_plugin.py").write_text(textwrap.dedent(PLUGIN))
    (tmp_path / "broken_plugin.py").write_text("raise RuntimeError('the plugin is broken')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    controllers._plugins.cache_clear()
    _plugin_backends.cache_clear()
    yield tmp_path
    for m in ("hold_plugin", "broken_plugin", "qp_plugin"):
        sys.modules.pop(m, None)
    controllers._plugins.cache_clear()
    _plugin_backends.cache_clear()


def _distribution(site: Path, name: str, groups: dict[str, dict[str, str]]) -> None:
    """The metadata of an installed distribution ``name`` 1.0 with these entry points."""
    info = site / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    info.joinpath("METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    lines = []
    for group, eps in groups.items():
        lines.append(f"[{group}]")
        lines += [f"{k} = {v}" for k, v in eps.items()]
    info.joinpath("entry_points.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture
def installed(plugin_dir, monkeypatch):
    """Fake distributions: ``hold`` and a clash with ``pmp`` (dist-a), ``twice`` registered by
    two distributions, ``broken`` that fails to import, and a QP backend plugin."""
    site = plugin_dir / "site"
    _distribution(
        site,
        "dist_a",
        {
            "mpc_bench.controllers": {
                "hold": "hold_plugin:Hold",
                "pmp": "hold_plugin:Hold",
                "twice": "hold_plugin:Hold",
                "broken": "broken_plugin:Anything",
            },
            "mpc_bench.qp_backends": {"qp-plugin": "qp_plugin:make", "qp-broken": "nope_mod:f"},
        },
    )
    _distribution(site, "dist_b", {"mpc_bench.controllers": {"twice": "hold_plugin:Hold"}})
    (plugin_dir / "qp_plugin.py").write_text(
        "def make(n, **opts):\n    return ('a backend of size', n)\n"
    )
    monkeypatch.syspath_prepend(str(site))
    controllers._plugins.cache_clear()
    _plugin_backends.cache_clear()
    return site


def _robot():
    return load_undercarriage("cob3")


# ------------------------------------------------------------------ the interface
def test_every_builtin_satisfies_the_public_interface():
    for name in controllers.builtin_controller_names():
        cls = get_controller(name)
        assert controllers.check_controller_class(cls, name) is cls
        assert cls.api_version == CONTROLLER_API
        assert controller_origin(name).text() == "built-in"


def test_builtin_keys_are_declared_beside_their_controllers():
    """pmp's, sqp's, the NLPs' and pf's keys come from the classes, with their defaults."""
    pmp, sqp, pf = get_controller("pmp"), get_controller("sqp"), get_controller("pf")
    assert {"K", "iterations", "step"} <= {s.key for s in pmp.declared_settings}
    assert {"qp_backend", "hessian"} <= {s.key for s in sqp.declared_settings}
    assert [s.key for s in pf.declared_settings] == ["pf_preset"]
    for cls in (pmp, sqp, pf, get_controller("ipopt"), get_controller("fatrop")):
        for s in cls.declared_settings:
            assert SETTINGS[s.key] is s and s.scope in cls.scopes
    assert resolve()["K"] == 0.065 and resolve()["qp_backend"] == "osqp"


# ------------------------------------------------------------------ module:Class
def test_module_class_route_runs_a_closed_loop(plugin_dir):
    scen = plugin_dir / "s.toml"
    scen.write_text(SCEN)
    out = run_cell(str(scen), "hold_plugin:Hold", {"gap_every": 2, "hold_gain": 3.0})
    assert out.settings["hold_gain"] == 3.0
    m = out.record.to_dict()["metrics"]
    assert m["failed_steps"] == 0 and m["finite"]
    assert math.isfinite(m["gap"]["gap_abs_median"]) and m["time_p50_s"] > 0
    assert controller_origin("hold_plugin:Hold").text() == "module hold_plugin:Hold"


def test_a_declared_key_is_for_its_controller_only(plugin_dir):
    spec = "hold_plugin:Hold"
    assert parse_assignments(["hold_gain=4"], [spec]) == {"hold_gain": 4.0}
    assert resolve(controllers=[spec])["hold_gain"] == 2.0
    assert "hold_gain" not in resolve()  # nothing of a plugin in a built-in's settings
    with pytest.raises(ConfigError, match="hold_gain = 0.0 must be > 0"):
        parse_assignments(["hold_gain=0"], [spec])
    with pytest.raises(ConfigError, match="unknown setting 'hold_gan'; did you mean hold_gain"):
        parse_assignments(["hold_gan=4"], [spec])
    with pytest.raises(ConfigError, match="unknown setting 'hold_gain'"):
        parse_assignments(["hold_gain=4"], ["pmp"])


@pytest.mark.parametrize(
    "spec, error, words",
    [
        ("no_such_module:X", SolverNotFound, "cannot import module 'no_such_module'"),
        ("broken_plugin:X", SolverNotFound, "RuntimeError: the plugin is broken"),
        ("hold_plugin:Missing", SolverNotFound, "has no attribute 'Missing'"),
        ("hold_plugin:NotAController", ConfigError, "is not a subclass of"),
        ("hold_plugin:Abstract", ConfigError, "does not implement _solve"),
        ("hold_plugin:Future", ConfigError, "interface version 2; this mpc_bench has version 1"),
        ("hold_plugin:", SolverNotFound, "must look like package.module:Class"),
        ("hold_plugin:Crashes", SolverError, "failed to build: ZeroDivisionError: the build"),
    ],
)
def test_a_bad_spec_is_one_line(plugin_dir, capsys, spec, error, words):
    with pytest.raises(error, match=words):
        build_controller(spec, resolve(), _robot())
    scen = str(plugin_dir / "s.toml")
    Path(scen).write_text(SCEN)
    assert main(["run", "--scenario", scen, "--controller", spec, "--out", str(plugin_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and "Traceback" not in err[0]


def test_a_plugin_key_can_be_swept_for_that_plugin(plugin_dir):
    from mpc_bench.jobs.sweep import parse_values

    assert parse_values("hold_gain", "1:3:n3", ("hold_plugin:Hold",)) == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match="unknown setting 'hold_gain'"):
        parse_values("hold_gain", "1,2", ("pmp",))


def test_a_plugin_may_not_redeclare_a_shared_key(plugin_dir):
    with pytest.raises(ConfigError, match="declares setting 'N', which mpc_bench already has"):
        resolve(controllers=["hold_plugin:Shared"])


# ------------------------------------------------------------------ entry points
def test_entry_points_are_listed_with_their_origin(installed, capsys):
    assert "hold" in controller_names() and controller_names().count("pmp") == 1
    assert controller_origin("hold").text() == "entry point of dist_a 1.0 (hold_plugin:Hold)"
    assert get_controller("hold").__name__ == "Hold"
    assert main(["list"]) == 0
    cap = capsys.readouterr()
    assert "entry point of dist_a 1.0" in cap.out
    assert "hold_gain" in cap.out and "(controller hold)" in cap.out
    err = cap.err.strip().splitlines()
    # one line each: the clash with the built-in, the name two distributions register, and
    # the plugin that fails to import; nothing else, no traceback
    assert len(err) == 3, err
    assert any("'pmp'" in e and "clashes with the built-in" in e for e in err)
    assert any("'twice' is registered twice" in e for e in err)
    assert any("the plugin is broken" in e for e in err)
    assert not any("Traceback" in e for e in err)


def test_clashes_and_broken_plugins_leave_the_builtins_alone(installed):
    assert get_controller("pmp").__module__ == "mpc_bench.controllers.pmp"
    build_controller("pmp", resolve(), _robot())  # the built-in, not the plugin
    with pytest.raises(SolverNotFound, match="registered twice"):
        get_controller("twice")
    with pytest.raises(SolverNotFound, match="the plugin is broken"):
        get_controller("broken")
    ok, why = availability("broken")
    assert not ok and "the plugin is broken" in why
    assert len(plugin_warnings()) == 3


def test_a_plugin_key_is_refused_for_other_controllers_by_name(installed, capsys):
    with pytest.raises(ConfigError, match="declared by controller hold, not by pmp"):
        parse_assignments(["hold_gain=3"], ["pmp"])
    assert parse_assignments(["hold_gain=3"], ["hold"]) == {"hold_gain": 3.0}
    scen = installed / "s.toml"
    scen.write_text(SCEN)
    argv = ["run", "--scenario", str(scen), "--out", str(installed / "runs")]
    assert main([*argv, "--controller", "pmp", "--set", "hold_gain=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "declared by controller hold, not by pmp" in err[0]
    assert main([*argv, "--controller", "hold", "--set", "hold_gian=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean hold_gain?" in err[0]


def test_qp_backend_entry_points(installed):
    assert qp_backend_available("qp-plugin") == (True, "")
    assert make_qp_backend("qp-plugin", 4) == ("a backend of size", 4)
    ok, why = qp_backend_available("qp-broken")
    assert not ok and "cannot import module 'nope_mod'" in why
    assert qp_backend_available("osqp")[0]  # the built-ins untouched


# ------------------------------------------------------------------ spawned workers
@pytest.mark.slow
def test_a_bench_worker_imports_a_spec_from_the_current_folder(plugin_dir, monkeypatch):
    """The spec is passed by name to a spawned worker, which imports it from the cwd it
    inherits: the user's module needs no ``__main__`` guard."""
    monkeypatch.chdir(plugin_dir)
    monkeypatch.setenv("PYTHONPATH", str(REPO))  # this mpc_bench; the plugin only via the cwd
    Path("s.toml").write_text(SCEN)
    argv = ["bench", "--scenarios", "s.toml", "--controllers", "hold_plugin:Hold,pmp"]
    argv += ["--set", "hold_gain=5", "--backends", "numpy", "--out", "out", "--no-progress"]
    argv += ["--gap-every", "2"]  # the default executor: one spawned worker process
    assert main(argv) == 0
    with open("out/results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["controller"] for r in rows} == {"hold_plugin:Hold", "pmp"}
    assert {r["status"] for r in rows} == {"ok"}  # the plugin's cell ran in the worker
    gap = [
        r for r in rows if r["controller"] == "hold_plugin:Hold" and r["metric"] == "gap_abs_median"
    ]
    assert len(gap) == 1 and math.isfinite(float(gap[0]["value"]))


# ------------------------------------------------------------------ the examples, installed
def _example_venv(tmp: Path) -> Path:
    """A virtual environment that sees this interpreter's packages (``--system-site-packages``
    and a .pth file naming this environment's site-packages, which a venv made from a venv
    does not see) and this checkout of mpc_bench: installing into it needs no network."""
    env = tmp / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=False).create(env)
    (site,) = (env / "lib").glob("python*/site-packages")
    here = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    (site / "parent_env.pth").write_text("\n".join([str(REPO), *here]) + "\n")
    return env


@pytest.fixture(scope="module")
def examples_installed(tmp_path_factory):
    """(python, ``mpc-bench list --json`` controllers by name, the environment without
    PYTHONPATH) of one throwaway environment into which one pip call installed every example
    (from copies: the build leaves nothing in the checkout).  One install and one listing
    serve the three tests: each pip call and each start of the command line took 2-4 s."""
    tmp = tmp_path_factory.mktemp("examples")
    env = _example_venv(tmp)
    py = env / "bin" / "python"
    sources = []
    for folder, _, _ in EXAMPLE_PLUGINS:
        sources.append(str(tmp / folder))
        shutil.copytree(EXAMPLES / folder, tmp / folder)
    run_env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps"]
        + ["--no-build-isolation", "--no-index", "-q", *sources],
        check=True,
        env=run_env,
        cwd=tmp,
        capture_output=True,
    )
    listed = subprocess.run(
        [str(py), "-m", "mpc_bench", "list", "--json"],
        env=run_env,
        cwd=tmp,
        capture_output=True,
        text=True,
        check=True,
    )
    ctrl = {c["name"]: c for c in json.loads(listed.stdout)["controllers"]}
    return py, ctrl, run_env


@pytest.mark.slow
@pytest.mark.parametrize("folder, spec, name", EXAMPLE_PLUGINS)
def test_an_installed_example_runs_end_to_end(tmp_path, folder, spec, name, examples_installed):
    if name == "do-mpc":
        pytest.importorskip("do_mpc")
    py, ctrl, run_env = examples_installed
    assert ctrl[name]["available"] and ctrl[name]["origin"].startswith("entry point of ")
    scen = tmp_path / "s.toml"
    scen.write_text(SCEN)
    proc = subprocess.run(
        [str(py), "-m", "mpc_bench", "run", "--scenario", str(scen), "--controller", name]
        + ["--set", "gap_every=2", "--out", str(tmp_path / "runs"), "--json"],
        env=run_env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)
    assert m["finite"] and m["failed_steps"] == 0
    gap = m["gap"]["gap_abs_median"]
    assert math.isfinite(gap) and gap >= -1e-6
    assert np.isfinite([m["time_p50_s"], m["time_p99_s"]]).all() and m["time_p50_s"] > 0
    # the example is not in this (the test's) environment: installing it touched nothing here
    assert name not in controller_names()
