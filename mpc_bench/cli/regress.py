"""`mpc-bench regress`: the CI regression gate (measure, compare with the baseline or rewrite)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from .. import tables


def add_arguments(p) -> None:
    from ..regress import (
        DEFAULT_BASELINE,
        DEFAULT_RELATIVE_THRESHOLD,
        DEFAULT_THRESHOLD,
        PROCESSES,
    )

    p.add_argument(
        "--baseline",
        default=DEFAULT_BASELINE,
        help=f"baseline JSON file (default {DEFAULT_BASELINE})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=DEFAULT_THRESHOLD,
        help=f"fail when a normalised time exceeds baseline × this (default {DEFAULT_THRESHOLD})",
    )
    p.add_argument(
        "--relative-threshold",
        type=float,
        default=DEFAULT_RELATIVE_THRESHOLD,
        help="fail when a step time relative to the other entries exceeds baseline × this "
        f"(default {DEFAULT_RELATIVE_THRESHOLD})",
    )
    p.add_argument(
        "--update", action="store_true", help="measure and rewrite the baseline, do not compare"
    )
    p.add_argument(
        "--add-state",
        default=None,
        metavar="FILE",
        help="add the machine state measured in FILE (written by `--update --baseline FILE` on "
        "the same code) to the baseline, do not measure",
    )
    p.add_argument(
        "--measurement",
        default=None,
        metavar="FILE",
        help="judge the run saved in FILE (written by `--update --baseline FILE`) against the "
        "baseline instead of measuring",
    )
    p.add_argument(
        "--controllers",
        default=None,
        help="comma-separated controllers (default: every available one)",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=PROCESSES,
        help="measure in this many fresh processes, one after the other, and take medians "
        f"(default {PROCESSES}; 1 measures in this process)",
    )


def main(args) -> int:
    from ..errors import ConfigError
    from ..regress import SLOWDOWN_ENV, add_state, parse_slowdown, run_gate, select

    path = Path(args.baseline)
    if args.add_state is not None:
        if args.update or args.measurement is not None:
            raise ConfigError(
                "--add-state only adds a saved state: leave out --update/--measurement"
            )
        base = add_state(path, Path(args.add_state))
        print(f"added the state of {args.add_state} to {path}: {len(base.states)} states")
        return 0
    res = run_gate(
        select(args.controllers),
        path,
        args.threshold,
        update=args.update,
        slowdown=parse_slowdown(os.environ.get(SLOWDOWN_ENV)),
        relative_threshold=args.relative_threshold,
        processes=args.processes,
        measurement=None if args.measurement is None else Path(args.measurement),
    )
    header = ["controller", "norm time", "baseline", "ratio", "relative", "step p50 [ms]"]
    header += ["iterations"]
    header += ["cl cost", "verdict"]
    rows = []
    for n, e in res.now.items():
        b = None if res.base is None else res.base.get(n)
        if res.base is None:
            bt, ratio, verdict = "", "", "written"
        elif b is None:
            bt, ratio, verdict = "-", "-", "FAIL: " + "; ".join(res.problems[n])
        else:
            bt = f"{b.norm_time_median:.3f}"
            ratio = f"{e.norm_time_median / b.norm_time_median:.2f}"
            verdict = "FAIL: " + "; ".join(res.problems[n]) if res.problems[n] else "ok"
        rows.append(
            [
                n,
                f"{e.norm_time_median:.3f}",
                bt,
                ratio,
                f"{res.relative[n]:.2f}" if n in res.relative else "",
                f"{e.step_median_s * 1e3:.3f}",
                str(e.iterations),
                f"{e.closed_loop_cost:.8g}" if math.isfinite(e.closed_loop_cost) else "nan",
                verdict,
            ]
        )
    print(tables.terminal(header, rows))
    if args.update:
        print(f"\nwrote baseline {path} ({len(res.now)} controllers, {res.elapsed_s:.1f} s)")
        return 0
    if not res.calibrated:
        print(
            "\nthe calibrated check was not made: the baseline was measured on other BLAS "
            "kernels (OPENBLAS_CORETYPE or another CPU's); the deterministic figures decide"
        )
    if not res.relative:
        alone = "the calibrated check alone decides" if res.calibrated else "nor this one"
        print(
            "\nthe cross-normalised check was not made (a baseline from another CPU, or fewer "
            f"than 3 entries in both): {alone}"
        )
    if res.state is not None:
        k, n_states, speed = res.state
        print(
            f"\ncompared with baseline state {k + 1} of {n_states}, the nearest in the machine's "
            f"speed (calibration {speed:.2f}× its)"
        )
    verdict = "FAIL" if res.failed else "ok"
    count = len(res.now)
    print(f"\nregress: {verdict} ({count} controllers, {res.elapsed_s:.1f} s, baseline {path})")
    return 1 if res.failed else 0
