"""The CI regression gate (`mpc-bench regress`): normalised step time and deterministic figures.

A fixed, small workload per gate entry: every controller, and for the controllers with a
compiled tier (:data:`COMPILED`) also ``name[c]`` (``backend=c``) where a C compiler is found:

1. a closed loop on the shipped scenario ``fig4_four_targets`` (no gaps, the entry's backend)
   gives the deterministic figures: total iterations, closed-loop cost and reach times;
2. the MPC states x_0 of every ``STATE_STRIDE``-th step of that loop (100 states) are replayed
   through ``controller.step`` in ``ROUNDS`` rounds after one warm-up round (every controller
   is reset before each round, so warm starts are the same every round).  The entries are
   **interleaved**: a round replays ``CHUNK`` states of every entry in turn (the order rotated
   from round to round), and after each such chunk a chunk of a fixed calibration unit of that
   entry's tier is timed: for a numpy entry a numpy kernel (:func:`calibration_unit`), for a
   compiled entry a small C loop (:func:`mpc_bench.codegen.timing.c_calibration_unit`).  A
   drift of the machine's speed, at any time scale longer than a few chunks, then hits every
   entry and every calibration alike.  Everything is timed by this thread's CPU time
   (``thread_time_ns``), not the wall clock: a preemption then costs the measurement nothing.
   Per entry, ``step_cpu_s`` is the mean over states of the median over rounds of that
   state's step CPU time (the same state is the same work every round, so the per-state median
   drops the rounds a neighbour disturbed);
3. while timing, the process is pinned to one CPU and the garbage collector is off
   (:func:`quiet_cpu`);
4. two checks per entry.  The **calibrated** check: ``norm_time_median`` = ``step_cpu_s`` /
   median calibration CPU time, against the baseline's, fails above ``--threshold``
   (:data:`DEFAULT_THRESHOLD`); it catches a slowdown of everything, numpy itself included.
   The **cross-normalised** check (:func:`relative_ratios`): an entry's ``step_cpu_s`` over the
   geometric mean of the other entries' of its tier measured in the same run
   (:func:`normalising_groups`: the compiled entries normalise each other, the rest the rest),
   against the same ratio in the baseline, fails above ``--relative-threshold``
   (:data:`DEFAULT_RELATIVE_THRESHOLD`).  Controller work normalises controller work far
   better than a synthetic unit does, so this check is the sharp one for a slowdown of one
   controller (docs/benchmark.md, "Regression gate", has the measured catch and false-alarm
   rates).  The
   controllers' speed ratios are a property of the CPU, so the check is made only against a
   baseline measured on the same CPU model and core count (:func:`same_machine`); on another,
   the calibrated check alone decides.  The calibrated check in turn is made only on the
   baseline's BLAS kernels (:func:`same_kernels`): its unit is a numpy kernel, whose speed
   relative to the controllers changes with ``OPENBLAS_CORETYPE``.

5. the whole measurement runs in ``--processes`` (:data:`PROCESSES`) fresh processes one after
   the other (:func:`measure_processes`): what one process measures depends on where its code
   and data landed in memory, and between processes an entry's relative time varied by about
   ±10 % on unchanged code.  The calibrated check takes the median over the processes; the
   cross-normalised one forms each entry's relative time within each process (whose entries
   were measured interleaved) and takes the median of those, in the baseline as in the run
   (:func:`relative_ratios`).  The deterministic figures must agree between the processes.

6. **machine states**: this machine switches, for minutes at a time, between states in which
   the calibration units run about 1.7x apart and the controllers do not slow alike.  A
   baseline therefore holds one or more measured states (:attr:`Baseline.states`; ``--update``
   writes one, :func:`add_state` adds another measured into a file), and a run is compared
   with the state whose calibration speed is nearest to its own (:func:`nearest_state`).

7. **where the times are judged**: both checks need a baseline from this CPU (step 4).
   Against one from another CPU (:func:`same_machine`) no time could be judged, so none is
   measured: :func:`figure_processes` runs the closed loops in two fresh processes side by
   side, and their deterministic figures (which must agree) decide; ``time_anyway`` (the
   CLI's ``--time-anyway``) measures the times anyway, shown and not judged.

Thresholds (what CI runs with): :data:`DEFAULT_THRESHOLD` = 1.5 for the calibrated check, whose
spread (calibrated ratios 0.86-1.22 on unchanged code) rules out anything near 1.2;
:data:`DEFAULT_RELATIVE_THRESHOLD` = 1.15 for the cross-normalised one.  On the quiet machine,
against the committed two-state baseline, 20 runs on unchanged code read at most 1.117 and 11
runs each slowing one entry 1.25x read 1.177-1.356 for the slowed entry (docs/benchmark.md,
"Regression gate"): 0 false alarms and 11 of 11 caught at 1.15.

The gate fails (exit 1) when a normalised time exceeds ``baseline × threshold``, a
cross-normalised ratio exceeds the relative threshold, or a deterministic figure changed:
total iterations within ``ITER_RTOL`` (1 %), closed-loop cost and reach times within ``RTOL``
(relative) / ``ATOL`` (absolute) for a well-posed entry.  A rounding-sensitive entry (fixed-step
``pmp``, :func:`mpc_bench.store.ensemble_stats.fixed_step_sensitive`) amplifies rounding: its closed
loop is one draw of a distribution that another CPU's BLAS kernels draw differently, so its baseline
holds an ensemble band (``--update`` runs :data:`BAND_MEMBERS` members under
``perturb=initial``) and its cost and reach times are judged by that band, widened by
:data:`BAND_COST_FACTOR` and :data:`BAND_REACH_S` (docs/ensembles.md).

``MPC_BENCH_TEST_SLOWDOWN="pmp=0.002[,name=x1.25...]"`` is a **test-only** hook: it adds that
many seconds of busy CPU time to every timed step of the named controller, or with ``xF`` makes
each step burn F times its own CPU time (by wrapping its ``step`` here, nowhere else), so the
tests and the catch-rate measurement can show that the gate catches a slowdown.  Never set it
otherwise.
"""

from __future__ import annotations

import gc
import math
import os
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import inputs
from ..errors import BaselineError, ConfigError, GateFailed, MpcBenchError
from ..store import atomic

SCHEMA = 4
DEFAULT_BASELINE = "results/baseline.json"
DEFAULT_THRESHOLD = 1.5
#: threshold of the cross-normalised check (module docstring, step 4)
DEFAULT_RELATIVE_THRESHOLD = 1.15
#: the cross-normalised check needs at least this many entries in both now and the baseline
MIN_RELATIVE = 3
WORKLOAD_SCENARIO = "fig4_four_targets"
STATE_STRIDE = 5  #: replay every 5th state of the closed loop (500 steps -> 100 states)
ROUNDS = 7  #: timed replay rounds (after one warm-up round)
#: measuring processes per gate run (module docstring, step 5); ``--processes`` sets it
PROCESSES = 3
CHUNK = 10  #: controller steps between two calibration chunks
CAL_UNITS = 5  #: calibration units per calibration chunk (the first one is a warm-up)
RTOL = 1e-6  #: relative tolerance of closed-loop cost and reach times
#: relative tolerance of the total iterations: a converged solver's stopping test at the
#: rounding floor ends a few steps an iteration earlier or later under another CPU's BLAS
#: kernels (converged sqp on fig4: 1170 against 1172 of 500 steps under OpenBLAS Sandybridge)
ITER_RTOL = 0.01
ATOL = 1e-9  #: absolute tolerance of the same [s or cost units]
SLOWDOWN_ENV = "MPC_BENCH_TEST_SLOWDOWN"
#: controllers with a compiled tier; the gate times them as ``name[c]`` too (compiler present)
COMPILED = ("pmp", "sqp", "sqp-rti")
COMPILED_SUFFIX = "[c]"


def split_entry(entry: str) -> tuple[str, dict[str, Any]]:
    """``"pmp[c]"`` -> ("pmp", {"backend": "c"}); a plain name runs with its defaults (numpy)."""
    if entry.endswith(COMPILED_SUFFIX):
        return entry[: -len(COMPILED_SUFFIX)], {"backend": "c"}
    return entry, {}


# ----------------------------------------------------------------------------- calibration
_RNG = np.random.default_rng(12345)
_CAL_A = _RNG.standard_normal((24, 24))
_CAL_A = _CAL_A @ _CAL_A.T + 24 * np.eye(24)  # SPD, well conditioned
_CAL_B = _RNG.standard_normal((24, 2))
_CAL_V = _RNG.standard_normal(64)


def calibration_unit() -> float:
    """A fixed mix of small dense solves, matmuls and elementwise work, like one MPC step."""
    acc = 0.0
    x: np.ndarray = _CAL_B
    v: np.ndarray = _CAL_V
    for _ in range(12):
        x = np.linalg.solve(_CAL_A, x + 0.01)
        v = np.tanh(v * 0.9 + 0.1) + np.sqrt(np.abs(v) + 1.0)
        acc += float(x[0, 0]) + float(v.sum()) + float((_CAL_A @ x).sum())
    return acc


def _time_calibration(n: int, out: list[float], unit=calibration_unit) -> None:
    # the first unit after a controller chunk runs on caches the controller left behind
    unit()
    for _ in range(n - 1):
        t = time.thread_time_ns()
        unit()
        out.append((time.thread_time_ns() - t) * 1e-9)


# ----------------------------------------------------------------------------- test hook
@dataclass(frozen=True)
class Slowdown:
    """A test-only slowdown of one controller's step (module docstring)."""

    seconds: float = 0.0  #: busy CPU time added to every step [s]
    factor: float = 1.0  #: every step burns this times its own CPU time


def parse_slowdown(text: str | None) -> dict[str, Slowdown]:
    """``"pmp=0.002,ipopt=x1.25"`` -> {controller: Slowdown}; test-only (module docstring)."""
    out: dict[str, Slowdown] = {}
    bad = ConfigError(f"{SLOWDOWN_ENV}={text!r} must look like pmp=0.002 or pmp=x1.25 (test-only)")
    for item in (text or "").split(","):
        if not item.strip():
            continue
        name, sep, val = item.partition("=")
        val = val.strip()
        try:
            v = float(val[1:] if val.startswith("x") else val) if sep else math.nan
        except ValueError:
            raise bad from None
        if not math.isfinite(v) or v < (1.0 if val.startswith("x") else 0.0):
            raise bad
        out[name.strip()] = Slowdown(factor=v) if val.startswith("x") else Slowdown(seconds=v)
    return out


def _with_slowdown(ctrl, slow: Slowdown) -> None:
    inner = ctrl.step

    def slow_step(x0, target):
        c = time.thread_time()
        res = inner(x0, target)
        extra = slow.seconds + (slow.factor - 1.0) * (time.thread_time() - c)
        end = time.thread_time() + extra
        while time.thread_time() < end:  # burn CPU: looks like a slower solver
            pass
        return res

    ctrl.step = slow_step


# ----------------------------------------------------------------------------- measuring
@dataclass(frozen=True)
class BaselineEntry:
    """The gate's measurement of one controller (one entry of the baseline)."""

    norm_time_median: float  #: median step CPU time / median calibration CPU time [1]
    step_cpu_s: float  #: mean over states of the median over rounds of the step CPU time [s]
    #: ``step_cpu_s`` of each measuring process, in the order they ran [s]
    step_cpu_runs_s: tuple[float, ...]
    step_median_s: float  #: median step wall time of the replay [s]
    calibration_median_s: float  #: median CPU time of one calibration unit [s]
    timed_steps: int  #: controller steps timed
    iterations: int  #: total iterations of the closed loop (deterministic)
    closed_loop_cost: float  #: of the closed loop (deterministic)
    reach_times_s: tuple[float | None, ...]  #: of the closed loop (deterministic) [s]
    success: bool
    #: a rounding-sensitive entry's (:func:`~mpc_bench.store.ensemble_stats.fixed_step_sensitive`)
    #: band of closed-loop cost, (lo, hi) over :data:`BAND_MEMBERS` members under
    #: ``perturb=initial`` (empty: the entry is well posed and its figures are compared within
    #: RTOL/ATOL)
    cost_band: tuple[float, ...] = ()
    #: the same entry's reach times, (lo, hi) per judged set point flattened; null: some
    #: member never reached it
    reach_band_s: tuple[float | None, ...] = ()
    #: ``calibration_median_s`` of each measuring process, in the order of
    #: ``step_cpu_runs_s`` [s] (empty in baselines written before it was kept): with both,
    #: ``norm_time_median`` can be recomputed exactly (:func:`consistency_problems`)
    calibration_runs_s: tuple[float, ...] = ()


@contextmanager
def quiet_cpu() -> Iterator[None]:
    """Pin this process to one CPU and switch the garbage collector off while timing.

    Pinning stops the scheduler from migrating the process between the two cores mid-round (a
    migration leaves the caches cold for the next steps); a collection would land in whichever
    step or calibration unit happens to allocate the last object.  Both are restored after."""
    affinity = getattr(os, "sched_getaffinity", None)
    before = affinity(0) if affinity is not None else None
    if before:
        try:
            os.sched_setaffinity(0, {max(before)})
        except OSError:
            before = None
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        if before:
            os.sched_setaffinity(0, before)


@dataclass
class _Entry:
    """One gate entry prepared for timing: its controller, the replayed states, its figures."""

    name: str
    ctrl: Any
    states: np.ndarray
    targets: list[tuple[float, float]]
    unit: Any  #: the calibration unit of its tier
    figures: dict[str, Any]
    per_round: list[list[float]]  #: [round][state] step CPU time [s]
    steps: list[float]  #: step wall times of the timed rounds [s]
    cal: list[float]  #: calibration-unit CPU times [s]


@dataclass(frozen=True)
class _Loop:
    """The closed loop of one entry: the states to replay and its deterministic figures."""

    states: np.ndarray
    targets: list[tuple[float, float]]
    figures: dict[str, Any]


def _closed_loop(name: str) -> _Loop:
    """The closed loop of one entry on the workload scenario (no gaps, the entry's backend)."""
    from ..sim.scenario import load_scenario
    from .cell import run_cell

    controller, backend = split_entry(name)
    outcome = run_cell(
        load_scenario(WORKLOAD_SCENARIO), controller, {"gap_every": 0, **backend}, keep_steps=True
    )
    tr, m = outcome.trace, outcome.metrics
    return _Loop(
        states=tr.x0[::STATE_STRIDE].copy(),
        targets=[(float(p), float(q)) for p, q in tr.target[::STATE_STRIDE, 1:]],
        figures={
            "iterations": int(np.sum(tr.iterations)),
            "closed_loop_cost": float(m.closed_loop_cost),
            "reach_times_s": tuple(m.reach_times_s),
            "success": bool(m.success),
        },
    )


def _prepare(name: str, slowdown: Slowdown | None) -> _Entry:
    """The closed loop of one entry (its deterministic figures and the states to replay) and
    the controller that replays them."""
    from ..controllers import build_controller
    from ..model.robot import load_undercarriage
    from ..sim.scenario import load_scenario
    from .cell import run_settings

    loop = _closed_loop(name)
    sc = load_scenario(WORKLOAD_SCENARIO)
    controller, backend = split_entry(name)
    settings = run_settings(sc, {"gap_every": 0, **backend})
    ctrl = build_controller(controller, settings, load_undercarriage(sc.robot))
    if slowdown is not None:
        _with_slowdown(ctrl, slowdown)
    unit = calibration_unit
    if backend:
        from ..codegen.timing import c_calibration_unit

        unit = c_calibration_unit()
    return _Entry(
        name=name,
        ctrl=ctrl,
        states=loop.states,
        targets=loop.targets,
        unit=unit,
        figures=loop.figures,
        per_round=[],
        steps=[],
        cal=[],
    )


def measure_entries(
    names: list[str], slowdowns: dict[str, Slowdown] | None = None
) -> dict[str, BaselineEntry]:
    """The fixed workload of every gate entry, **interleaved** (module docstring, step 2).

    Round r replays, chunk by chunk, ``CHUNK`` states of every entry in turn (the order rotated
    by r), each chunk followed by calibration units of its entry's tier: a drift of the
    machine's speed then hits every entry and its calibration alike, which is what makes the
    cross-normalised check (:func:`relative_ratios`) sharp."""
    slow = slowdowns or {}
    entries = [_prepare(n, slow.get(n)) for n in names]
    with quiet_cpu():
        for r in range(ROUNDS + 1):
            for e in entries:
                e.ctrl.reset()
            order = entries[r % len(entries) :] + entries[: r % len(entries)]
            # per entry: step CPU, step wall and calibration times of this round [s]
            rounds: dict[str, tuple[list[float], list[float], list[float]]] = {
                e.name: ([], [], []) for e in entries
            }
            n_states = max(len(e.states) for e in entries)
            for c0 in range(0, n_states, CHUNK):
                for e in order:
                    cpu, wall, cal = rounds[e.name]
                    for i in range(c0, min(c0 + CHUNK, len(e.states))):
                        t, c = time.perf_counter_ns(), time.thread_time_ns()
                        e.ctrl.step(e.states[i], e.targets[i])
                        cpu.append((time.thread_time_ns() - c) * 1e-9)
                        wall.append((time.perf_counter_ns() - t) * 1e-9)
                    _time_calibration(CAL_UNITS, cal, e.unit)
            if r > 0:  # round 0 warms caches and lazily built objects
                for e in entries:
                    cpu, wall, cal = rounds[e.name]
                    e.per_round.append(cpu)
                    e.steps += wall
                    e.cal += cal
    out = {}
    for e in entries:
        by_state = [statistics.median(col) for col in zip(*e.per_round, strict=True)]
        step_cpu = statistics.fmean(by_state)
        out[e.name] = BaselineEntry(
            norm_time_median=step_cpu / statistics.median(e.cal),
            step_cpu_s=step_cpu,
            step_cpu_runs_s=(step_cpu,),
            step_median_s=statistics.median(e.steps),
            calibration_median_s=statistics.median(e.cal),
            calibration_runs_s=(statistics.median(e.cal),),
            timed_steps=len(e.steps),
            **e.figures,
        )
    return out


def in_fresh_processes(fn: Any, args: tuple, runs: int, side_by_side: int) -> list[Any]:
    """``fn(*args)`` ``runs`` times, each in a new (spawned) process, ``side_by_side`` at a time
    (1: one after the other); Ctrl-C or a raise ends the workers too."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from .executor import LocalExecutor, _worker_init

    ex = ProcessPoolExecutor(
        max_workers=side_by_side,
        mp_context=mp.get_context("spawn"),
        initializer=_worker_init,
        max_tasks_per_child=1,  # every run starts in a new process
    )
    try:
        futs = [ex.submit(fn, *args) for _ in range(runs)]
        out = [f.result() for f in futs]
    except BaseException:
        LocalExecutor._end_pool(ex)
        raise
    ex.shutdown(wait=True)
    return out


def measure_processes(
    names: list[str], slowdowns: dict[str, Slowdown] | None = None, processes: int = PROCESSES
) -> tuple[dict[str, BaselineEntry], list[str]]:
    """:func:`measure_entries` in ``processes`` fresh processes, one after the other (module
    docstring, step 5), combined by :func:`combine_runs`: (entries, the entries whose
    deterministic figures differed between processes).  ``processes = 1`` measures in this
    process."""
    if int(processes) != processes or processes < 1:
        raise ConfigError(f"--processes {processes} must be an integer >= 1")
    if processes == 1:
        return combine_runs([measure_entries(names, slowdowns)])
    # one after the other: a measurement times alone
    runs = in_fresh_processes(measure_entries, (names, slowdowns), int(processes), 1)
    return combine_runs(runs)


_FIGURES = ("iterations", "closed_loop_cost", "reach_times_s", "success")


def combine_runs(
    runs: list[dict[str, BaselineEntry]],
) -> tuple[dict[str, BaselineEntry], list[str]]:
    """One entry per controller from the runs of several processes: the medians over them of
    the calibrated time, the step CPU time, the step wall time and the calibration time; every
    run's step CPU time (``step_cpu_runs_s``, what the cross-normalised check uses); the
    deterministic figures of the first run, and the names whose figures differ between runs
    (the same code on the same machine must reproduce them)."""
    import dataclasses

    out = {}
    for n in runs[0]:
        es = [r[n] for r in runs]
        out[n] = dataclasses.replace(
            es[0],
            norm_time_median=statistics.median(e.norm_time_median for e in es),
            step_cpu_s=statistics.median(e.step_cpu_s for e in es),
            step_cpu_runs_s=tuple(e.step_cpu_s for e in es),
            step_median_s=statistics.median(e.step_median_s for e in es),
            calibration_median_s=statistics.median(e.calibration_median_s for e in es),
            calibration_runs_s=tuple(e.calibration_median_s for e in es),
            timed_steps=sum(e.timed_steps for e in es),
        )
    return out, differing(runs)


def differing(runs: list[dict[str, BaselineEntry]]) -> list[str]:
    """The entries whose deterministic figures differ between the runs of several processes
    (the same code on the same machine must reproduce them)."""
    first = runs[0]
    return [
        n
        for n, e in first.items()
        if any(any(getattr(r[n], f) != getattr(e, f) for f in _FIGURES) for r in runs[1:])
    ]


#: the problem of an entry whose figures differed between the measuring processes
DIFFER = "deterministic figures differ between the measuring processes"

#: processes that run the closed loops side by side when the times are not measured
#: (:func:`figure_processes`): two, so the figures are still checked to reproduce
FIGURE_PROCESSES = 2


def measure_figures(names: list[str]) -> dict[str, BaselineEntry]:
    """The deterministic figures of every entry, nothing timed: the timing fields are NaN
    and ``timed_steps`` is 0 (the gate on a CPU its baseline was not measured on, where no
    time could be judged; module docstring, step 7)."""
    nan = math.nan
    out = {}
    for n in names:
        loop = _closed_loop(n)
        out[n] = BaselineEntry(
            norm_time_median=nan,
            step_cpu_s=nan,
            step_cpu_runs_s=(),
            step_median_s=nan,
            calibration_median_s=nan,
            timed_steps=0,
            **loop.figures,
        )
    return out


def figure_processes(
    names: list[str], processes: int = FIGURE_PROCESSES
) -> tuple[dict[str, BaselineEntry], list[str]]:
    """:func:`measure_figures` in ``min(processes, 2)`` fresh processes side by side (nothing
    is timed, so they may share the machine), combined like :func:`measure_processes`:
    (entries, the entries whose figures differed between the processes)."""
    if int(processes) != processes or processes < 1:
        raise ConfigError(f"--processes {processes} must be an integer >= 1")
    k = min(int(processes), FIGURE_PROCESSES)
    if k == 1:
        return measure_figures(names), []
    runs = in_fresh_processes(measure_figures, (names,), k, k)
    return runs[0], differing(runs)


def tier(entry: str) -> str:
    """The tier of a gate entry: ``"c"`` for a compiled one (``name[c]``), else ``"numpy"``
    (the tier of its calibration unit, too)."""
    return "c" if entry.endswith(COMPILED_SUFFIX) else "numpy"


def normalising_groups(common: list[str]) -> list[tuple[list[str], list[str]]]:
    """(entries, the entries that normalise them) of the cross-normalised check.

    Each tier with at least :data:`MIN_RELATIVE` entries normalises its own: the compiled
    kernels and the interpreted controllers do not speed up alike when the machine changes
    state (docs/benchmark.md, "Regression gate"), so a normaliser of the same kind of code
    cancels more of such a change.  The entries of a smaller tier are normalised by every entry."""
    tiers: dict[str, list[str]] = {}
    for n in common:
        tiers.setdefault(tier(n), []).append(n)
    groups, rest = [], []
    for members in tiers.values():
        if len(members) >= MIN_RELATIVE:
            groups.append((members, members))
        else:
            rest += members
    if rest:
        groups.append((rest, common))
    return groups


def relative_ratios(
    now: dict[str, BaselineEntry], base: dict[str, BaselineEntry]
) -> dict[str, float]:
    """Per entry: its step CPU time relative to the geometric mean of the *other* entries of
    its tier (:func:`normalising_groups`), now against the baseline (the cross-normalised
    check; module docstring, step 4).

    Only entries in both are used, and only when there are at least :data:`MIN_RELATIVE` of
    them.  Leaving an entry out of its own normaliser makes a slowdown of one controller by F
    read as exactly F.  With several measuring processes the relative time is formed within
    each process (whose entries were measured interleaved) and the median over the processes
    is taken, on both sides (:func:`_relative_logs`)."""
    common = [n for n in now if n in base]
    if len(common) < MIN_RELATIVE:
        return {}
    out = {}
    for members, normalisers in normalising_groups(common):
        r_now = _relative_logs(now, members, normalisers)
        r_base = _relative_logs(base, members, normalisers)
        out.update({n: math.exp(r_now[n] - r_base[n]) for n in members})
    return {n: out[n] for n in common}


def _relative_logs(
    entries: dict[str, BaselineEntry], members: list[str], normalisers: list[str]
) -> dict[str, float]:
    """Per entry of ``members``: the median over measuring processes of log(its step CPU
    time) minus the mean log of the other ``normalisers``' in the same process.  Process p of
    every entry is its p-th run (a baseline written for all entries at once, as ``--update``
    does); runs beyond the shortest entry's are left out."""
    used = list(dict.fromkeys([*members, *normalisers]))
    runs = min(len(entries[n].step_cpu_runs_s) for n in used)
    by_entry: dict[str, list[float]] = {n: [] for n in members}
    for p in range(runs):
        logs = {n: math.log(entries[n].step_cpu_runs_s[p]) for n in used}
        total = sum(logs[n] for n in normalisers)
        for n in members:
            own = n in normalisers  # leave the entry out of its own normaliser
            by_entry[n].append(logs[n] - (total - own * logs[n]) / (len(normalisers) - own))
    return {n: statistics.median(v) for n, v in by_entry.items()}


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b)):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return abs(a - b) <= ATOL + RTOL * max(abs(a), abs(b))


def compare_entry(
    now: BaselineEntry,
    base: BaselineEntry,
    threshold: float,
    relative: float | None = None,
    relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD,
) -> list[str]:
    """Reasons the gate fails for one controller (empty: pass); ``relative`` is its ratio from
    :func:`relative_ratios` (None: too few entries for the cross-normalised check)."""
    problems = []
    ratio = now.norm_time_median / base.norm_time_median
    if ratio > threshold:
        problems.append(f"norm_time_median {ratio:.2f}× baseline (> {threshold:g}×)")
    if relative is not None and relative > relative_threshold:
        problems.append(
            f"step time relative to the other entries {relative:.2f}× baseline "
            f"(> {relative_threshold:g}×)"
        )
    return problems + figure_problems(now, base)


def figure_problems(now: BaselineEntry, base: BaselineEntry) -> list[str]:
    """How the deterministic figures of ``now`` differ from ``base``'s (empty: they agree).

    A rounding-sensitive entry (one whose baseline holds a band) is judged by its band: its
    closed-loop cost and reach times are one sample of a distribution that another CPU's BLAS
    kernels draw differently (docs/ensembles.md)."""
    problems = []
    if abs(now.iterations - base.iterations) > ITER_RTOL * base.iterations:
        problems.append(
            f"iterations {now.iterations} != {base.iterations} (more than {ITER_RTOL:.0%} apart)"
        )
    if base.cost_band:
        return problems + band_problems(now, base)
    if not _close(now.closed_loop_cost, base.closed_loop_cost):
        problems.append(
            f"closed_loop_cost {now.closed_loop_cost:.12g} != {base.closed_loop_cost:.12g}"
        )
    a, b = now.reach_times_s, base.reach_times_s
    if len(a) != len(b) or not all(_close(x, y) for x, y in zip(a, b, strict=False)):
        problems.append(f"reach_times_s {_fmt_reach(a)} != {_fmt_reach(b)}")
    return problems


#: members of a rounding-sensitive entry's band (``--update``), member 0 the plain run
BAND_MEMBERS = 8
#: the band's cost limits are widened by this factor each way: eight members sample a
#: heavy-tailed distribution (fig4's fixed-step cost ranged 1.9e5-5.6e5 over four BLAS
#: kernels), and a broken controller moves it by orders of magnitude, not by a factor of 2
BAND_COST_FACTOR = 2.0
#: the band's reach-time limits are widened by this each way [s]
BAND_REACH_S = 0.25


def band_problems(now: BaselineEntry, base: BaselineEntry) -> list[str]:
    """Figures of ``now`` outside the band of ``base`` (module docstring of ensemble)."""
    problems = []
    lo, hi = base.cost_band
    c = now.closed_loop_cost
    if not (math.isfinite(c) and lo / BAND_COST_FACTOR <= c <= hi * BAND_COST_FACTOR):
        problems.append(
            f"closed_loop_cost {c:.6g} outside the ensemble band [{lo:.6g}, {hi:.6g}] "
            f"widened {BAND_COST_FACTOR:g}x"
        )
    band = base.reach_band_s
    pairs = [(band[2 * i], band[2 * i + 1]) for i in range(len(band) // 2)]
    if len(pairs) != len(now.reach_times_s):
        return problems + [
            f"reach_times_s has {len(now.reach_times_s)} set points, band {len(pairs)}"
        ]
    for i, (t, (r_lo, r_hi)) in enumerate(zip(now.reach_times_s, pairs, strict=True)):
        if r_hi is None:  # some member never reached it: anything is inside
            continue
        if t is None or r_lo is None or not (r_lo - BAND_REACH_S <= t <= r_hi + BAND_REACH_S):
            shown = "-" if t is None else f"{t:.3f}"
            problems.append(
                f"reach time {i + 1} {shown} s outside the ensemble band "
                f"[{r_lo}, {r_hi}] s widened {BAND_REACH_S:g} s"
            )
    return problems


def figure_band(
    name: str, members: int = BAND_MEMBERS
) -> tuple[tuple[float, float], tuple[float | None, ...]]:
    """(``cost_band``, ``reach_band_s``) of entry ``name``: its workload's closed loop in
    ``members`` members under ``perturb=initial`` (member 0 the plain run)."""
    from ..sim.scenario import load_scenario
    from .cell import run_cell

    sc = load_scenario(WORKLOAD_SCENARIO)
    controller, backend = split_entry(name)
    costs, reach = [], []
    for m in range(members):
        over = {"gap_every": 0, **backend, "member": m, "members": members, "perturb": "initial"}
        met = run_cell(sc, controller, over).metrics
        costs.append(float(met.closed_loop_cost))
        reach.append(met.reach_times_s)
    flat: list[float | None] = []
    for per in zip(*reach, strict=True):
        reached = [t for t in per if t is not None]
        if len(reached) < len(per):
            flat += [min(reached) if reached else None, None]
        else:
            flat += [min(reached), max(reached)]
    return (min(costs), max(costs)), tuple(flat)


def _with_bands(now: dict[str, BaselineEntry]) -> dict[str, BaselineEntry]:
    """The rounding-sensitive entries of ``now`` with their bands measured (``--update``)."""
    import dataclasses

    from ..sim.settings import resolve
    from ..store.ensemble_stats import fixed_step_sensitive

    out = {}
    for n, e in now.items():
        controller, backend = split_entry(n)
        if fixed_step_sensitive(controller, resolve(backend)):
            cost_band, reach_band = figure_band(n)
            e = dataclasses.replace(e, cost_band=cost_band, reach_band_s=reach_band)
        out[n] = e
    return out


def _fmt_reach(r) -> str:
    return "[" + ", ".join("-" if t is None else f"{t:.3f}" for t in r) + "]"


def gate_entries() -> list[str]:
    """Every entry the gate can time: each controller, and ``name[c]`` for :data:`COMPILED`."""
    from ..controllers import controller_names

    names = controller_names()
    return names + [n + COMPILED_SUFFIX for n in names if n in COMPILED]


def _available(entry: str) -> tuple[bool, str]:
    from ..codegen import compiler_status
    from ..controllers import availability

    controller, backend = split_entry(entry)
    ok, hint = availability(controller)
    if ok and backend:
        ok, hint = compiler_status()
    return ok, hint


def select(spec: str | None) -> list[str]:
    """The gate entries of ``--controllers`` (default: every available one, so the compiled
    entries only where a C compiler is found)."""
    names = gate_entries()
    if spec is None:
        return [n for n in names if _available(n)[0]]
    chosen = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [c for c in chosen if c not in names]
    if unknown or not chosen:
        raise ConfigError(
            f"unknown controller(s) {', '.join(unknown) or '(none given)'} in --controllers; "
            f"choose from: {', '.join(names)}"
        )
    for c in chosen:
        ok, hint = _available(c)
        if not ok:
            raise ConfigError(f"controller {c!r} is unavailable here ({hint}); leave it out")
    return chosen


@dataclass(frozen=True)
class Baseline:
    schema: int
    workload: dict[str, Any]
    environment: dict[str, Any]
    controllers: dict[str, BaselineEntry]  #: the state ``--update`` measured
    #: the same entries measured in further machine states (``--add-state``)
    other_states: tuple[dict[str, BaselineEntry], ...] = ()

    @property
    def states(self) -> list[dict[str, BaselineEntry]]:
        """Every measured state, ``controllers`` first."""
        return [self.controllers, *self.other_states]


def state_offset(now: dict[str, BaselineEntry], state: dict[str, BaselineEntry]) -> float:
    """How much slower the machine ran ``now`` than in ``state``: the mean over their common
    entries of log(calibration time now / then) (0: the same speed; NaN: nothing in common).

    The calibration units are fixed code, so this tells the machine's state, not the code's."""
    common = [n for n in now if n in state]
    if not common:
        return math.nan
    logs = [math.log(now[n].calibration_median_s / state[n].calibration_median_s) for n in common]
    return statistics.fmean(logs)


def nearest_state(now: dict[str, BaselineEntry], base: Baseline) -> int:
    """Index into :attr:`Baseline.states` of the state whose calibration speed is nearest to
    the run's (:func:`state_offset`); the run is compared with that state only."""
    offsets = [abs(state_offset(now, st)) for st in base.states]
    finite = [(o, i) for i, o in enumerate(offsets) if math.isfinite(o)]
    return min(finite)[1] if finite else 0


def workload() -> dict[str, Any]:
    """The fixed workload the baseline was measured on (a baseline for another is refused)."""
    return {
        "scenario": WORKLOAD_SCENARIO,
        "state_stride": STATE_STRIDE,
        "rounds": ROUNDS,
        "processes": "medians over separate measuring processes (relative: within each)",
        "chunk": CHUNK,
        "calibration_units_per_chunk": CAL_UNITS,
        "statistic": "mean over states of the median over rounds / calibration median",
        "interleaved": "chunks of every entry in turn, order rotated per round",
        "relative": "step CPU time / geometric mean of the other entries'",
        "rtol": RTOL,
        "atol": ATOL,
    }


REBUILD = "rebuild it with `mpc-bench regress --update`"
#: the hint for a saved measurement (``--measurement``, ``--add-state``) that cannot be used
REMEASURE = "write it with `mpc-bench regress --update --baseline FILE`"
#: fields of an entry that must be finite and > 0 (the gate divides by them)
_POSITIVE = ("norm_time_median", "step_cpu_s", "step_median_s", "calibration_median_s")


def load_baseline(path: Path, role: str = "baseline") -> Baseline:
    """The baseline in ``path``, checked; :class:`BaselineError` with one line if unusable.

    The gate fails closed: a missing or unreadable file, invalid JSON, a wrong shape or type, a
    non-finite, zero or negative time (JSON null reads back as NaN), another ``schema`` than
    :data:`SCHEMA` or another ``workload`` than :func:`workload` is refused, never compared."""
    path = Path(path)
    where = f"{role} {path}"
    fix = REBUILD if role == "baseline" else REMEASURE
    # a regular file (not /dev/zero, a FIFO, a folder) of bounded size and nesting, decoded
    # into one line on any error (mpc_bench.inputs)
    data = inputs.load_json(path, role, inputs.MAX_JSON_BYTES, BaselineError, fix)
    if not isinstance(data, dict):
        raise BaselineError(f"{where} must hold a JSON object, not {_kind(data)}; {fix}")
    schema = data.get("schema")
    if isinstance(schema, bool) or schema != SCHEMA:
        raise BaselineError(
            f"{where} has schema {schema!r}, this version reads schema {SCHEMA}; {fix}"
        )
    wl = data.get("workload")
    if wl != workload():
        diff = (
            sorted(k for k in set(wl) | set(workload()) if wl.get(k) != workload().get(k))
            if isinstance(wl, dict)
            else ["workload"]
        )
        raise BaselineError(
            f"{where} was measured on another workload (differs in {', '.join(diff)}); {fix}"
        )
    entries = _read_entries(data.get("controllers"), where, fix, "controllers")
    others = data.get("other_states", [])
    if not isinstance(others, list):
        raise BaselineError(f"{where}: 'other_states' must be a list, not {_kind(others)}; {fix}")
    states = []
    for i, st in enumerate(others):
        ctrls = st.get("controllers") if isinstance(st, dict) else None
        read = _read_entries(ctrls, where, fix, f"other_states[{i}].controllers")
        if set(read) != set(entries):
            raise BaselineError(
                f"{where}: other_states[{i}] holds other entries than 'controllers'; {fix}"
            )
        states.append(read)
    env = data.get("environment")
    return Baseline(
        SCHEMA, dict(wl), dict(env) if isinstance(env, dict) else {}, entries, tuple(states)
    )


def _read_entries(ctrls: Any, where: str, fix: str, key: str) -> dict[str, BaselineEntry]:
    """The checked entries of one measured state (``key``: where they are in the file)."""
    from ..store.records import RecordError, read_value

    if not isinstance(ctrls, dict) or not ctrls:
        raise BaselineError(f"{where} has no '{key}' object with entries; {fix}")
    entries = {}
    for n, e in ctrls.items():
        try:
            entry = read_value(BaselineEntry, e, where, f"{key}.{n}")
        except RecordError as exc:
            raise BaselineError(f"{exc}; {fix}") from None
        for k in _POSITIVE:
            v = getattr(entry, k)
            if not (math.isfinite(v) and v > 0):
                raise BaselineError(
                    f"{where}: {key}.{n}.{k} = {v} must be a finite number > 0; {fix}"
                )
        runs = entry.step_cpu_runs_s
        if not runs or not all(math.isfinite(v) and v > 0 for v in runs):
            raise BaselineError(
                f"{where}: {key}.{n}.step_cpu_runs_s = {list(runs)} must hold finite "
                f"numbers > 0; {fix}"
            )
        if entry.timed_steps < 1 or entry.iterations < 0:
            raise BaselineError(
                f"{where}: {key}.{n} has timed_steps {entry.timed_steps} and iterations "
                f"{entry.iterations} (need >= 1 and >= 0); {fix}"
            )
        problems = consistency_problems(entry)
        if problems:
            raise BaselineError(f"{where}: {key}.{n}: {problems[0]}; {fix}")
        entries[str(n)] = entry
    return entries


#: plausible ranges of an entry's figures; outside them a file is refused, not compared.
#: The calibration unit is built to cost about one MPC step, and the committed baseline's
#: normalised times span 0.28 (pf) to 7.0 (ipopt): three orders of magnitude either way
#: leave room for any controller and machine, while a doctored 1e300 (or 1e-300) is refused.
NORM_RANGE = (1e-3, 1e3)
#: a step or calibration unit under 10 ns is less than a function call; one over 1 s would
#: make one measuring process of the gate's 700 timed steps per entry last over ten minutes
TIME_RANGE_S = (1e-8, 1.0)
MAX_ITERATIONS = 10**9  #: the workload's 500 steps; more iterations than this are no count
MAX_COST = 1e12  #: the workload's closed-loop costs are 1e5-1e6; beyond this it diverged
MAX_REACH_S = 1e4  #: reach times are within the workload scenario's seconds
#: ``norm_time_median`` (a median over processes of each process's step / calibration time)
#: against ``step_cpu_s / calibration_median_s`` (the ratio of the medians), in a baseline
#: without ``calibration_runs_s``: the two differ by the spread between processes, at most
#: 2.2 % over the 22 entries of the committed baseline; 10 % is far below what the calibrated
#: check's threshold (1.5) needs, so a doctored normalised time cannot hide a slowdown
NORM_RTOL = 0.10
#: "within rounding": the figures pass through JSON's shortest repr, which round-trips
DERIVED_RTOL = 1e-9


def _rel_close(a: float, b: float, rtol: float) -> bool:
    return abs(a - b) <= rtol * max(abs(a), abs(b))


def consistency_problems(e: BaselineEntry) -> list[str]:
    """Why an entry cannot be a measurement (empty: it can): a figure outside its plausible
    range (:data:`NORM_RANGE`, :data:`TIME_RANGE_S`, ...), or a derived figure that does not
    agree with what it is derived from: ``step_cpu_s`` the median of ``step_cpu_runs_s``,
    ``norm_time_median`` the median of the processes' step / calibration times (exactly, with
    ``calibration_runs_s``; else within :data:`NORM_RTOL` of the ratio of the medians), a
    band that does not hold the entry's own closed loop (the band's member 0 is that run)."""
    out = []
    lo, hi = NORM_RANGE
    if not lo <= e.norm_time_median <= hi:
        out.append(f"norm_time_median {e.norm_time_median:g} is outside [{lo:g}, {hi:g}]")
    lo, hi = TIME_RANGE_S
    times = {
        "step_cpu_s": [e.step_cpu_s],
        "step_cpu_runs_s": list(e.step_cpu_runs_s),
        "step_median_s": [e.step_median_s],
        "calibration_median_s": [e.calibration_median_s],
        "calibration_runs_s": list(e.calibration_runs_s),
    }
    for k, vs in times.items():
        bad = [v for v in vs if not (math.isfinite(v) and lo <= v <= hi)]
        if bad:
            out.append(f"{k} {bad[0]:g} s is outside [{lo:g}, {hi:g}] s")
    if e.iterations > MAX_ITERATIONS:
        out.append(f"iterations {e.iterations} exceeds {MAX_ITERATIONS:g}")
    if not (math.isfinite(e.closed_loop_cost) and abs(e.closed_loop_cost) <= MAX_COST):
        out.append(f"closed_loop_cost {e.closed_loop_cost:g} is not finite within {MAX_COST:g}")
    if any(t is not None and not (0 <= t <= MAX_REACH_S) for t in e.reach_times_s):
        out.append(f"reach_times_s {_fmt_reach(e.reach_times_s)} outside [0, {MAX_REACH_S:g}] s")
    if out:
        return out
    runs, cals = e.step_cpu_runs_s, e.calibration_runs_s
    if not _rel_close(e.step_cpu_s, statistics.median(runs), DERIVED_RTOL):
        out.append(
            f"step_cpu_s {e.step_cpu_s:.6g} is not the median {statistics.median(runs):.6g} "
            "of its step_cpu_runs_s"
        )
    if cals:
        norm = statistics.median(s / c for s, c in zip(runs, cals, strict=False))
        if len(cals) != len(runs):
            out.append(f"calibration_runs_s has {len(cals)} runs, step_cpu_runs_s {len(runs)}")
        elif not _rel_close(e.calibration_median_s, statistics.median(cals), DERIVED_RTOL):
            out.append("calibration_median_s is not the median of its calibration_runs_s")
        elif not _rel_close(e.norm_time_median, norm, DERIVED_RTOL):
            out.append(
                f"norm_time_median {e.norm_time_median:.6g} is not the median {norm:.6g} of "
                "step_cpu_runs_s / calibration_runs_s"
            )
    else:
        ratio = e.step_cpu_s / e.calibration_median_s
        if abs(math.log(e.norm_time_median / ratio)) > math.log1p(NORM_RTOL):
            out.append(
                f"norm_time_median {e.norm_time_median:.6g} disagrees with step_cpu_s / "
                f"calibration_median_s = {ratio:.6g} (more than {NORM_RTOL:.0%} apart)"
            )
    return out + _band_consistency(e)


def _band_consistency(e: BaselineEntry) -> list[str]:
    """A band must hold the entry's own closed loop: the band's member 0 is that run."""
    if not e.cost_band:
        return ["reach_band_s without a cost_band"] if e.reach_band_s else []
    if len(e.cost_band) != 2:
        return [f"cost_band has {len(e.cost_band)} numbers, not 2 (lo, hi)"]
    lo, hi = e.cost_band
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi <= MAX_COST):
        return [f"cost_band [{lo:g}, {hi:g}] is not 0 < lo <= hi <= {MAX_COST:g}"]
    c = e.closed_loop_cost
    if not (lo * (1 - DERIVED_RTOL) <= c <= hi * (1 + DERIVED_RTOL)):
        return [f"closed_loop_cost {c:.6g} is outside its own cost_band [{lo:.6g}, {hi:.6g}]"]
    band = e.reach_band_s
    if len(band) != 2 * len(e.reach_times_s):
        return [f"reach_band_s has {len(band)} numbers for {len(e.reach_times_s)} reach times"]
    for i, t in enumerate(e.reach_times_s):
        r_lo, r_hi = band[2 * i], band[2 * i + 1]
        inside = (
            r_hi is None  # some member never reached it
            if t is None
            else r_lo is not None and r_lo <= t and (r_hi is None or t <= r_hi)
        )
        if not inside:
            return [f"reach time {i + 1} is outside its own reach_band_s [{r_lo}, {r_hi}]"]
    return []


def same_machine(base_env: dict[str, Any], env: dict[str, Any]) -> bool:
    """Whether a baseline's environment names this CPU (model and core count): only then is
    the cross-normalised check made (module docstring, step 4)."""
    keys = ("cpu", "cores")
    return all(base_env.get(k) is not None and base_env.get(k) == env.get(k) for k in keys)


def same_kernels(base_env: dict[str, Any], env: dict[str, Any]) -> bool:
    """Whether a baseline was measured on the BLAS kernels this run uses: only then is the
    calibrated check made, because its calibration unit is a numpy (BLAS) kernel whose speed
    relative to the controllers changes with the kernels (OpenBLAS Prescott against the CPU's
    own: fatrop's calibrated ratio 1.63 on unchanged code).

    Both environments name their BLAS core type (``environment.kernels``) in baselines written
    since it is recorded; an older baseline was measured by ``make regress``, which forces no
    core type, so it matches a run that forces none (``OPENBLAS_CORETYPE`` unset)."""
    bk, nk = base_env.get("kernels"), env.get("kernels")
    nk = nk if isinstance(nk, dict) else {}
    if isinstance(bk, dict):
        return bk.get("blas_coretype") == nk.get("blas_coretype")
    return not nk.get("openblas_coretype_env")


def _kind(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def check_covers(base: Baseline, names: list[str], path: Path) -> None:
    """GateFailed (exit 1) up front if the baseline lacks an entry for a timed controller."""
    missing = [n for n in names if n not in base.controllers]
    if missing:
        raise GateFailed(
            f"baseline {path} has no entry for {', '.join(missing)}, so the gate fails; "
            f"add it with `mpc-bench regress --update --controllers {','.join(missing)}`"
        )


@dataclass(frozen=True)
class GateResult:
    now: dict[str, BaselineEntry]
    base: dict[str, BaselineEntry] | None  #: None when the baseline was (re)written
    problems: dict[str, list[str]]  #: per controller: why it fails (empty: ok)
    elapsed_s: float
    relative: dict[str, float]  #: per controller: the cross-normalised ratio (if measured)
    #: (index of the baseline state compared with, how many there are, calibration ratio
    #: now / then); None when nothing was compared
    state: tuple[int, int, float] | None = None
    #: whether the calibrated check was made (the baseline's BLAS kernels are this run's)
    calibrated: bool = True
    #: whether the step times were measured (not on a CPU the baseline was not measured on,
    #: where neither check could judge them, unless ``time_anyway``)
    timed: bool = True
    #: the baseline's CPU and core count when the times were not measured (for the message)
    baseline_cpu: str = ""

    @property
    def failed(self) -> bool:
        return any(self.problems.values())


def baseline_data(
    states: list[dict[str, BaselineEntry]], environment: dict[str, Any]
) -> dict[str, Any]:
    """The JSON object of a baseline with these measured states (the first is ``controllers``)."""
    import dataclasses

    def entries(st: dict[str, BaselineEntry]) -> dict[str, Any]:
        return {n: dataclasses.asdict(e) for n, e in st.items()}

    return {
        "schema": SCHEMA,
        "workload": workload(),
        "environment": environment,
        "controllers": entries(states[0]),
        "other_states": [{"controllers": entries(st)} for st in states[1:]],
    }


def add_state(baseline: Path, measurement: Path) -> Baseline:
    """Add the state measured in ``measurement`` (a file ``--update --baseline FILE`` wrote, on
    the same code) to ``baseline``, and return the result.  Refused (GateFailed) unless it
    holds the same entries with the same deterministic figures: another state of the machine,
    not other code."""
    base, extra = load_baseline(baseline), load_baseline(measurement, "measurement")
    if set(extra.controllers) != set(base.controllers):
        raise GateFailed(
            f"{measurement} holds other entries than the baseline {baseline}: measure all of "
            "them, with `mpc-bench regress --update --baseline FILE`"
        )
    changed = [n for n, e in extra.controllers.items() if figure_problems(e, base.controllers[n])]
    if changed:
        raise GateFailed(
            f"the deterministic figures of {', '.join(changed)} in {measurement} differ from "
            f"the baseline's (other code): {REBUILD}"
        )
    states = [*base.states, *extra.states]
    atomic.atomic_write_json(baseline, baseline_data(states, base.environment))
    return load_baseline(baseline)


def _judge_figures(
    now: dict[str, BaselineEntry], differ: list[str], base: Baseline, elapsed: float
) -> GateResult:
    """The verdict on the deterministic figures alone (the times were not measured; every
    entry is in the baseline, :func:`check_covers`)."""
    problems = {}
    for n, e in now.items():
        problems[n] = figure_problems(e, base.controllers[n])
        if n in differ:
            problems[n].append(DIFFER)
    env = base.environment
    cpu = f"{env.get('cpu') or 'an unnamed CPU'}, {env.get('cores') or '?'} cores"
    return GateResult(
        now,
        base.controllers,
        problems,
        elapsed,
        relative={},
        state=None,
        calibrated=False,
        timed=False,
        baseline_cpu=cpu,
    )


def run_gate(
    names: list[str],
    baseline: Path,
    threshold: float,
    *,
    update: bool = False,
    slowdown: dict[str, Slowdown] | None = None,
    relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD,
    processes: int = PROCESSES,
    measurement: Path | None = None,
    time_anyway: bool = False,
) -> GateResult:
    """Measure the workload of every controller in ``processes`` processes and compare (or
    with ``update``, rewrite).  With ``measurement`` (a file ``--update`` wrote) nothing is
    measured: that run is judged against ``baseline``.

    Against a baseline measured on another CPU (:func:`same_machine`) neither timing check
    can be made, so only the deterministic figures are measured (:func:`figure_processes`),
    unless ``time_anyway`` (the times are then shown, not judged).

    The run is compared with the baseline's state nearest to it in the machine's speed
    (:func:`nearest_state`)."""
    if not (threshold > 1.0 and math.isfinite(threshold)):
        raise ConfigError(f"--threshold {threshold} must be a finite number > 1")
    if not (relative_threshold > 1.0 and math.isfinite(relative_threshold)):
        raise ConfigError(f"--relative-threshold {relative_threshold} must be a finite number > 1")
    if update and measurement is not None:
        raise ConfigError("--update measures; --measurement judges a saved run: choose one")
    base = None if update else load_baseline(baseline)
    t0 = time.perf_counter()
    differ: list[str] = []
    if measurement is not None:
        saved = load_baseline(measurement, "measurement")
        now = saved.controllers
        env = saved.environment
        assert base is not None
        lacking = [n for n in base.controllers if n not in now]
        if lacking:  # an entry left out of the measurement would pass unjudged
            raise GateFailed(
                f"measurement {measurement} has no entry for {', '.join(lacking)}, which the "
                f"baseline {baseline} has, so the gate fails; {REMEASURE}"
            )
    else:
        env = atomic.environment()
        if base is not None:
            check_covers(base, names, baseline)  # fail closed before minutes of measuring
        if base is None or time_anyway or same_machine(base.environment, env):
            now, differ = measure_processes(names, slowdown or {}, processes)
        else:  # no time could be judged: the figures alone, side by side
            now, differ = figure_processes(names, processes)
            return _judge_figures(now, differ, base, time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    if update and differ:
        raise GateFailed(
            f"the deterministic figures of {', '.join(differ)} differed between the measuring "
            "processes: no baseline written"
        )
    if update:
        # a fresh baseline in this state; entries not measured now are kept from the old one,
        # other states are dropped (they are the old code's: add them again with --add-state)
        old: dict[str, BaselineEntry] = {}
        if baseline.is_file():
            try:
                old = load_baseline(baseline).controllers
            except MpcBenchError:
                old = {}
        now = _with_bands(now)
        atomic.atomic_write_json(baseline, baseline_data([{**old, **now}], atomic.environment()))
        return GateResult(now, None, {n: [] for n in now}, elapsed, {})
    assert base is not None
    k = nearest_state(now, base)
    entries = base.states[k]
    state = (k, len(base.states), math.exp(state_offset(now, entries)))
    # the cross-normalised check compares controllers with each other: their speed ratios are
    # a property of the CPU, so a baseline from another CPU is held to the calibrated check only
    same_cpu = same_machine(base.environment, env)
    rel = relative_ratios(now, entries) if same_cpu else {}
    # the calibrated check needs the same BLAS kernels as the baseline (same_kernels), and,
    # like the cross-normalised one, the same CPU: its unit's speed relative to the
    # controllers' is the CPU's too (a baseline that does not name its CPU is from elsewhere)
    calibrated = same_cpu and same_kernels(base.environment, env)
    problems = {}
    for n, e in now.items():
        b = entries.get(n)
        problems[n] = (
            ["no baseline entry (rebuild with `mpc-bench regress --update`)"]
            if b is None
            else compare_entry(
                e, b, threshold if calibrated else math.inf, rel.get(n), relative_threshold
            )
        )
        if n in differ:
            problems[n].append(DIFFER)
    return GateResult(now, entries, problems, elapsed, rel, state, calibrated)
