"""Shared fixtures: the cob3 robot, default settings, a short scenario builder, and the shadowed
closed loop of the compiled-tier replays."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings as hypothesis_settings

from mpc_bench.model.robot import cob3
from mpc_bench.sim.scenario import parse_scenario
from mpc_bench.sim.settings import resolve

# No per-example deadline (a loaded CI machine is slow, not wrong); in CI the examples are
# derandomised so that a run is reproducible.
hypothesis_settings.register_profile("default", deadline=None)
hypothesis_settings.register_profile("ci", deadline=None, derandomize=True)
hypothesis_settings.load_profile("ci" if os.environ.get("CI") else "default")


@pytest.fixture(scope="session")
def robot():
    return cob3()


@pytest.fixture()
def settings():
    return resolve()


def short_scenario(duration=1.0, setpoints=((0.0, 0.3, 1.2, 0.3),), initial=(0.3, 0.0, 0.0)):
    """A Scenario built from a dict: set points as (t, rho, phi, theta)."""
    return parse_scenario(
        {
            "description": "test scenario",
            "duration": duration,
            "initial": dict(zip(("rho", "phi", "theta"), initial, strict=True)),
            "setpoints": [{"t": t, "rho": r, "phi": p, "theta": th} for t, r, p, th in setpoints],
        },
        source="<test>",
    )


def solve_argv(controller="pmp", state="0 0 0 0", target="1 0.5", *extra):
    """argv of `mpc-bench solve` (state and target as space-separated numbers)."""
    return ["solve", "--controller", controller, "--state", *state.split(),
            "--target", *target.split(), *extra]  # fmt: skip


#: a 1-second scenario file (one target) for the command-level tests (bench, compare, tune)
TINY_SCENARIO = """description = "test: one target, one second"
robot = "cob3"
duration = 1.0
x_max = 3.141592653589793

[initial]
rho = 0.3
phi = 0.0
theta = 0.0

[[setpoints]]
t = 0.0
rho = 0.3
phi = 0.4
theta = 0.3
"""


@pytest.fixture()
def scenario(tmp_path):
    """Path of :data:`TINY_SCENARIO` written to a temporary folder."""
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_SCENARIO)
    return str(path)


#: states near and far from the singular points of cob3 (phi, theta, dphi, dtheta)
STATES = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [0.7, 0.6, 1.0, 0.5],
        [0.95, 0.8, -0.3, 0.2],
        [-2.2, -0.7, 0.5, -1.0],
        [2.9, 0.1, 2.0, 0.0],
    ]
)
TARGETS = [(1.5, 0.9), (1.2, 1.0), (0.2, 0.9), (-1.5, -0.9), (-2.9, 0.2)]


def neutral_metrics():
    """A RunMetrics with neutral values (0, 0.0, False, no gap, no reach times); each test
    sets the fields it reads with dataclasses.replace."""
    import dataclasses

    from mpc_bench.store.records import RunMetrics

    return RunMetrics(
        **{
            f.name: (0.0 if f.type in ("float",) else 0 if f.type == "int" else False)
            for f in dataclasses.fields(RunMetrics)
            if f.name not in ("gap", "reach_times_s")
        },
        reach_times_s=(),
    )


@pytest.fixture()
def register_controller(monkeypatch):
    """``register_controller(name, cls)`` makes ``cls`` a controller of the registry for one
    test, as a plugin's would be: every lookup by name (bench, run, list) finds it."""
    import sys
    import types

    from mpc_bench import controllers

    def register(name: str, cls: type) -> None:
        module = f"_test_plugin_{name.replace('-', '_')}"
        mod = types.ModuleType(f"{controllers.__name__}.{module}")
        setattr(mod, cls.__name__, cls)
        monkeypatch.setitem(sys.modules, mod.__name__, mod)
        monkeypatch.setitem(controllers._REGISTRY, name, (module, cls.__name__))

    return register


_PLACEHOLDER: list[bytes] = []  #: the PNG of :func:`figures_not_drawn`, drawn once


@pytest.fixture()
def figures_not_drawn(monkeypatch):
    """The figures of a test's commands are built and saved, as a placeholder PNG instead of
    one drawn by Agg: drawing the bench report's and the tune heatmaps' figures was about 70 %
    of a one-cell bench or tune.  For tests that read no figure (the fault and resume tests);
    tests/test_bench.py, tests/test_tune.py and tests/test_plots.py check drawn ones."""
    from mpc_bench.store import figures

    if not _PLACEHOLDER:
        _PLACEHOLDER.append(figures.png_bytes(figures.new_figure((0.1, 0.1)), dpi=10))
    monkeypatch.setattr(figures, "png_bytes", lambda fig, dpi=120: _PLACEHOLDER[0])


def shadowed_closed_loop(scenario: str, controller: str, overrides: dict, shadow) -> dict:
    """Run the numpy ``controller`` in the closed loop of ``run_cell`` (same settings, same
    scenario) with every step's ``_solve`` replaced by ``shadow(ctrl, x0, target, xdot_d,
    solve)``, where ``solve`` is the controller's own ``_solve`` and its result is what
    ``shadow`` must return; the settings are returned.

    This is how the compiled-tier tests check a kernel on every step of a numpy closed loop
    from the numpy controller's own state (warm start, step-rule memory) just before that
    step, without a second numpy pass over recorded steps (which took half of their time)."""
    from mpc_bench.controllers import build_controller
    from mpc_bench.jobs.cell import run_settings
    from mpc_bench.model.robot import load_undercarriage
    from mpc_bench.sim.loop import simulate
    from mpc_bench.sim.scenario import load_scenario

    sc = load_scenario(scenario)
    settings = run_settings(sc, overrides, controller)
    robot = load_undercarriage(sc.robot)
    ctrl = build_controller(controller, settings, robot)
    own = ctrl._solve
    ctrl._solve = lambda x0, target, xdot_d: shadow(ctrl, x0, target, xdot_d, own)
    simulate(sc, robot, settings, ctrl, record_plant=False, plan_every=0, keep_steps=False)
    return settings
