"""Parameter sweeps (`mpc-bench tune`): K × N × iterations (or any setting) × scenarios.

Owns the sweep: value lists on the command line (``0.01,0.065``, ``a:b:nN``, ``a:b:logN``), the
Cartesian product of the swept settings × scenarios (one closed-loop run per cell, run through
:mod:`mpc_bench.bench` locally or on a Dask cluster, written to ``<out>/runs/<cell>/``), the
table ``tune.csv`` (one row per cell, one column per swept setting named as the setting), the
K × N heatmaps, the Pareto front of p99 step time against the median optimality gap, and
``summary.md`` (best cell per criterion, the divergence boundary in K, the cheapest cell with a
median gap below 1e-3).  A *configuration* is one combination of the swept values; the summary
and the "all scenarios" heatmap row judge a configuration by its worst scenario (largest gap,
p99 time and steering rate, summed closed-loop cost; diverged if it diverged anywhere).
"""

from __future__ import annotations

import itertools
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import ConfigError

TUNE_GAP_EVERY = 10  #: default of --gap-every: J* on every 10th step keeps sweeps fast
DIVERGED_GAP = 1.0  #: a median relative gap above this counts as divergence (see is_diverged)
GOOD_GAP = 1e-3  #: "cheapest cell whose median relative gap is below this"
PAPER = {"K": 0.065, "N": 16}  #: the paper's setting, marked in every heatmap
#: timing columns: the only ones that may differ between two runs of the same sweep
TIMING_COLUMNS = ("time_p50_s", "time_p99_s", "deadline_misses")
METRIC_COLUMNS = (
    "scenario",
    "controller",
    "status",
    "diverged",
    "diverged_steps",
    "success",
    "closed_loop_cost",
    "gap_rel_median",
    "gap_rel_p95",
    "gap_rel_max",
    "time_p50_s",
    "time_p99_s",
    "deadline_misses",
    "steer_rate_peak_cmd",
    "reach_time_mean_s",
    "reach_times",
    "setpoints_reached",
    "setpoints",
    "error",
    "run",
)
#: the preset of `make tune` (measured: see README, "mpc-bench tune")
PRESETS = {
    "default": {
        "axes": {"K": "0.0065:0.65:log9,0.065", "N": "4,8,16,32", "iterations": "5,10,20"},
        "scenarios": "fig4_four_targets,fig5_singular_passes",
        "gap_every": TUNE_GAP_EVERY,
    }
}


def add_arguments(p) -> None:
    from .settings import add_set_argument

    vals = "VALUES"
    spec = "comma list and/or ranges a:b:nN (N points) or a:b:logN (N log-spaced points)"
    p.add_argument("--K", metavar=vals, default=None, help=f"PMP step widths: {spec}")
    p.add_argument("--N", metavar=vals, default=None, help="horizons (integers), same forms")
    p.add_argument(
        "--iterations", metavar=vals, default=None, help="PMP iterations per step (integers)"
    )
    p.add_argument(
        "--sweep",
        dest="sweeps",
        action="append",
        default=[],
        metavar="KEY=VALUES",
        help="sweep any other setting the same way (repeatable), e.g. --sweep mu=100,200,400",
    )
    p.add_argument(
        "--scenario",
        dest="scenarios",
        default=None,
        help="comma-separated scenario names or TOML paths (default: the paper's "
        "fig4_four_targets, fig5_singular_passes)",
    )
    p.add_argument("--controller", default="pmp", help="controller(s), comma-separated (pmp)")
    add_set_argument(p, "fixed override of a setting in every cell (repeatable)")
    p.add_argument(
        "--gap-every",
        type=int,
        default=None,
        help=f"reference optimum on every k-th step, 0 = off (default {TUNE_GAP_EVERY})",
    )
    p.add_argument(
        "--jobs", type=int, default=None, help="parallel local cells (default: every core)"
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="run the cells on this Dask scheduler (e.g. tcp://host:8786; the workers must see "
        "--out); needs pip install 'mpc_bench[dask]'",
    )
    p.add_argument("--out", default="results/tune", help="output folder (default results/tune)")
    p.add_argument("--resume", action="store_true", help="skip cells whose run.json exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="default: the sweep of `make tune` (K 0.0065..0.65 log9 + 0.065, N 4,8,16,32, "
        "iterations 5,10,20, both paper scenarios); explicit options override its parts",
    )


# ----------------------------------------------------------------------------- value lists
def _number(text: str, key: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(
            f"--{key} {spec!r}: {text!r} is not a number; use e.g. 0.01,0.1 or 0.01:1:log5"
        ) from None
    if not math.isfinite(v):
        raise ConfigError(f"--{key} {spec!r}: {text!r} must be finite")
    return v


def _range(item: str, key: str, spec: str) -> list[float]:
    import numpy as np

    parts = item.split(":")
    how = parts[2].strip().lower() if len(parts) == 3 else ""
    log = how.startswith("log")
    count = how[3:] if log else how[1:] if how.startswith("n") else ""
    if len(parts) != 3 or not count.isdigit() or int(count) < 1:
        raise ConfigError(
            f"--{key} {spec!r}: range {item!r} must look like a:b:nN or a:b:logN, "
            "e.g. 0.01:1:n5 or 0.01:10:log25"
        )
    a, b, n = _number(parts[0], key, spec), _number(parts[1], key, spec), int(count)
    if log:
        if a <= 0 or b <= 0:
            raise ConfigError(f"--{key} {spec!r}: a log range needs a > 0 and b > 0")
        vals = np.geomspace(a, b, n)
    else:
        vals = np.linspace(a, b, n)
    # 6 significant digits: readable names and CSV cells, and exact ends (0.0065 stays 0.0065)
    return [float(f"{v:.6g}") for v in vals]


def parse_values(key: str, spec: str) -> list[Any]:
    """Typed, validated, sorted values of setting ``key`` from a command-line list.

    ``spec`` is a comma list whose items are values or ranges ``a:b:nN`` (N evenly spaced
    points, ends included) and ``a:b:logN`` (N log-spaced points); integer settings round range
    points to integers; duplicates go.  Anything invalid (unknown key, K <= 0, N < 1, a bad
    range) raises :class:`ConfigError` with one line.
    """
    from .settings import SETTINGS, validate

    if key not in SETTINGS:
        validate({key: None})  # the settings module words the unknown-key error
    s = SETTINGS[key]
    items = [t.strip() for t in str(spec).split(",") if t.strip()]
    if not items:
        raise ConfigError(f"--{key}: empty value list; give e.g. {key}=1,2 or a:b:n3")
    raw: list[Any] = []
    for item in items:
        if ":" in item:
            if s.kind is str:
                raise ConfigError(f"--{key} {spec!r}: {key} takes names, not a range")
            pts = _range(item, key, spec)
            raw += [round(v) for v in pts] if s.kind is int else pts
        else:
            raw.append(item)
    out: list[Any] = []
    for v in raw:
        try:
            typed = validate({key: v})[key]
        except ConfigError as exc:
            raise ConfigError(f"--{key} {spec!r}: {exc}") from None
        if typed not in out:
            out.append(typed)
    return out if s.kind is str else sorted(out)


def parse_sweep(item: str) -> tuple[str, str]:
    key, sep, values = item.partition("=")
    if not sep or not key.strip() or not values.strip():
        raise ConfigError(f"--sweep {item!r} must look like KEY=VALUES, e.g. --sweep mu=100,200")
    return key.strip(), values.strip()


# ----------------------------------------------------------------------------- the sweep
@dataclass
class Sweep:
    axes: dict[str, list[Any]]  #: swept setting -> values, in column order
    cells: list  #: bench.Cell per (scenario, controller, combination)
    values: dict[str, dict[str, Any]]  #: cell name -> its swept values
    fixed: dict[str, Any]  #: --set overrides and gap_every, common to every cell
    scenarios: list[str]
    controllers: list[str]


def _fmt_value(v: Any) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def config_name(values: dict[str, Any]) -> str:
    """``{"K": 0.065, "N": 16}`` -> ``"K0.065_N16"`` (the cell's folder suffix)."""
    safe = lambda t: "".join(c if c.isalnum() or c in ".-+" else "-" for c in t)  # noqa: E731
    return "_".join(f"{k}{safe(_fmt_value(v))}" for k, v in values.items())


def build_sweep(args) -> Sweep:
    from . import bench
    from .run import run_settings
    from .scenario import DEFAULT_SCENARIOS
    from .settings import parse_assignments

    preset = PRESETS[args.preset] if getattr(args, "preset", None) else {}
    specs: dict[str, str] = {}
    for key in ("K", "N", "iterations"):
        spec = getattr(args, key, None) or preset.get("axes", {}).get(key)
        if spec is not None:
            specs[key] = spec
    for item in args.sweeps:
        key, spec = parse_sweep(item)
        if key in specs and key not in preset.get("axes", {}):
            raise ConfigError(f"{key} is swept twice; give its values once")
        specs[key] = spec
    if not specs:
        raise ConfigError(
            "nothing to sweep: give --K, --N, --iterations or --sweep KEY=VALUES, "
            "or --preset default"
        )
    axes = {k: parse_values(k, v) for k, v in specs.items()}
    fixed = parse_assignments(args.sets)
    clash = sorted(set(fixed) & set(axes))
    if clash:
        raise ConfigError(f"{', '.join(clash)} is both swept and fixed by --set; drop one")
    gap_every = args.gap_every if args.gap_every is not None else preset.get("gap_every")
    fixed.update(
        parse_assignments([f"gap_every={TUNE_GAP_EVERY if gap_every is None else gap_every}"])
    )
    controllers = bench.select_controllers(args.controller)
    scenarios = bench.select_scenarios(
        args.scenarios or preset.get("scenarios") or ",".join(DEFAULT_SCENARIOS)
    )
    cells, values = [], {}
    for source, sc in scenarios:
        for ctrl in controllers:
            for combo in itertools.product(*axes.values()):
                vals = dict(zip(axes, combo, strict=True))
                overrides = {**fixed, **vals}
                settings = run_settings(sc, overrides)
                n_steps = max(1, round(sc.duration / settings["dt"]))
                cell = bench.Cell(
                    sc.name, source, ctrl, config_name(vals), overrides, settings, n_steps, vals
                )
                cells.append(cell)
                values[cell.name] = vals
    return Sweep(axes, cells, values, fixed, [sc.name for _, sc in scenarios], controllers)


def finished_record(cell, runs_dir: Path) -> dict[str, Any] | None:
    """The cell's run.json with the same settings; its trace.csv may be gone (git-ignored)."""
    from .bench import finished_record as bench_finished

    return bench_finished(cell, runs_dir, require_trace=False)


# ----------------------------------------------------------------------------- execution
def _dask_client(address: str):
    try:
        from dask.distributed import Client
    except ImportError:
        raise ConfigError(
            "--dask needs the optional Dask extra: pip install 'mpc_bench[dask]'"
        ) from None
    try:
        return Client(address, timeout="10s")
    except Exception as exc:  # OSError, TimeoutError, ValueError from a bad address
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(
            f"cannot connect to the Dask scheduler at {address!r} ({msg}); "
            "start one with `dask scheduler` or check the address"
        ) from None


def run_dask(cells, runs_dir: Path, address: str, progress: bool) -> bool:
    """Run the pending cells as :func:`bench.run_one` tasks on a Dask cluster; True if
    interrupted.  The workers write the run folders themselves, so ``runs_dir`` must be on a
    file system they share with this process."""
    from . import bench

    client = _dask_client(address)
    pending = [c for c in cells if c.status == "pending"]
    done = len(cells) - len(pending)
    bar = bench.Progress(len(cells), progress)
    interrupted = False
    try:
        from dask.distributed import as_completed

        futures = {
            client.submit(
                bench.run_one,
                c.source,
                c.controller,
                c.config,
                c.overrides,
                str(runs_dir.resolve()),
                pure=False,
                key=f"mpc-bench-tune-{c.name}-{time.time_ns()}",
            ): c
            for c in pending
        }
        left = len(futures)
        bar.update(done, left, 0)
        for fut in as_completed(futures):
            c = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # a worker that died
                res = {"status": "failed", "error": f"dask worker: {exc}", "elapsed_s": 0.0}
            c.status, c.error, c.elapsed_s = res["status"], res["error"], res["elapsed_s"]
            if c.status == "failed":
                bar.failed += 1
                bar.bar.write(f"cell {c.name} failed: {c.error}", file=sys.stderr)
            done += 1
            left -= 1
            bar.update(done, left, 0)
    except KeyboardInterrupt:
        interrupted = True
        client.cancel(list(futures))
    finally:
        bar.close()
        client.close()
    for c in cells:
        if c.status == "pending":
            c.status = "cancelled"
    return interrupted


# ----------------------------------------------------------------------------- the table
def _num(m: dict[str, Any], key: str) -> float:
    v = m.get(key)
    return math.nan if v is None else float(v)


def is_diverged(m: dict[str, Any]) -> bool:
    """A cell diverged if the controller reported a diverged step, a value went non-finite, or
    the median plan costs more than twice the optimum (gap > DIVERGED_GAP: the descent does not
    converge although no single step tripped the controller's own test, e.g. the closed-loop
    cost creeping up to 1e302 at K = 0.21, N = 4 on fig4)."""
    gap = m.get("gap_rel_median") if m.get("gap_defined") else None
    cost = m.get("closed_loop_cost")
    return bool(
        int(m.get("diverged_steps") or 0) > 0
        or not m.get("finite", True)
        or cost is None
        or not math.isfinite(float(cost))
        or (gap is not None and float(gap) > DIVERGED_GAP)
    )


def cell_row(sweep: Sweep, cell, record: dict[str, Any] | None) -> dict[str, Any]:
    row: dict[str, Any] = dict(sweep.values[cell.name])
    row.update(scenario=cell.scenario, controller=cell.controller, run=cell.name)
    if record is None:
        row.update({k: math.nan for k in METRIC_COLUMNS if k not in row})
        row.update(status=cell.status if cell.status != "pending" else "failed")
        row.update(diverged="", success="", reach_times="", error=cell.error)
        return row
    m = record["metrics"]
    rts = m.get("reach_times_s") or []
    reached = [t for t in rts if t is not None]
    diverged_steps = int(m.get("diverged_steps") or 0)
    row.update(
        status="ok",
        diverged=is_diverged(m),
        diverged_steps=diverged_steps,
        success=bool(m.get("success")),
        closed_loop_cost=_num(m, "closed_loop_cost"),
        gap_rel_median=_num(m, "gap_rel_median") if m.get("gap_defined") else math.nan,
        gap_rel_p95=_num(m, "gap_rel_p95") if m.get("gap_defined") else math.nan,
        gap_rel_max=_num(m, "gap_rel_max") if m.get("gap_defined") else math.nan,
        time_p50_s=_num(m, "time_p50_s"),
        time_p99_s=_num(m, "time_p99_s"),
        deadline_misses=int(m.get("deadline_misses") or 0),
        steer_rate_peak_cmd=_num(m, "steer_rate_peak_cmd"),
        reach_time_mean_s=sum(reached) / len(reached) if reached else math.nan,
        reach_times=";".join("-" if t is None else f"{t:.3f}" for t in rts),
        setpoints_reached=len(reached),
        setpoints=len(rts),
        error="",
    )
    return row


def table_header(sweep: Sweep) -> list[str]:
    return [*sweep.axes, *METRIC_COLUMNS]


def write_table(path: Path, header: list[str], rows: list[dict[str, Any]]) -> Path:
    from .io import atomic_write_csv

    return atomic_write_csv(path, header, ([r[h] for h in header] for r in rows))


# ----------------------------------------------------------------------------- aggregation
def _worst(vals: list[float]) -> float:
    return math.nan if any(math.isnan(v) for v in vals) else max(vals)


def configurations(sweep: Sweep, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (controller, combination of swept values), judged by its worst scenario."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["controller"], *(r[k] for k in sweep.axes)), []).append(r)
    out = []
    for key, rs in groups.items():
        ok = all(r["status"] == "ok" for r in rs)
        agg = dict(zip(["controller", *sweep.axes], key, strict=True))
        agg.update(
            scenario="all (worst)",
            status="ok" if ok else "failed",
            diverged=any(r["diverged"] is True for r in rs),
            diverged_steps=sum(
                0 if math.isnan(float(r["diverged_steps"])) else int(r["diverged_steps"])
                for r in rs
            ),
            success=all(r["success"] is True for r in rs),
            closed_loop_cost=sum(float(r["closed_loop_cost"]) for r in rs),
            gap_rel_median=_worst([float(r["gap_rel_median"]) for r in rs]),
            time_p99_s=_worst([float(r["time_p99_s"]) for r in rs]),
            steer_rate_peak_cmd=_worst([float(r["steer_rate_peak_cmd"]) for r in rs]),
        )
        out.append(agg)
    return out


def pareto_front(configs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Non-diverged configurations not dominated in (gap median, p99 time), by gap."""
    pts = [
        c
        for c in configs
        if c["status"] == "ok"
        and not c["diverged"]
        and math.isfinite(c["gap_rel_median"])
        and math.isfinite(c["time_p99_s"])
    ]

    def dominated(p):
        t, g = p["time_p99_s"], p["gap_rel_median"]
        return any(
            q["time_p99_s"] <= t
            and q["gap_rel_median"] <= g
            and (q["time_p99_s"] < t or q["gap_rel_median"] < g)
            for q in pts
        )

    return sorted((p for p in pts if not dominated(p)), key=lambda c: c["time_p99_s"])


def divergence_boundary(sweep: Sweep, configs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per controller, N and every other swept value: the smallest K that diverged (on any
    scenario) and the largest K that did not."""
    if "K" not in sweep.axes:
        return []
    others = [k for k in sweep.axes if k != "K"]
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for c in configs:
        if c["status"] == "ok":
            groups.setdefault((c["controller"], *(c[k] for k in others)), []).append(c)
    out = []
    for key, cs in groups.items():
        div = [c["K"] for c in cs if c["diverged"]]
        stable = [c["K"] for c in cs if not c["diverged"]]
        row = dict(zip(["controller", *others], key, strict=True))
        lo, hi = (min(div) if div else None), (max(stable) if stable else None)
        row.update(smallest_diverged_K=lo, largest_stable_K=hi)
        row["monotone"] = lo is None or hi is None or hi < lo
        out.append(row)
    order = lambda r: tuple(r[k] for k in ["controller", *others])  # noqa: E731
    return sorted(out, key=order)


# ----------------------------------------------------------------------------- summary
def _g(v: Any, fmt: str = ".3g") -> str:
    if v is None or v == "":
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "-" if math.isnan(v) else format(v, fmt)
    return str(v)


def _values_text(vs: list) -> str:
    return ", ".join(_fmt_value(v) for v in vs)


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_g(v) for v in r) + " |" for r in rows]
    return out


def _section(title: str, body: list[str]) -> list[str]:
    return [f"## {title}", "", *body, ""]


def summary_text(sweep: Sweep, rows, configs, front, boundary, elapsed_s, jobs_text) -> str:
    axes = list(sweep.axes)
    lines = [
        "# mpc-bench tune",
        "",
        "Swept: " + "; ".join(f"{k} = {_values_text(vs)}" for k, vs in sweep.axes.items()) + ".",
        f"Scenarios: {', '.join(sweep.scenarios)}; controller(s): {', '.join(sweep.controllers)}; "
        f"fixed: {', '.join(f'{k}={_fmt_value(v)}' for k, v in sweep.fixed.items())}.",
        f"{len(rows)} cells, {sum(r['status'] == 'ok' for r in rows)} ok; {jobs_text}, "
        f"{elapsed_s:.0f} s.",
        "A configuration is judged by its worst scenario: largest median gap, p99 step time and "
        "peak steering rate, summed closed-loop cost, diverged if it diverged on any scenario "
        "(a diverged step, a non-finite value, or a median gap above 1). "
        "Timings depend on the machine and load; gaps and costs do not.",
        "",
    ]
    ok = [c for c in configs if c["status"] == "ok" and not c["diverged"]]
    cols = ["criterion", "controller", *axes, "gap median", "p99 [ms]", "peak steer [rad/s]",
            "closed-loop cost", "success"]  # fmt: skip

    def crow(name, c):
        if c is None:
            return [name, "none", *["-"] * (len(cols) - 2)]
        return [
            name, c["controller"], *(c[k] for k in axes), c["gap_rel_median"],
            c["time_p99_s"] * 1e3, c["steer_rate_peak_cmd"], c["closed_loop_cost"], c["success"],
        ]  # fmt: skip

    def best(key):
        cs = [c for c in ok if math.isfinite(c[key])]
        return min(cs, key=lambda c: c[key]) if cs else None

    good = [c for c in ok if math.isfinite(c["gap_rel_median"]) and c["gap_rel_median"] < GOOD_GAP]
    cheapest = min(good, key=lambda c: c["time_p99_s"]) if good else None
    good_ok = [c for c in good if c["success"]]
    cheapest_ok = min(good_ok, key=lambda c: c["time_p99_s"]) if good_ok else None
    best_rows = [
        crow("lowest gap median", best("gap_rel_median")),
        crow("lowest p99 time", best("time_p99_s")),
        crow("lowest peak steering rate", best("steer_rate_peak_cmd")),
        crow("lowest closed-loop cost", best("closed_loop_cost")),
        crow(f"cheapest with gap median < {GOOD_GAP:g}", cheapest),
        crow(f"cheapest with gap median < {GOOD_GAP:g} and success", cheapest_ok),
    ]
    lines += _section("Best configuration per criterion (non-diverged)", _table(cols, best_rows))

    def sentence(what, c):
        if c is None:
            return f"No non-diverged configuration {what}."
        return (
            f"Cheapest configuration (lowest p99 step time) {what}: "
            + ", ".join(f"{k} = {_fmt_value(c[k])}" for k in axes)
            + f" (p99 {c['time_p99_s'] * 1e3:.3f} ms, gap median {c['gap_rel_median']:.3g}, "
            + ("every set point reached" if c["success"] else "not every set point reached")
            + ")."
        )

    lines += [
        sentence(f"with a median gap below {GOOD_GAP:g}", cheapest),
        sentence(f"with a median gap below {GOOD_GAP:g} that also succeeds", cheapest_ok),
        "",
    ]
    if boundary:
        others = [k for k in axes if k != "K"]
        bcols = ["controller", *others, "smallest K diverged", "largest K not diverged", "note"]
        brows = [
            [b["controller"], *(b[k] for k in others), b["smallest_diverged_K"],
             b["largest_stable_K"], "" if b["monotone"] else "not monotone in K"]
            for b in boundary
        ]  # fmt: skip
        lines += _section("Divergence boundary in K (any scenario)", _table(bcols, brows))
    fcols = ["controller", *axes, "gap median", "p99 [ms]", "peak steer [rad/s]", "cost"]
    frows = [
        [c["controller"], *(c[k] for k in axes), c["gap_rel_median"], c["time_p99_s"] * 1e3,
         c["steer_rate_peak_cmd"], c["closed_loop_cost"]]
        for c in front
    ]  # fmt: skip
    lines += _section("Pareto front: p99 step time against median gap", _table(fcols, frows))
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += _section(
            "Failed cells",
            _table(
                ["run", "status", "error"], [[r["run"], r["status"], r["error"]] for r in failed]
            ),
        )
    lines += [
        "Figures: `figures/heatmap_*.png` (K across, N up; a panel row per scenario plus the "
        "worst-scenario row, a column per iterations value; X = diverged, red frame = paper "
        "K = 0.065, N = 16) and `figures/pareto_time_p99_vs_gap.png`.",
        "",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command
def write_outputs(sweep: Sweep, out: Path, runs_dir: Path, elapsed_s: float, jobs_text: str):
    from .io import atomic_write_text

    rows = [cell_row(sweep, c, finished_record(c, runs_dir)) for c in sweep.cells]
    header = table_header(sweep)
    paths = [write_table(out / "tune.csv", header, rows)]
    configs = configurations(sweep, rows)
    front = pareto_front(configs)
    boundary = divergence_boundary(sweep, configs)
    from .tune_plots import plot_heatmaps, plot_pareto

    fig_dir = out / "figures"
    paths += plot_heatmaps(sweep, rows, configs, fig_dir)
    paths.append(plot_pareto(sweep, configs, front, fig_dir))
    text = summary_text(sweep, rows, configs, front, boundary, elapsed_s, jobs_text)
    paths.append(atomic_write_text(out / "summary.md", text))
    return rows, paths


def main(args) -> int:
    from . import bench

    sweep = build_sweep(args)
    out = Path(args.out)
    runs_dir = out / bench.RUNS_DIR
    if args.dask is not None:
        _dask_client_check()
    if args.resume:
        for c in sweep.cells:
            if finished_record(c, runs_dir) is not None:
                c.status = "resumed"
    n_todo = sum(c.status == "pending" for c in sweep.cells)
    if args.dask is not None:
        jobs_text = f"{n_todo} run on the Dask scheduler {args.dask}"
    else:
        jobs = bench.jobs_for(args.jobs, max(1, n_todo))
        jobs_text = f"{n_todo} run in {jobs} local job(s)"
    if n_todo < len(sweep.cells):
        jobs_text += f", {len(sweep.cells) - n_todo} resumed"
    print(
        f"tune: {len(sweep.cells)} cells ({jobs_text}), out {out}",
        file=sys.stderr,
    )
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()
    if args.dask is not None:
        interrupted = run_dask(sweep.cells, runs_dir, args.dask, progress)
    else:
        interrupted = bench.run_matrix(sweep.cells, runs_dir, jobs, progress)
    elapsed = time.perf_counter() - t0
    rows, paths = write_outputs(sweep, out, runs_dir, elapsed, jobs_text)
    n_fail = sum(r["status"] != "ok" for r in rows)
    print(
        f"tune: {len(rows) - n_fail} cells finished, {n_fail} failed or cancelled in "
        f"{elapsed:.1f} s; wrote {out / 'tune.csv'}, {out / 'summary.md'} and "
        f"{len(paths) - 2} figures"
    )
    if interrupted:
        print("mpc-bench: interrupted; finished results are kept", file=sys.stderr)
        return 130
    return 0


def _dask_client_check() -> None:
    """Fail before any work when Dask is not installed (one line naming the extra)."""
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        raise ConfigError(
            "--dask needs the optional Dask extra: pip install 'mpc_bench[dask]'"
        ) from None
