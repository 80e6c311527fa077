"""The instruction gate (`mpc-bench regress --counter instructions`): executed instructions per
control step, counted under valgrind, against a baseline keyed by what changes the counts.

Why: the wall-time gate (:mod:`mpc_bench.jobs.regress`) needs a threshold of 1.15 on these shared,
noisy machines, so a 10 % regression of one controller passes it.  The number of instructions
a step executes does not depend on the machine's state; on the same code, interpreter, libraries
and emulated CPU it is reproducible to a few parts per million.

Method, per gate entry (every controller and compiled tier of :func:`mpc_bench.jobs.regress.select`
but the JIT twins, :data:`LEFT_OUT`):

1. **states**: the MPC states x_0 (and set points) of every :data:`STATE_STRIDE`-th step of the
   entry's closed loop on ``fig4_four_targets`` (no gaps, its backend): :data:`REPLAY_STATES`
   states, recorded once by ``--update`` and stored in the baseline (:class:`ReplayStates`), so
   a count changes with the code only, never with a rounding-sensitive closed loop (fixed-step
   ``pmp`` draws another trajectory under another CPU's BLAS kernels).
2. **replay** in a child process (:func:`child_main`) under
   ``valgrind --tool=callgrind --instr-atstart=no --collect-atstart=no``: it builds the
   controller, replays every state once uncounted (lazy imports, first-call paths), resets it
   and steps it through the first state (imports, builds and that step are not counted), then
   switches instrumentation and collection on with
   callgrind's client requests (a three-line C shim compiled by the project's toolchain,
   :data:`SHIM_C`), steps through the other ``REPLAY_STATES - 1`` states with the warm start
   of the closed loop, and switches them off.  Valgrind 3.19's cachegrind has no client
   requests (``CACHEGRIND_START_INSTRUMENTATION`` came with 3.22) and would need the
   subtraction of two runs; callgrind without cache simulation counts the same instructions
   (``Ir``) of exactly the region, and leaving the set-up uninstrumented makes it fast.
   The child runs in ``/`` with a fixed, minimal environment (:func:`child_env`:
   ``PYTHONHASHSEED=0``, one BLAS/OpenMP thread) and the garbage collector off while counting.
3. **key** (:class:`CountKey`): what changes the counts, measured *inside* the valgrind child
   (valgrind emulates its own CPU: no AVX-512, so numpy dispatches as on an AVX2 machine, and
   OpenBLAS picks its kernels from the emulated CPU): architecture, BLAS library and core type
   (threadpoolctl), the SIMD groups numpy dispatched, Python and package versions; plus the C
   compiler and valgrind versions.  A baseline holds counts for one or more keys
   (:class:`KeyedCounts`); a run is judged against its own key's counts only.  A probe child
   (one numpy work unit, :func:`work_unit`) reads the key first, so a run on an unknown key is
   refused in one line ("not judged") before minutes of counting.
4. **verdict**: an entry fails when its instructions per step exceed the baseline's ×
   ``--threshold`` (:data:`DEFAULT_THRESHOLD`), or when its child failed (one line).

``MPC_BENCH_TEST_ICOUNT_SLOWDOWN="pmp=x1.05[,name=xF...]"`` is a **test-only** hook: the named
entry's child runs, inside the counted region, extra calls of :func:`work_unit` worth (F - 1) ×
the baseline's instructions per step of that entry (the unit's count per call is in the
baseline too), spread evenly over the counted steps: added work, as a slower controller would
execute, not time (a sleep executes no instructions).  Never set it otherwise.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import inputs
from ..errors import BaselineError, ConfigError
from ..store import atomic

SCHEMA = 1
DEFAULT_BASELINE = "results/instructions.json"
#: fail above baseline × this: unchanged gate runs read 0.9989-1.0009, one entry slowed by 5 %
#: of added work 1.049-1.053 (README, "Regression gate", instruction gate)
DEFAULT_THRESHOLD = 1.02
WORKLOAD_SCENARIO = "fig4_four_targets"
STATE_STRIDE = 25  #: every 25th step of the 500-step closed loop
REPLAY_STATES = 20  #: the first is the uncounted warm-up step, the other 19 are counted
UNIT_CALLS = 2000  #: work-unit calls the probe counts (instructions per call = total / this)
CHILD_TIMEOUT_S = 900.0
#: parallel valgrind children (one per core of this two-core machine)
DEFAULT_JOBS = 2
#: left out of the instruction gate: they build C at construction (the JIT path, not counted
#: anyway) and then step the same NLP as ipopt / fatrop, which the gate counts
LEFT_OUT = ("ipopt-jit", "fatrop-jit")
SLOWDOWN_ENV = "MPC_BENCH_TEST_ICOUNT_SLOWDOWN"
#: what the child's environment pins (the parent's OPENBLAS_CORETYPE and the rest pass through)
CHILD_ENV = {
    "PYTHONHASHSEED": "0",
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    # the compiled tier built portable (no -march=native): this CPU's native build uses
    # AVX-512, which valgrind does not emulate, and a portable build counts alike everywhere
    "MPC_BENCH_NATIVE": "0",
    "LC_ALL": "C.UTF-8",
}
#: the caller's variables the child keeps (:func:`child_env`): what finds the tools and the
#: kernel cache, and what chooses the BLAS kernels or scenario folders
PASSED = ("PATH", "HOME", "XDG_CACHE_HOME", "TMPDIR", "CC", "OPENBLAS_CORETYPE",
          "MPC_BENCH_SCENARIOS")  # fmt: skip
SHIM_C = """#include <valgrind/callgrind.h>
void mpc_bench_count_on(void) { CALLGRIND_START_INSTRUMENTATION; CALLGRIND_ZERO_STATS;
  CALLGRIND_TOGGLE_COLLECT; }
void mpc_bench_count_off(void) { CALLGRIND_TOGGLE_COLLECT; CALLGRIND_STOP_INSTRUMENTATION; }
"""
PROBE = "(probe)"  #: the name of the probe child in messages


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True)
class ReplayStates:
    """The recorded states of one entry (method, step 1)."""

    x0: tuple[tuple[float, ...], ...]
    target: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class CountKey:
    """What changes instruction counts (method, step 3); all but the last two measured inside
    the valgrind child."""

    machine: str  #: platform.machine()
    blas: str | None  #: BLAS library and version (threadpoolctl)
    blas_coretype: str | None  #: the OpenBLAS core type whose kernels run (threadpoolctl)
    numpy_simd: str | None  #: the SIMD feature groups numpy dispatched to
    python: str
    packages: dict[
        str, str | None
    ]  #: versions of the packages of :data:`mpc_bench.store.atomic.PACKAGES`
    compiler: str  #: first line of ``cc --version`` (the compiled tier's code)
    valgrind: str  #: ``valgrind --version`` (the emulated CPU)

    def summary(self) -> str:
        """One line: the fields that matter most, for the output."""
        return (
            f"{self.machine}, {self.blas} {self.blas_coretype}, numpy {self.numpy_simd}, "
            f"Python {self.python}, {self.valgrind}, {self.compiler}"
        )

    def differences(self, other: CountKey) -> list[str]:
        """``field: this / other`` for every field that differs."""
        out = []
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a != b:
                if isinstance(a, dict) and isinstance(b, dict):
                    ks = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                    out += [f"{k} {a.get(k)} / {b.get(k)}" for k in ks]
                else:
                    out.append(f"{f.name} {a} / {b}")
        return out


@dataclass(frozen=True)
class CountEntry:
    """The counts of one entry under one key."""

    instructions_per_step: float  #: median over runs of (counted instructions / counted steps)
    runs: tuple[float, ...]  #: instructions per step of every counting run
    steps: int  #: counted steps per run
    iterations: int  #: solver iterations of the counted steps (what a count change may explain)


@dataclass(frozen=True)
class KeyedCounts:
    key: CountKey
    unit_instructions: float  #: instructions per call of :func:`work_unit` (the test hook)
    entries: dict[str, CountEntry]


@dataclass(frozen=True)
class CountBaseline:
    schema: int
    workload: dict[str, Any]
    states: dict[str, ReplayStates]
    keys: tuple[KeyedCounts, ...]

    def counts_for(self, key: CountKey) -> KeyedCounts | None:
        return next((k for k in self.keys if k.key == key), None)

    def nearest(self, key: CountKey) -> KeyedCounts | None:
        """The stored key with the fewest differences from ``key`` (for the refusal line)."""
        return min(self.keys, key=lambda k: len(key.differences(k.key)), default=None)


@dataclass(frozen=True)
class ChildCount:
    """What one valgrind child reports."""

    key: CountKey
    instructions: int  #: counted instructions (callgrind's totals)
    steps: int  #: counted steps (probe: work-unit calls)
    iterations: int


@dataclass(frozen=True)
class CountResult:
    key: CountKey
    now: dict[str, CountEntry]  #: the entries counted (a failed child: absent)
    base: KeyedCounts | None  #: the counts judged against (None: written or not judged)
    ratios: dict[str, float]  #: per entry: now / baseline instructions per step
    problems: dict[str, list[str]]  #: per entry: why it fails (empty: ok)
    elapsed_s: float
    threshold: float
    not_judged: str | None = None  #: one line: why no verdict was made

    @property
    def failed(self) -> bool:
        return any(self.problems.values())


def workload() -> dict[str, Any]:
    """What the counts were measured on (a baseline for another workload is refused)."""
    return {
        "scenario": WORKLOAD_SCENARIO,
        "state_stride": STATE_STRIDE,
        "replay_states": REPLAY_STATES,
        "counted": "steps 2..n of a second replay round (reset before each round)",
        "tool": "valgrind callgrind, client requests around the counted steps, no cache sim",
        "unit_calls": UNIT_CALLS,
        "compiled_tier": "built without -march=native (MPC_BENCH_NATIVE=0)",
    }


# ----------------------------------------------------------------------------- availability
def unavailable() -> str | None:
    """Why the instruction gate cannot run here (one line), or None."""
    from ..codegen import compiler_status

    if shutil.which("valgrind") is None:
        return "valgrind is not installed (Debian: apt-get install -y valgrind)"
    ok, hint = compiler_status()
    if not ok:
        return f"no C compiler for the client-request shim ({hint})"
    if not _first_line(["valgrind", "--version"]).startswith("valgrind-"):
        return "`valgrind --version` does not run"
    from ..errors import MpcBenchError

    try:
        build_shim()
    except MpcBenchError as exc:  # valgrind without its headers (valgrind/callgrind.h)
        return f"the client-request shim does not build ({exc}); install valgrind's headers"
    return None


def _first_line(argv: list[str]) -> str:
    try:
        out = subprocess.run(argv, capture_output=True, text=True, timeout=60, check=False)
    except (OSError, subprocess.SubprocessError):
        return ""
    return (out.stdout.strip().splitlines() or [""])[0]


def build_shim() -> Path:
    """The compiled client-request shim (cached like every kernel); SolverError if the
    valgrind headers are missing."""
    from ..codegen.build import build_source

    path, _, _, _ = build_source(SHIM_C)
    return path


def compiler_version() -> str:
    from ..codegen.toolchain import compiler_command

    cmd = compiler_command()
    return _first_line([*cmd, "--version"]) if cmd else "none"


# ----------------------------------------------------------------------------- work unit
_UNIT_V = np.random.default_rng(7).standard_normal(64)


def work_unit() -> float:
    """A small fixed piece of numpy work (a few thousand instructions): the test hook's unit."""
    return float(_UNIT_V @ _UNIT_V)


# ----------------------------------------------------------------------------- the child
def _measured_key_fields() -> dict[str, Any]:
    k = atomic.kernels()
    return {
        "machine": platform.machine(),
        "blas": k.get("blas"),
        "blas_coretype": k.get("blas_coretype"),
        "numpy_simd": k.get("numpy_simd"),
        "python": platform.python_version(),
        "packages": dict(atomic.environment()["packages"]),
    }


def child_main(spec_path: str, out_path: str) -> int:
    """The child's work (method, step 2); run under valgrind by :func:`_run_child`.

    ``spec`` holds ``entry`` (a gate entry, or null for the probe), ``shim``, ``x0``,
    ``target`` and ``extra_units`` (the test hook).  Writes the key fields, the counted steps
    and the iterations to ``out_path`` as JSON."""
    import ctypes
    import gc

    spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    shim = ctypes.CDLL(spec["shim"])
    entry = spec["entry"]
    iterations = 0
    if entry is None:  # the probe: the key and the work unit's count
        work_unit()
        gc.collect()
        gc.disable()
        shim.mpc_bench_count_on()
        for _ in range(UNIT_CALLS):
            work_unit()
        shim.mpc_bench_count_off()
        steps = UNIT_CALLS
    else:
        from ..controllers import build_controller
        from ..model.robot import load_undercarriage
        from ..sim.scenario import load_scenario
        from .cell import run_settings
        from .regress import split_entry

        sc = load_scenario(WORKLOAD_SCENARIO)
        controller, backend = split_entry(entry)
        settings = run_settings(sc, {"gap_every": 0, **backend})
        ctrl = build_controller(controller, settings, load_undercarriage(sc.robot))
        xs = [np.array(x, dtype=float) for x in spec["x0"]]
        ts = [tuple(float(v) for v in t) for t in spec["target"]]
        extra = int(spec["extra_units"])
        steps = len(xs) - 1
        # a whole uncounted round first: every lazy import and first-call path of the replay
        # (an import inside a counted step would cost what sys.path's directories hold)
        ctrl.reset()
        for x, t in zip(xs, ts, strict=True):
            ctrl.step(x, t)
        ctrl.reset()
        ctrl.step(xs[0], ts[0])  # the counted round's first step is not counted either
        done = 0
        # a collection would land wherever the allocation count since start-up (imports, the
        # paths of this run's files) happens to cross the threshold: none in the counted region
        gc.collect()
        gc.disable()
        shim.mpc_bench_count_on()
        for i in range(1, len(xs)):
            iterations += ctrl.step(xs[i], ts[i]).iterations
            due = round(extra * i / steps)  # the test hook's added work, spread evenly
            while done < due:
                work_unit()
                done += 1
        shim.mpc_bench_count_off()
    out = {"key": _measured_key_fields(), "steps": steps, "iterations": iterations}
    atomic.atomic_write_json(Path(out_path), out)
    return 0


#: callgrind's total of the run (the file's ``summary:`` header line reads 0 with collection off)
def child_env() -> dict[str, str]:
    """The child's whole environment: :data:`CHILD_ENV`, this checkout on ``PYTHONPATH`` and
    only the variables of :data:`PASSED` that are set.  Nothing else of the caller's: the
    environment is copied onto the child's stack and into ``os.environ``, so its size shifts
    where things land in memory, and with it the instructions of address- and
    alignment-dependent code (about 1e-3 of a step between two shells); the child also runs
    in ``/``, which ``python -m`` puts on ``sys.path``."""
    import mpc_bench

    root = str(Path(mpc_bench.__file__).resolve().parent.parent)
    env = {k: os.environ[k] for k in PASSED if os.environ.get(k)}
    env.update(CHILD_ENV)
    env["PYTHONPATH"] = root
    return env


_TOTALS = re.compile(r"^totals:\s+(\d+)", re.MULTILINE)


def _run_child(
    entry: str | None, shim: Path, states: ReplayStates | None, extra_units: int, static: dict
) -> ChildCount:
    """One valgrind child; :class:`ChildFailed` with one line if it fails."""
    with tempfile.TemporaryDirectory(prefix="mpc-bench-icount.") as d:
        spec, out = Path(d) / "spec.json", Path(d) / "out.json"
        cg, log = Path(d) / "callgrind.out", Path(d) / "valgrind.log"
        spec.write_text(
            json.dumps(
                {
                    "entry": entry,
                    "shim": str(shim),
                    "x0": [] if states is None else [list(x) for x in states.x0],
                    "target": [] if states is None else [list(t) for t in states.target],
                    "extra_units": extra_units,
                }
            ),
            encoding="utf-8",
        )
        env = child_env()
        argv = [
            "valgrind",
            "--tool=callgrind",
            "--instr-atstart=no",
            "--collect-atstart=no",
            f"--callgrind-out-file={cg}",
            f"--log-file={log}",
            sys.executable,
            "-m",
            "mpc_bench.jobs.regress_icount",
            str(spec),
            str(out),
        ]
        name = entry or PROBE
        try:
            proc = subprocess.run(
                argv,
                env=env,
                cwd="/",
                capture_output=True,
                text=True,
                timeout=CHILD_TIMEOUT_S,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise ChildFailed(
                f"{name}: the valgrind child ran over {CHILD_TIMEOUT_S:.0f} s"
            ) from None
        except OSError as exc:
            raise ChildFailed(f"{name}: valgrind did not start ({exc})") from None
        if proc.returncode != 0 or not out.is_file():
            lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
            why = lines[-1] if lines else f"exit status {proc.returncode}"
            raise ChildFailed(f"{name}: the valgrind child failed ({why})")
        text = cg.read_text(encoding="utf-8", errors="replace") if cg.is_file() else ""
        totals = _TOTALS.findall(text)
        if not totals:
            raise ChildFailed(f"{name}: callgrind wrote no instruction total ({cg.name})")
        from ..store.records import RecordError, read_value

        data = json.loads(out.read_text(encoding="utf-8"))
        try:
            key = read_value(CountKey, {**data["key"], **static}, "child", "key")
        except (RecordError, KeyError, TypeError) as exc:
            raise ChildFailed(f"{name}: the child's report is malformed ({exc})") from None
        return ChildCount(key, int(totals[-1]), int(data["steps"]), int(data["iterations"]))


class ChildFailed(Exception):
    """One line: which child failed and why (recorded per entry, never a traceback)."""


# ----------------------------------------------------------------------------- the baseline
REBUILD = "write it with `mpc-bench regress --counter instructions --update`"


def load_baseline(path: Path) -> CountBaseline:
    """The checked baseline; :class:`BaselineError` with one line if unusable."""
    from ..store.records import RecordError, read_value

    path = Path(path)
    where = f"instruction baseline {path}"
    data = inputs.load_json(
        path, "instruction baseline", inputs.MAX_JSON_BYTES, BaselineError, REBUILD
    )
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        got = data.get("schema") if isinstance(data, dict) else None
        raise BaselineError(f"{where} has schema {got!r}, this version reads {SCHEMA}; {REBUILD}")
    if data.get("workload") != workload():
        raise BaselineError(f"{where} was counted on another workload; {REBUILD}")
    try:
        base = read_value(CountBaseline, data, where, "baseline")
    except RecordError as exc:
        raise BaselineError(f"{exc}; {REBUILD}") from None
    for kc in base.keys:
        bad = [
            n
            for n, e in kc.entries.items()
            if not (math.isfinite(e.instructions_per_step) and e.instructions_per_step > 0)
        ]
        if bad or not (math.isfinite(kc.unit_instructions) and kc.unit_instructions > 0):
            raise BaselineError(
                f"{where}: counts must be finite and > 0 ({', '.join(bad) or 'unit'}); {REBUILD}"
            )
    return base


def _baseline_data(base: CountBaseline) -> dict[str, Any]:
    return dataclasses.asdict(base)


def record_states(name: str) -> ReplayStates:
    """The replayed states of entry ``name`` from its closed loop (method, step 1)."""
    from ..sim.scenario import load_scenario
    from .cell import run_cell
    from .regress import split_entry

    controller, backend = split_entry(name)
    tr = run_cell(
        load_scenario(WORKLOAD_SCENARIO), controller, {"gap_every": 0, **backend}, keep_steps=True
    ).trace
    x0 = tr.x0[::STATE_STRIDE][:REPLAY_STATES]
    target = tr.target[::STATE_STRIDE, 1:][:REPLAY_STATES]
    return ReplayStates(
        tuple(tuple(float(v) for v in x) for x in x0),
        tuple(tuple(float(v) for v in t) for t in target),
    )


# ----------------------------------------------------------------------------- counting
@dataclass(frozen=True)
class Counter:
    """Ready to count: the shim, the parent-side key fields and the probe's key and unit."""

    shim: Path
    static: dict[str, str]  #: the key's fields read outside valgrind (compiler, valgrind)
    key: CountKey
    unit_instructions: float  #: instructions per :func:`work_unit` call


#: the probe's result per (shim, child environment, parent-side key fields): what the probe
#: measures depends on nothing else, so a second gate in one process (the tests, the Python
#: API) does not pay for a second valgrind start-up of about 4 s
_PROBED: dict[tuple[str, tuple[tuple[str, str], ...], tuple[tuple[str, str], ...]], Counter] = {}


def start_counter() -> Counter:
    """Build the shim and run the probe child (method, step 3), once per process and child
    environment; BaselineError with one line when that fails (nothing can be counted here)."""
    shim = build_shim()
    static = {"compiler": compiler_version(), "valgrind": _first_line(["valgrind", "--version"])}
    memo = (str(shim), tuple(sorted(child_env().items())), tuple(sorted(static.items())))
    if memo in _PROBED:
        return _PROBED[memo]
    try:
        probe = _run_child(None, shim, None, 0, static)
    except ChildFailed as exc:
        raise BaselineError(f"the instruction gate cannot count here: {exc}") from None
    counter = Counter(shim, static, probe.key, probe.instructions / probe.steps)
    _PROBED[memo] = counter
    return counter


def count_entries(
    counter: Counter,
    names: list[str],
    states: dict[str, ReplayStates],
    *,
    runs: int = 1,
    jobs: int = DEFAULT_JOBS,
    extra: dict[str, int] | None = None,
) -> tuple[dict[str, CountEntry], dict[str, str]]:
    """Count every entry ``runs`` times, ``jobs`` valgrind children at a time: (the counts,
    one line per entry whose child failed or ran under another key than the probe's)."""
    extra = extra or {}
    counts: dict[str, list[ChildCount]] = {n: [] for n in names}
    failures: dict[str, str] = {}
    work = [n for _ in range(runs) for n in names]
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as ex:
        futs = {
            ex.submit(_run_child, n, counter.shim, states[n], extra.get(n, 0), counter.static): n
            for n in work
        }
        try:
            for fut in concurrent.futures.as_completed(futs):
                n = futs[fut]
                try:
                    counts[n].append(fut.result())
                except ChildFailed as exc:
                    failures.setdefault(n, str(exc))
        except BaseException:  # Ctrl-C (which the running children get too): start no more
            ex.shutdown(wait=True, cancel_futures=True)
            raise
    now: dict[str, CountEntry] = {}
    for n in names:
        if n in failures:
            continue
        cs = counts[n]
        other = [c.key for c in cs if c.key != counter.key]
        if other:
            diff = "; ".join(counter.key.differences(other[0]))
            failures[n] = f"{n}: its child ran under another key than the probe ({diff})"
            continue
        per = tuple(c.instructions / c.steps for c in cs)
        now[n] = CountEntry(float(statistics.median(per)), per, cs[0].steps, cs[0].iterations)
    return now, failures


# ----------------------------------------------------------------------------- the gate
def parse_slowdown(text: str | None) -> dict[str, float]:
    """``"pmp=x1.05,sqp[c]=x1.1"`` -> {entry: factor}; test-only (module docstring)."""
    out: dict[str, float] = {}
    bad = ConfigError(f"{SLOWDOWN_ENV}={text!r} must look like pmp=x1.05 (test-only)")
    for item in (text or "").split(","):
        if not item.strip():
            continue
        name, _, val = item.partition("=")
        val = val.strip()
        if not val.startswith("x"):
            raise bad
        try:
            f = float(val[1:])
        except ValueError:
            raise bad from None
        if not (math.isfinite(f) and f >= 1.0):
            raise bad
        out[name.strip()] = f
    return out


def select(spec: str | None) -> list[str]:
    """The entries of ``--controllers`` for the instruction gate (default: every available
    one but :data:`LEFT_OUT`)."""
    from .regress import select as select_all

    if spec is None:
        return [n for n in select_all(None) if n not in LEFT_OUT]
    chosen = select_all(spec)
    left = [n for n in chosen if n in LEFT_OUT]
    if left:
        raise ConfigError(
            f"{', '.join(left)} are not counted by the instruction gate (they step the same "
            "NLP as ipopt / fatrop after building C); leave them out"
        )
    return chosen


def run_gate(
    names: list[str],
    baseline: Path,
    threshold: float = DEFAULT_THRESHOLD,
    *,
    update: bool = False,
    runs: int = 1,
    jobs: int = DEFAULT_JOBS,
    slowdown: dict[str, float] | None = None,
) -> CountResult:
    """Count every entry (``runs`` times each, ``jobs`` children at a time) and judge against
    ``baseline`` (or with ``update``, write this key's counts into it)."""
    if not (math.isfinite(threshold) and threshold > 1.0):
        raise ConfigError(f"--threshold {threshold} must be a finite number > 1")
    if runs < 1 or jobs < 1:
        raise ConfigError(f"--runs {runs} and --jobs {jobs} must be integers >= 1")
    slowdown = slowdown or {}
    unknown = [n for n in slowdown if n not in names]
    if unknown:
        raise ConfigError(f"{SLOWDOWN_ENV} names {', '.join(unknown)}, which is not counted")
    if update and slowdown:
        raise ConfigError(f"{SLOWDOWN_ENV} is set: a slowed baseline is never written")
    t0 = time.perf_counter()
    old: CountBaseline | None = None
    if update:
        if Path(baseline).is_file():
            try:
                old = load_baseline(baseline)
            except BaselineError:
                old = None  # rewritten whole
    else:
        old = load_baseline(baseline)
    if update:
        atomic.check_out_file(baseline, "--baseline")
    counter = start_counter()
    key, unit = counter.key, counter.unit_instructions
    judged = None if old is None else old.counts_for(key)
    if not update:
        assert old is not None
        if judged is None:
            near = old.nearest(key)
            diff = "; ".join(key.differences(near.key)) if near else "it holds no counts"
            why = (
                f"{baseline} has no counts for this key (here / there: {diff}); add them "
                "with `mpc-bench regress --counter instructions --update`"
            )
            return CountResult(key, {}, None, {}, {}, time.perf_counter() - t0, threshold, why)
        missing = [n for n in names if n not in judged.entries or n not in old.states]
        if missing:
            add = "mpc-bench regress --counter instructions --update --controllers "
            add += ",".join(missing)
            probs = {n: [f"no baseline entry under this key; add it with `{add}`"] for n in missing}
            names = [n for n in names if n not in missing]
        else:
            probs = {}
    else:
        probs = {}
    states = dict(old.states) if old is not None else {}
    for n in names:
        if n not in states:
            states[n] = record_states(n)
    extra = {}
    for n, f in slowdown.items():
        if judged is None:
            raise ConfigError(f"{SLOWDOWN_ENV} needs a baseline entry for {n} under this key")
        b = judged.entries[n]
        extra[n] = round((f - 1.0) * b.instructions_per_step * b.steps / judged.unit_instructions)
    now, failures = count_entries(counter, names, states, runs=runs, jobs=jobs, extra=extra)
    for n in names:
        probs.setdefault(n, [])
        if n in failures:
            probs[n].append(failures[n])
    elapsed = time.perf_counter() - t0
    if update:
        if failures:
            raise BaselineError(
                "not written: " + "; ".join(failures[n] for n in names if n in failures)
            )
        kept = [k for k in old.keys if k.key != key] if old is not None else []
        prev = old.counts_for(key) if old is not None else None
        entries = {**(prev.entries if prev else {}), **now}
        new = CountBaseline(SCHEMA, workload(), states, (*kept, KeyedCounts(key, unit, entries)))
        atomic.atomic_write_json(Path(baseline), _baseline_data(new))
        return CountResult(key, now, None, {}, {n: [] for n in now}, elapsed, threshold)
    assert judged is not None
    ratios = {}
    for n, e in now.items():
        b = judged.entries[n]
        ratios[n] = e.instructions_per_step / b.instructions_per_step
        if ratios[n] > threshold:
            probs[n].append(f"instructions per step {ratios[n]:.4f}× baseline (> {threshold:g}×)")
    return CountResult(key, now, judged, ratios, probs, elapsed, threshold)


if __name__ == "__main__":  # the valgrind child (method, step 2)
    sys.exit(child_main(sys.argv[1], sys.argv[2]))
