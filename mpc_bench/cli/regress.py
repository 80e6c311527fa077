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
    from ..regress import SLOWDOWN_ENV, parse_slowdown, run_gate, select

    path = Path(args.baseline)
    res = run_gate(
        select(args.controllers),
        path,
        args.threshold,
        update=args.update,
        slowdown=parse_slowdown(os.environ.get(SLOWDOWN_ENV)),
        relative_threshold=args.relative_threshold,
        processes=args.processes,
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
    if not res.relative:
        print(
            "\nthe cross-normalised check was not made (a baseline from another CPU, or fewer "
            "than 3 entries in both): the calibrated check alone decides"
        )
    verdict = "FAIL" if res.failed else "ok"
    count = len(res.now)
    print(f"\nregress: {verdict} ({count} controllers, {res.elapsed_s:.1f} s, baseline {path})")
    return 1 if res.failed else 0
