"""`mpc-bench regress`: the CI regression gate (measure, compare with the baseline or rewrite)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from ..store import tables


def add_arguments(p) -> None:
    from ..jobs.regress import (
        DEFAULT_BASELINE,
        DEFAULT_RELATIVE_THRESHOLD,
        DEFAULT_THRESHOLD,
        PROCESSES,
    )
    from ..jobs.regress_icount import DEFAULT_BASELINE as ICOUNT_BASELINE
    from ..jobs.regress_icount import DEFAULT_JOBS
    from ..jobs.regress_icount import DEFAULT_THRESHOLD as ICOUNT_THRESHOLD

    p.add_argument(
        "--counter",
        choices=("time", "instructions"),
        default="time",
        help="time: the wall-time gate (CPU time, normalised); instructions: instructions per "
        "step counted under valgrind (docs/results.md, 'Instruction gate')",
    )
    p.add_argument(
        "--baseline",
        default=None,
        help=f"baseline JSON file (default {DEFAULT_BASELINE}; with --counter instructions "
        f"{ICOUNT_BASELINE})",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="fail when a normalised time exceeds baseline × this (default "
        f"{DEFAULT_THRESHOLD}; with --counter instructions: instructions per step, default "
        f"{ICOUNT_THRESHOLD})",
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
        "--time-anyway",
        action="store_true",
        help="measure the step times even against a baseline from another CPU, where they "
        "are shown but not judged (by default only the deterministic figures are measured "
        "there)",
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
    p.add_argument(
        "--runs",
        type=int,
        default=1,
        help="--counter instructions: count every entry this many times (the baseline keeps "
        "every run, so its spread shows; default 1)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=DEFAULT_JOBS,
        help=f"--counter instructions: valgrind children at a time (default {DEFAULT_JOBS})",
    )


def main(args) -> int:
    from ..errors import ConfigError
    from ..jobs.regress import (
        DEFAULT_BASELINE,
        DEFAULT_THRESHOLD,
        SLOWDOWN_ENV,
        add_state,
        parse_slowdown,
        run_gate,
        select,
    )

    if args.counter == "instructions":
        return _instructions(args)
    if args.runs != 1 or args.jobs != _default_jobs():
        raise ConfigError("--runs and --jobs belong to --counter instructions")
    path = Path(args.baseline or DEFAULT_BASELINE)
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    if args.time_anyway and (args.update or args.measurement or args.add_state):
        raise ConfigError(
            "--time-anyway belongs to a gate run that measures and judges: leave out "
            "--update/--measurement/--add-state (they always time, or time nothing)"
        )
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
        threshold,
        update=args.update,
        slowdown=parse_slowdown(os.environ.get(SLOWDOWN_ENV)),
        relative_threshold=args.relative_threshold,
        processes=args.processes,
        measurement=None if args.measurement is None else Path(args.measurement),
        time_anyway=args.time_anyway,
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
        elif not res.timed:
            bt, ratio = "-", "-"
            verdict = "FAIL: " + "; ".join(res.problems[n]) if res.problems[n] else "ok"
        else:
            bt = f"{b.norm_time_median:.3f}"
            ratio = f"{e.norm_time_median / b.norm_time_median:.2f}"
            verdict = "FAIL: " + "; ".join(res.problems[n]) if res.problems[n] else "ok"
        rows.append(
            [
                n,
                f"{e.norm_time_median:.3f}" if res.timed else "-",
                bt,
                ratio,
                f"{res.relative[n]:.2f}" if n in res.relative else "",
                f"{e.step_median_s * 1e3:.3f}" if res.timed else "-",
                str(e.iterations),
                f"{e.closed_loop_cost:.8g}" if math.isfinite(e.closed_loop_cost) else "nan",
                verdict,
            ]
        )
    print(tables.terminal(header, rows))
    if args.update:
        print(f"\nwrote baseline {path} ({len(res.now)} controllers, {res.elapsed_s:.1f} s)")
        return 0
    if not res.timed:
        print(
            f"\nthe step times were not measured: the baseline was measured on another CPU "
            f"({res.baseline_cpu}), and both timing checks need the baseline's CPU; the "
            "deterministic figures decide (`--time-anyway` measures the times, shown and not "
            "judged)"
        )
    elif not res.calibrated:
        print(
            "\nthe calibrated check was not made: the baseline was measured on another CPU "
            "(or does not name its CPU) or on other BLAS kernels (OPENBLAS_CORETYPE); the "
            "deterministic figures decide"
        )
    if res.timed and not res.relative:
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


def _default_jobs() -> int:
    from ..jobs.regress_icount import DEFAULT_JOBS

    return DEFAULT_JOBS


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def _instructions(args) -> int:
    """`mpc-bench regress --counter instructions` (mpc_bench.jobs.regress_icount)."""
    import sys

    from ..errors import ConfigError
    from ..jobs.regress import DEFAULT_RELATIVE_THRESHOLD, PROCESSES
    from ..jobs.regress_icount import (
        DEFAULT_BASELINE,
        DEFAULT_THRESHOLD,
        SLOWDOWN_ENV,
        parse_slowdown,
        run_gate,
        select,
        unavailable,
    )

    timing_only = [
        ("--add-state", args.add_state is not None),
        ("--measurement", args.measurement is not None),
        ("--relative-threshold", args.relative_threshold != DEFAULT_RELATIVE_THRESHOLD),
        ("--processes", args.processes != PROCESSES),
        ("--time-anyway", args.time_anyway),
    ]
    given = [o for o, on in timing_only if on]
    if given:
        raise ConfigError(f"{', '.join(given)} belong to the time gate, not --counter instructions")
    path = Path(args.baseline or DEFAULT_BASELINE)
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    names = select(args.controllers)
    slowdown = parse_slowdown(os.environ.get(SLOWDOWN_ENV))
    why = unavailable()
    if why is not None:
        if _in_ci():
            print(f"regress --counter instructions: FAIL, cannot run in CI: {why}", file=sys.stderr)
            return 1
        print(f"regress --counter instructions: not run ({why})")
        return 0
    res = run_gate(
        names,
        path,
        threshold,
        update=args.update,
        runs=args.runs,
        jobs=args.jobs,
        slowdown=slowdown,
    )
    if res.not_judged is not None:
        verdict = "FAIL (not judged, and CI needs this key)" if _in_ci() else "not judged"
        print(f"regress --counter instructions: {verdict}: {res.not_judged}")
        return 1 if _in_ci() else 0
    header = ["controller", "instr/step", "baseline", "ratio", "runs spread", "iter", "verdict"]
    rows = []
    for n in names:
        e = res.now.get(n)
        b = None if res.base is None else res.base.entries.get(n)
        spread = f"{max(e.runs) / min(e.runs):.6f}" if e is not None and len(e.runs) > 1 else ""
        if res.base is None and e is not None:
            verdict = "written"
        else:
            verdict = "FAIL: " + "; ".join(res.problems[n]) if res.problems.get(n) else "ok"
        rows.append(
            [
                n,
                "-" if e is None else f"{e.instructions_per_step:,.0f}",
                "" if b is None else f"{b.instructions_per_step:,.0f}",
                f"{res.ratios[n]:.5f}" if n in res.ratios else "",
                spread,
                "" if e is None else str(e.iterations),
                verdict,
            ]
        )
    print(tables.terminal(header, rows))
    print(f"\nkey: {res.key.summary()}")
    if args.update:
        print(f"wrote {path} ({len(res.now)} entries, {res.elapsed_s:.1f} s)")
        return 0
    verdict = "FAIL" if res.failed else "ok"
    print(
        f"regress --counter instructions: {verdict} ({len(names)} entries, threshold "
        f"{res.threshold:g}, {res.elapsed_s:.1f} s, baseline {path})"
    )
    return 1 if res.failed else 0
