"""The CI regression gate (`mpc-bench regress`): normalised step time and deterministic figures.

A fixed, small workload per controller:

1. a closed loop on the shipped scenario ``fig4_four_targets`` (no gaps) gives the deterministic
   figures: total iterations, closed-loop cost and reach times;
2. the MPC states x_0 of every ``STATE_STRIDE``-th step of that loop (100 states) are replayed
   through ``controller.step`` in ``ROUNDS`` rounds (the controller is reset before each round,
   so warm starts are the same every round).  Every ``CHUNK`` controller steps a chunk of a fixed
   numpy calibration kernel (:func:`calibration_unit`) is timed in the same process, so slow
   drift of the machine speed (frequency scaling, a neighbour on the other core) hits both
   alike.  The normalised time is ``median(step wall time) / median(calibration unit time)``.

The gate fails (exit 1) when a normalised time exceeds ``baseline × threshold`` or a
deterministic figure changed: iterations must be equal, closed-loop cost and reach times equal
within ``RTOL`` (relative) / ``ATOL`` (absolute) — they depend only on floating-point arithmetic,
which is reproducible on one machine; the tolerance only absorbs BLAS summation-order effects.

``MPC_BENCH_TEST_SLOWDOWN="pmp=0.002[,name=seconds...]"`` is a **test-only** hook: it adds that
many seconds of busy-wait to every timed step of the named controller (by wrapping its ``step``
here, nowhere else), so the tests can show that the gate catches a slowdown.  Never set it
otherwise.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import io
from .errors import ConfigError, MpcBenchError

SCHEMA = 1
DEFAULT_BASELINE = "results/baseline.json"
DEFAULT_THRESHOLD = 1.5
WORKLOAD_SCENARIO = "fig4_four_targets"
STATE_STRIDE = 5  #: replay every 5th state of the closed loop (500 steps -> 100 states)
ROUNDS = 5  #: timed replay rounds (after one warm-up round)
CHUNK = 10  #: controller steps between two calibration chunks
CAL_UNITS = 5  #: calibration units per calibration chunk (the first one is a warm-up)
RTOL = 1e-6  #: relative tolerance of closed-loop cost and reach times
ATOL = 1e-9  #: absolute tolerance of the same [s or cost units]
SLOWDOWN_ENV = "MPC_BENCH_TEST_SLOWDOWN"


def add_arguments(p) -> None:
    p.add_argument(
        "--baseline",
        default=DEFAULT_BASELINE,
        help=f"baseline JSON file (default {DEFAULT_BASELINE})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=DEFAULT_THRESHOLD,
        help="fail when a normalised time exceeds baseline × this (default 1.5)",
    )
    p.add_argument(
        "--update", action="store_true", help="measure and rewrite the baseline, do not compare"
    )
    p.add_argument(
        "--controllers",
        default=None,
        help="comma-separated controllers (default: every available one)",
    )


# ----------------------------------------------------------------------------- calibration
_RNG = np.random.default_rng(12345)
_CAL_A = _RNG.standard_normal((24, 24))
_CAL_A = _CAL_A @ _CAL_A.T + 24 * np.eye(24)  # SPD, well conditioned
_CAL_B = _RNG.standard_normal((24, 2))
_CAL_V = _RNG.standard_normal(64)


def calibration_unit() -> float:
    """A fixed mix of small dense solves, matmuls and elementwise work, like one MPC step."""
    acc = 0.0
    x = _CAL_B
    v = _CAL_V
    for _ in range(12):
        x = np.linalg.solve(_CAL_A, x + 0.01)
        v = np.tanh(v * 0.9 + 0.1) + np.sqrt(np.abs(v) + 1.0)
        acc += float(x[0, 0]) + float(v.sum()) + float((_CAL_A @ x).sum())
    return acc


def _time_calibration(n: int, out: list[float]) -> None:
    # the first unit after a controller chunk runs on caches the controller left behind
    calibration_unit()
    for _ in range(n - 1):
        t = time.perf_counter_ns()
        calibration_unit()
        out.append((time.perf_counter_ns() - t) * 1e-9)


# ----------------------------------------------------------------------------- test hook
def parse_slowdown(text: str | None) -> dict[str, float]:
    """``"pmp=0.002,ipopt=0.001"`` -> {controller: seconds}; test-only (module docstring)."""
    out: dict[str, float] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        name, sep, val = item.partition("=")
        try:
            out[name.strip()] = float(val) if sep else math.nan
        except ValueError:
            out[name.strip()] = math.nan
        if not math.isfinite(out[name.strip()]) or out[name.strip()] < 0:
            raise ConfigError(f"{SLOWDOWN_ENV}={text!r} must look like pmp=0.002 (test-only hook)")
    return out


def _with_slowdown(ctrl, seconds: float) -> None:
    inner = ctrl.step

    def slow_step(x0, target):
        res = inner(x0, target)
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:  # busy-wait: looks like a slower solver
            pass
        return res

    ctrl.step = slow_step


# ----------------------------------------------------------------------------- measuring
def measure_controller(name: str, slowdown: float = 0.0) -> dict[str, Any]:
    """The fixed workload of one controller (module docstring) → one baseline entry."""
    from .controllers import build_controller
    from .robot import load_undercarriage
    from .run import run_cell, run_settings
    from .scenario import load_scenario

    sc = load_scenario(WORKLOAD_SCENARIO)
    overrides = {"gap_every": 0}
    outcome = run_cell(sc, name, overrides)
    tr = outcome.trace
    m = outcome.metrics

    states = tr.x0[::STATE_STRIDE].copy()
    targets = [(float(p), float(q)) for p, q in tr.target[::STATE_STRIDE, 1:]]
    ctrl = build_controller(name, run_settings(sc, overrides), load_undercarriage(sc.robot))
    if slowdown > 0:
        _with_slowdown(ctrl, slowdown)

    steps: list[float] = []
    cal: list[float] = []
    for r in range(ROUNDS + 1):
        ctrl.reset()
        round_steps: list[float] = []
        round_cal: list[float] = []
        for i, (x0, target) in enumerate(zip(states, targets, strict=True)):
            t = time.perf_counter_ns()
            ctrl.step(x0, target)
            round_steps.append((time.perf_counter_ns() - t) * 1e-9)
            if (i + 1) % CHUNK == 0:
                _time_calibration(CAL_UNITS, round_cal)
        if r > 0:  # round 0 warms caches and lazily built objects
            steps += round_steps
            cal += round_cal
    step_median = statistics.median(steps)
    cal_median = statistics.median(cal)
    return {
        "norm_time_median": step_median / cal_median,
        "step_median_s": step_median,
        "calibration_median_s": cal_median,
        "timed_steps": len(steps),
        "iterations": int(np.sum(tr.iterations)),
        "closed_loop_cost": float(m["closed_loop_cost"]),
        "reach_times_s": list(m["reach_times_s"]),
        "success": bool(m["success"]),
    }


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b)):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return abs(a - b) <= ATOL + RTOL * max(abs(a), abs(b))


def compare_entry(now: dict[str, Any], base: dict[str, Any], threshold: float) -> list[str]:
    """Reasons the gate fails for one controller (empty: pass)."""
    problems = []
    for key, b in base.items():
        if key.startswith("norm_time") and key in now and b:
            ratio = now[key] / b
            if ratio > threshold:
                problems.append(f"{key} {ratio:.2f}× baseline (> {threshold:g}×)")
    if "iterations" in base and int(now["iterations"]) != int(base["iterations"]):
        problems.append(f"iterations {now['iterations']} != {base['iterations']}")
    if "closed_loop_cost" in base and not _close(now["closed_loop_cost"], base["closed_loop_cost"]):
        problems.append(
            f"closed_loop_cost {now['closed_loop_cost']:.12g} != {base['closed_loop_cost']:.12g}"
        )
    if "reach_times_s" in base:
        a, b = now["reach_times_s"], base["reach_times_s"]
        if len(a) != len(b) or not all(_close(x, y) for x, y in zip(a, b, strict=False)):
            problems.append(f"reach_times_s {_fmt_reach(a)} != {_fmt_reach(b)}")
    return problems


def _fmt_reach(r) -> str:
    return "[" + ", ".join("-" if t is None else f"{t:.3f}" for t in r) + "]"


def _select(spec: str | None) -> list[str]:
    from .controllers import availability, controller_names

    names = controller_names()
    if spec is None:
        return [n for n in names if availability(n)[0]]
    chosen = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [c for c in chosen if c not in names]
    if unknown or not chosen:
        raise ConfigError(
            f"unknown controller(s) {', '.join(unknown) or '(none given)'} in --controllers; "
            f"choose from: {', '.join(names)}"
        )
    for c in chosen:
        ok, hint = availability(c)
        if not ok:
            raise ConfigError(f"controller {c!r} is unavailable here ({hint}); leave it out")
    return chosen


def load_baseline(path: Path) -> dict[str, Any]:
    import json

    if not path.is_file():
        raise MpcBenchError(
            f"baseline {path} not found; run `mpc-bench regress --update` to create it"
        )
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("controllers"), dict):
            raise ValueError("no 'controllers' object")
    except (ValueError, AttributeError) as exc:
        raise MpcBenchError(
            f"baseline {path} is malformed ({exc}); rerun `mpc-bench regress --update`"
        ) from None
    return data


def main(args) -> int:
    if not (args.threshold > 1.0 and math.isfinite(args.threshold)):
        raise ConfigError(f"--threshold {args.threshold} must be a finite number > 1")
    path = Path(args.baseline)
    base = None if args.update else load_baseline(path)
    slow = parse_slowdown(os.environ.get(SLOWDOWN_ENV))
    names = _select(args.controllers)

    t0 = time.perf_counter()
    now = {n: measure_controller(n, slow.get(n, 0.0)) for n in names}
    elapsed = time.perf_counter() - t0

    if args.update:
        old = {}
        if path.is_file():
            try:
                old = load_baseline(path)["controllers"]
            except MpcBenchError:
                old = {}
        data = {
            "schema": SCHEMA,
            "workload": {
                "scenario": WORKLOAD_SCENARIO,
                "state_stride": STATE_STRIDE,
                "rounds": ROUNDS,
                "chunk": CHUNK,
                "calibration_units_per_chunk": CAL_UNITS,
                "rtol": RTOL,
                "atol": ATOL,
            },
            "environment": io.environment(),
            "controllers": {**old, **now},
        }
        io.atomic_write_json(path, data)
        _print_table(now, None, args.threshold)
        print(f"\nwrote baseline {path} ({len(now)} controllers, {elapsed:.1f} s)")
        return 0

    failed = _print_table(now, base["controllers"], args.threshold)
    verdict = "FAIL" if failed else "ok"
    print(f"\nregress: {verdict} ({len(now)} controllers, {elapsed:.1f} s, baseline {path})")
    return 1 if failed else 0


def _print_table(now, base, threshold) -> bool:
    header = f"{'controller':<10} {'norm time':>10} {'baseline':>10} {'ratio':>7} "
    header += f"{'step p50 ms':>11} {'iterations':>10} {'cl cost':>14}  verdict"
    print(header)
    print("-" * len(header))
    failed = False
    for n, e in now.items():
        b = None if base is None else base.get(n)
        if base is None:
            bt, ratio, verdict = "", "", "written"
        elif b is None:
            bt, ratio, verdict = "-", "-", "no baseline entry (run --update)"
        else:
            bt = f"{b.get('norm_time_median', math.nan):.3f}"
            ratio = f"{e['norm_time_median'] / b['norm_time_median']:.2f}"
            problems = compare_entry(e, b, threshold)
            failed |= bool(problems)
            verdict = "FAIL: " + "; ".join(problems) if problems else "ok"
        print(
            f"{n:<10} {e['norm_time_median']:>10.3f} {bt:>10} {ratio:>7} "
            f"{e['step_median_s'] * 1e3:>11.3f} {e['iterations']:>10} "
            f"{e['closed_loop_cost']:>14.8g}  {verdict}"
        )
    sys.stdout.flush()
    return failed
