"""Figures (mpc_bench.report.paper_figures): the named elements are there, PNGs are written
atomically."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from matplotlib.patches import Ellipse

from mpc_bench.model.robot import cob3
from mpc_bench.report import paper_figures as plots
from mpc_bench.sim.scenario import parse_scenario
from mpc_bench.store import figures

CONTROLLERS = ("pmp", "pf")
#: the resolution figures.save_figure writes at (its default)
SAVE_DPI = inspect.signature(figures.save_figure).parameters["dpi"].default
SHORT = {
    "description": "short run past a singular point and through the phi wrap",
    "duration": 1.0,
    "initial": {"rho": 0.3, "phi": 2.8, "theta": 0.3},
    "setpoints": [
        {"t": 0.0, "rho": 0.3, "phi": -2.9, "theta": 0.6},
        {"t": 0.5, "rho": 0.3, "phi": 1.5, "theta": 0.9},
    ],
}


@pytest.fixture(scope="module")
def robot():
    return cob3()


@pytest.fixture(scope="module")
def run():
    return plots.run_traces(parse_scenario(SHORT), CONTROLLERS)


def legend_labels(ax) -> list[str]:
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()] if leg else []


def influence(ax) -> list[Ellipse]:
    return [p for p in ax.patches if isinstance(p, Ellipse) and p.get_gid() == "influence"]


def assert_png_of(path, fig) -> None:
    """``path`` is a PNG of ``fig``: its pixel size is the figure's at the saving dpi, and it
    is not blank (more than one colour)."""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    dpi = SAVE_DPI
    assert img.shape[:2] == (round(fig.get_figheight() * dpi), round(fig.get_figwidth() * dpi))
    # more than one colour: some pixel differs from the first (np.unique over the rows, the
    # same test, sorted millions of pixels: seconds per figure)
    assert (img != img[0, 0]).any()


@pytest.fixture()
def saved(monkeypatch):
    """(Figure, path) of every figure the plotting functions save, in order."""
    out = []
    real = plots.save_figure

    def recording(fig, path, *args, **kwargs):
        out.append((fig, path))
        return real(fig, path, *args, **kwargs)

    monkeypatch.setattr(plots, "save_figure", recording)
    return out


def no_temp_files(folder) -> bool:
    return all(not p.name.startswith(".") and not p.name.endswith(".tmp") for p in folder.iterdir())


def test_fig3_landscape(robot, tmp_path):
    out = tmp_path / "fig3.png"
    fig = plots.fig3_landscape(robot, resolution=60, path=out)
    assert len(fig.axes) == 2  # the landscape and its colour bar
    ax = fig.axes[0]
    C = robot.singular_points()
    (sing,) = [ln for ln in ax.lines if ln.get_gid() == "singular"]
    np.testing.assert_allclose(np.column_stack(sing.get_data()), C)
    assert sing.get_marker() == "x"
    (goal,) = [ln for ln in ax.lines if ln.get_gid() == "goal"]
    np.testing.assert_allclose(np.ravel(goal.get_data()), plots.FIG3_GOAL)
    assert len(influence(ax)) == len(C)
    assert {"singular points", "goal"} <= set(legend_labels(ax))
    assert "[rad]" in ax.get_xlabel() and "[rad]" in ax.get_ylabel()
    assert "Fig. 3" in ax.get_title() and "k_p = 6" in ax.get_title()
    assert ax.get_xlim() == pytest.approx((-math.pi, math.pi))
    assert_png_of(out, fig)
    assert no_temp_files(tmp_path)


def test_fig3_other_preset(robot):
    fig = plots.fig3_landscape(robot, preset_name="cob3-ini", resolution=40)
    ax = fig.axes[0]
    assert "cob3-ini" in ax.get_title()
    e = influence(ax)[0]
    assert (e.width, e.height) == pytest.approx((2 * 0.75 * 1.0, 2 * 0.45 * 1.0))


def test_path_view_all_panels(robot, run, tmp_path):
    traces, sc, rb, st = run
    out = tmp_path / "view.png"
    fig = plots.path_view(traces, sc, rb, st, path=out)
    n = len(CONTROLLERS)
    assert len(fig.axes) == 1 + 3 + n
    path_ax, states, steer = fig.axes[0], fig.axes[1:4], fig.axes[4:]
    # (a) paths
    assert set(CONTROLLERS) <= set(legend_labels(path_ax))
    assert {"set points", "singular points"} <= set(legend_labels(path_ax))
    ells = influence(path_ax)
    assert len(ells) == len(rb.singular_points())
    assert ells[0].width == pytest.approx(2 * st["a"] * st["r0"])
    assert ells[0].height == pytest.approx(2 * st["b"] * st["r0"])
    for name in CONTROLLERS:
        (line,) = [ln for ln in path_ax.lines if ln.get_label() == name]
        phi = line.get_xdata()
        assert np.isnan(phi).any()  # the run crosses ±π: the line is broken there
        assert np.nanmax(np.abs(np.diff(phi))) <= math.pi
    (spl,) = [ln for ln in path_ax.lines if ln.get_gid() == "setpoints"]
    assert len(spl.get_xdata()) == len(sc.setpoints)
    # (b) states
    assert {"set point", *CONTROLLERS} <= set(legend_labels(states[0]))
    for ax in states:
        assert {"set point", *CONTROLLERS} <= {ln.get_label() for ln in ax.lines}
    assert [ax.get_ylabel() for ax in states] == ["ρ [m/s]", "φ [rad]", "θ [rad]"]
    # (c) steering rates, one axis per controller, the ±limit drawn
    for ax, name in zip(steer, CONTROLLERS, strict=True):
        assert name in ax.get_title()
        limits = sorted(ln.get_ydata()[0] for ln in ax.lines if ln.get_gid() == "limit")
        assert limits == [-rb.steer_rate_max, rb.steer_rate_max]
        labels = legend_labels(ax)
        assert [f"wheel {i + 1}" for i in range(rb.M)] == labels[: rb.M]
        assert f"±{rb.steer_rate_max:g} rad/s limit" in labels
    assert_png_of(out, fig)
    assert no_temp_files(tmp_path)


def test_path_view_fig5_panels(robot, run):
    traces, sc, rb, st = run
    fig = plots.path_view(traces, sc, rb, st, panels=("path", "steering"))
    assert len(fig.axes) == 1 + len(CONTROLLERS)
    fig = plots.path_view({"pf": traces["pf"]}, sc, rb, st, panels=("states",))
    assert len(fig.axes) == 3
    with pytest.raises(ValueError):
        plots.path_view(traces, sc, rb, st, panels=("bogus",))
    with pytest.raises(ValueError):
        plots.path_view({}, sc, rb, st)


def test_break_wraps():
    phi, y = plots._break_wraps(np.array([3.0, 3.1, -3.1, -3.0]), np.arange(4.0))
    assert np.isnan(phi[2]) and np.isnan(y[2]) and len(phi) == 5


def test_save_is_atomic(tmp_path, monkeypatch):
    fig = plots.new_figure()
    fig.add_subplot().plot([0, 1], [0, 1])
    target = tmp_path / "sub" / "a.png"
    plots.save_figure(fig, target)
    first = target.read_bytes()
    assert first[:4] == b"\x89PNG"
    assert no_temp_files(target.parent)

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fig, "savefig", broken)
    with pytest.raises(RuntimeError):
        plots.save_figure(fig, target)
    assert target.read_bytes() == first  # the old file is untouched
    assert no_temp_files(target.parent)


def test_plot_scenario(tmp_path, saved):
    src = tmp_path / "short.toml"
    src.write_text(
        'description = "short"\nduration = 0.4\n'
        "[[setpoints]]\nt = 0.0\nrho = 0.3\nphi = 1.0\ntheta = 0.5\n"
    )
    out = plots.plot_scenario(str(src), ["pf"], tmp_path / "out")
    assert out == tmp_path / "out" / "short.png"
    ((fig, path),) = saved
    assert Path(path) == out
    assert len(fig.axes) == 1 + 3 + 1  # every panel, one steering axis for pf
    assert "pf" in legend_labels(fig.axes[0]) and "pf" in fig.axes[4].get_title()
    assert fig.get_suptitle().startswith("short: pf")
    assert_png_of(out, fig)
    assert no_temp_files(out.parent)


@pytest.mark.slow
def test_plot_paper_figures(tmp_path, saved):
    paths = plots.plot_paper_figures(tmp_path)
    assert sorted(p.name for p in paths.values()) == [
        "fig3_landscape.png",
        "fig4_four_targets.png",
        "fig5_singular_passes.png",
    ]
    figs = {Path(path).name: fig for fig, path in saved}
    assert sorted(figs) == sorted(p.name for p in paths.values())
    fig3, fig4, fig5 = (figs[paths[k].name] for k in ("fig3", "fig4", "fig5"))
    assert len(fig3.axes) == 2 and "Fig. 3" in fig3.axes[0].get_title()
    n = len(plots.PAPER_CONTROLLERS)
    assert len(fig4.axes) == 1 + 3 + n and fig4.get_suptitle().startswith("Fig. 4: fig4_four")
    assert len(fig5.axes) == 1 + n and fig5.get_suptitle().startswith("Fig. 5: fig5_singular")
    for fig in (fig4, fig5):
        assert set(plots.PAPER_CONTROLLERS) <= set(legend_labels(fig.axes[0]))
    for p in paths.values():
        assert_png_of(p, figs[p.name])
    assert no_temp_files(tmp_path)
