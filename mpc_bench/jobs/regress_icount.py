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
2. **replay** in a child process (:func:`child_main`) forked by a **zygote**
   (:func:`zygote_main`): one process per counter (:class:`Counter`, :func:`start_counter`)
   under ``valgrind --tool=callgrind --instr-atstart=no --collect-atstart=no``, which imports
   numpy, the shim, casadi and the controllers' modules once, uninstrumented (about 4.6 s
   under valgrind, which every child paid when each was its own valgrind process), and then
   forks one child per job of a batch (JSON lines on its stdin; at most ``--jobs`` alive at a
   time).  The child builds the controller, replays every state once uncounted (lazy imports,
   first-call paths), resets it and steps it through the first state (the build and that
   step are not counted), then switches instrumentation and collection on with callgrind's
   client requests (a three-line C shim compiled by the project's toolchain, :data:`SHIM_C`;
   ``CALLGRIND_ZERO_STATS`` drops whatever the zygote carried), steps through the other
   ``REPLAY_STATES - 1`` states with the warm start of the closed loop, switches them off
   and leaves with ``os._exit``: callgrind writes ``callgrind.out.<pid>``, whose ``totals:``
   are exactly the counted region.  Valgrind 3.19's cachegrind has no client requests
   (``CACHEGRIND_START_INSTRUMENTATION`` came with 3.22) and would need the subtraction of
   two runs; callgrind without cache simulation counts the same instructions (``Ir``).  The
   zygote runs in ``/`` with a fixed, minimal environment (:func:`child_env`:
   ``PYTHONHASHSEED=0``, one BLAS/OpenMP thread); between two forks it only waits for a
   child and writes a line (the batch is parsed first, each child reads its own spec), so a
   job's place in the batch moves its count little (the first job of a batch read
   ``sqp-rti[c]`` 5e-4 above the later ones, ``pf`` within 3e-6; docs/benchmark.md); the
   garbage collector is off while counting.  A child
   that fails (an exception, a signal, no report, no ``totals:``) or runs over
   :data:`CHILD_TIMEOUT_S` (its own alarm) is one line for its entry; a zygote that dies is
   one line for every entry it had not finished.
3. **key** (:class:`CountKey`): what changes the counts, measured *inside* the valgrind child
   (valgrind emulates its own CPU: no AVX-512, so numpy dispatches as on an AVX2 machine, and
   OpenBLAS picks its kernels from the emulated CPU): architecture, BLAS library and core type
   (threadpoolctl), the SIMD groups numpy dispatched, Python and package versions; plus the C
   compiler and valgrind versions.  A baseline holds counts for one or more keys
   (:class:`KeyedCounts`); a run is judged against its own key's counts only.  A probe child
   (one numpy work unit, :func:`work_unit`) reads the key first, so a run on an unknown key is
   refused in one line ("not judged") before any entry is counted (the probe is the zygote's
   first batch).
4. **verdict**: an entry fails when its instructions per step exceed the baseline's ×
   ``--threshold`` (:data:`DEFAULT_THRESHOLD`), or when its child failed (one line).

``MPC_BENCH_TEST_ICOUNT_SLOWDOWN="pmp=x1.05[,name=xF...]"`` is a **test-only** hook: the named
entry's child runs, inside the counted region, extra calls of :func:`work_unit` worth (F - 1) ×
the baseline's instructions per step of that entry (the unit's count per call is in the
baseline too), spread evenly over the counted steps: added work, as a slower controller would
execute, not time (a sleep executes no instructions).  Never set it otherwise.
"""

from __future__ import annotations

import atexit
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
from typing import Any, NoReturn

import numpy as np

from .. import inputs
from ..errors import BaselineError, ConfigError
from ..store import atomic

SCHEMA = 1
DEFAULT_BASELINE = "results/instructions.json"
#: fail above baseline × this: unchanged gate runs read 0.99977-1.00076, one entry slowed by
#: 5 % of added work 1.0505-1.0516 (docs/benchmark.md, "Instruction gate")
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
    """One job's work (method, step 2), in a child forked by the zygote (:func:`zygote_main`).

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


def child_env() -> dict[str, str]:
    """The zygote's whole environment (its children inherit it): :data:`CHILD_ENV`, this
    checkout on ``PYTHONPATH`` and only the variables of :data:`PASSED` that are set.  Nothing
    else of the caller's: the environment is copied onto the process's stack and into
    ``os.environ``, so its size shifts where things land in memory, and with it the
    instructions of address- and alignment-dependent code (about 1e-3 of a step between two
    shells); the zygote also runs in ``/``, which ``python -m`` puts on ``sys.path``."""
    import mpc_bench

    root = str(Path(mpc_bench.__file__).resolve().parent.parent)
    env = {k: os.environ[k] for k in PASSED if os.environ.get(k)}
    env.update(CHILD_ENV)
    env["PYTHONPATH"] = root
    return env


# ----------------------------------------------------------------------------- the zygote
#: what the zygote imports once so that its children need not (a module missing here is
#: imported by the child's uncounted round instead: it costs time, never counts)
ZYGOTE_IMPORTS = (
    "casadi",
    "threadpoolctl",
    "tomllib",
    "mpc_bench.controllers",
    "mpc_bench.controllers.base",
    "mpc_bench.model.robot",
    "mpc_bench.model.reference",
    "mpc_bench.sim.scenario",
    "mpc_bench.jobs.cell",
    "mpc_bench.jobs.regress",
    "mpc_bench.codegen.hand_core",
    "mpc_bench.codegen.pmp_hand",
    "mpc_bench.codegen.sqp_hand",
)


def zygote_main(shim_path: str) -> int:
    """The fork server under valgrind (method, step 2): imports what the jobs need once, with
    instrumentation and collection off, then serves batches, one JSON line each on stdin:
    ``{"jobs": [{"spec", "out", "log"}, ...], "parallel": P}``.  Every job runs in a child
    forked from here (at most ``P`` alive at a time), which does :func:`child_main` and leaves
    with ``os._exit`` (callgrind writes ``callgrind.out.<pid>`` then, whose ``totals:`` are the
    counted region).  Writes ``{"job": i, "pid", "status"}`` per finished child (``status``
    as :func:`os.waitpid` gives it) and ``{"done": true}`` per batch to stdout; EOF: exit 0.

    Between two forks the zygote only waits for a child and writes a line (the batch is
    parsed first, each child reads its own spec), so that a job's place in the batch moves
    its count little.  No threads here: the children are forked."""
    import ctypes
    import importlib

    from ..errors import MpcBenchError

    ctypes.CDLL(shim_path)
    for mod in ZYGOTE_IMPORTS:
        try:
            importlib.import_module(mod)
        except ImportError:
            pass  # an optional backend missing: its entries fail in their own child
    from ..controllers import builtin_controller_names, get_controller

    for name in builtin_controller_names():
        try:
            get_controller(name)
        except MpcBenchError:
            pass
    _measured_key_fields()  # the package metadata, read once (cached per process)
    stdin = sys.stdin.buffer
    while True:
        line = stdin.readline()
        if not line:
            return 0
        batch = json.loads(line)
        jobs = [(str(j["spec"]), str(j["out"]), str(j["log"])) for j in batch["jobs"]]
        parallel = max(1, int(batch["parallel"]))
        del line, batch
        running: dict[int, int] = {}  # pid -> job index
        nxt = 0
        while nxt < len(jobs) or running:
            while nxt < len(jobs) and len(running) < parallel:
                try:
                    pid = os.fork()
                except OSError as exc:
                    _say({"job": nxt, "error": f"fork failed ({exc})"})
                    nxt += 1
                    continue
                if pid == 0:
                    _forked_child(*jobs[nxt])
                running[pid] = nxt
                nxt += 1
            if running:
                pid, status = os.waitpid(-1, 0)
                if pid in running:
                    _say({"job": running.pop(pid), "pid": pid, "status": status})
        _say({"done": True})


def _say(msg: dict[str, Any]) -> None:
    """One line to the parent, unbuffered (a forked child inherits no pending output)."""
    data = (json.dumps(msg) + "\n").encode()
    while data:
        data = data[os.write(1, data) :]


def _forked_child(spec_path: str, out_path: str, log_path: str) -> NoReturn:
    """One job in a child of the zygote: stdout and stderr to its log, stdin closed, an alarm
    after :data:`CHILD_TIMEOUT_S` (SIGALRM ends it: over time), then :func:`child_main`."""
    import signal
    import traceback

    status = 1
    try:
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        fd = os.open(os.devnull, os.O_RDONLY)
        os.dup2(fd, 0)
        os.close(fd)
        signal.alarm(math.ceil(CHILD_TIMEOUT_S))
        status = child_main(spec_path, out_path)
    except BaseException:  # the child never returns into the zygote's loop
        traceback.print_exc()
        status = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(status)


#: callgrind's total of the run (the file's ``summary:`` header line reads 0 with collection off)
_TOTALS = re.compile(r"^totals:\s+(\d+)", re.MULTILINE)


class ChildFailed(Exception):
    """One line: which child failed and why (recorded per entry, never a traceback)."""


@dataclass(frozen=True)
class Job:
    """One job of a batch: ``entry`` (None: the probe) replaying ``states``."""

    entry: str | None
    states: ReplayStates | None = None
    extra_units: int = 0

    @property
    def name(self) -> str:
        return self.entry or PROBE


def _exit_text(code: int) -> str:
    """``exit status N`` or ``killed by SIGNAME`` for a return code (negative: a signal)."""
    import signal

    if code >= 0:
        return f"exit status {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"


def _last_line(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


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
def fresh_bytecode(folder: Path | None = None) -> None:
    """Write the missing or stale bytecode (``.pyc``) of this package before the zygote starts.

    Otherwise the zygote (whose environment lets it write bytecode) compiles every module
    edited since the last gate, and what compiling allocates moves where the counted code's
    data lands: the first gate after an edit read ``pf`` 1.0201 of its baseline, the next ones
    0.9996.  ``compileall`` checks each module's source time and size, so this is quick when
    nothing changed; the installed packages' bytecode is written at installation (``make
    install``).  A module whose bytecode cannot be written (a read-only installation) is
    skipped: compileall reports it in its result, never raises, and the zygote then compiles
    alike in every gate."""
    import compileall

    import mpc_bench

    root = Path(mpc_bench.__file__).parent if folder is None else folder
    compileall.compile_dir(str(root), quiet=2, workers=1)


#: how long the parent waits for the zygote's next line before it kills it (a child's own
#: alarm ends it after CHILD_TIMEOUT_S; this covers a zygote that hangs)
_LINE_TIMEOUT_S = CHILD_TIMEOUT_S + 120.0


class Counter:
    """Ready to count: the shim, the parent-side key fields, the probe's key and unit, and the
    zygote (one valgrind process, :func:`zygote_main`) that forks every counting child."""

    def __init__(self, shim: Path, static: dict[str, str]) -> None:
        self.shim = shim
        self.static = static  #: the key's fields read outside valgrind (compiler, valgrind)
        self._dir = Path(tempfile.mkdtemp(prefix="mpc-bench-icount."))
        self._batches = 0
        self._buf = b""
        self._proc: subprocess.Popen[bytes] | None = None
        fresh_bytecode()
        argv = [
            "valgrind",
            "--tool=callgrind",
            "--instr-atstart=no",
            "--collect-atstart=no",
            f"--callgrind-out-file={self._dir / 'callgrind.out.%p'}",
            f"--log-file={self._dir / 'valgrind.log.%p'}",
            sys.executable,
            "-m",
            "mpc_bench.jobs.regress_icount",
            "--zygote",
            str(shim),
        ]
        try:
            with open(self._dir / "zygote.stderr", "wb") as err:
                self._proc = subprocess.Popen(
                    argv,
                    env=child_env(),
                    cwd="/",
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    stderr=err,
                    start_new_session=True,  # its own process group: killed whole
                )
        except OSError as exc:
            self.close()
            raise ChildFailed(f"{PROBE}: valgrind did not start ({exc})") from None
        probe = self.run([Job(None)])[0]
        if isinstance(probe, ChildFailed):
            self.close()
            raise probe
        self.key: CountKey = probe.key
        #: instructions per :func:`work_unit` call
        self.unit_instructions: float = probe.instructions / probe.steps

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def close(self) -> None:
        """End the zygote (EOF on its stdin: it exits between batches; killed with its
        children if it does not within 30 s) and remove its files."""
        proc, self._proc = self._proc, None
        try:
            if proc is None:
                return
            try:
                if proc.stdin is not None:
                    proc.stdin.close()
            except OSError:
                pass
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                _kill(proc)
            except BaseException:  # Ctrl-C while waiting
                _kill(proc)
                raise
            finally:
                if proc.stdout is not None:
                    proc.stdout.close()
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)

    def run(self, jobs: list[Job], parallel: int = 1) -> list[ChildCount | ChildFailed]:
        """Count ``jobs`` in one batch, ``parallel`` children at a time: per job its count,
        or :class:`ChildFailed` (one line).  Any exception here (Ctrl-C) kills the zygote."""
        try:
            return self._run(jobs, parallel)
        except BaseException:
            if self._proc is not None:
                _kill(self._proc)
            self.close()
            raise

    def _run(self, jobs: list[Job], parallel: int) -> list[ChildCount | ChildFailed]:
        self._batches += 1
        paths = []
        for i, job in enumerate(jobs):
            stem = self._dir / f"b{self._batches}-j{i}"
            spec, out, log = (Path(f"{stem}.{s}") for s in ("spec.json", "out.json", "log"))
            spec.write_text(
                json.dumps(
                    {
                        "entry": job.entry,
                        "shim": str(self.shim),
                        "x0": [] if job.states is None else [list(x) for x in job.states.x0],
                        "target": []
                        if job.states is None
                        else [list(t) for t in job.states.target],
                        "extra_units": job.extra_units,
                    }
                ),
                encoding="utf-8",
            )
            paths.append((spec, out, log))
        results: list[ChildCount | ChildFailed | None] = [None] * len(jobs)
        batch = {"jobs": [{"spec": str(s), "out": str(o), "log": str(g)} for s, o, g in paths]}
        why = self._send({**batch, "parallel": max(1, parallel)})
        while why is None:
            msg, why = self._receive()
            if msg is None:
                break
            if msg.get("done"):
                break
            i = int(msg["job"])
            if "error" in msg:
                results[i] = ChildFailed(f"{jobs[i].name}: {msg['error']}")
            else:
                spec, out, log = paths[i]
                results[i] = self._collect(
                    jobs[i].name, int(msg["pid"]), int(msg["status"]), out, log
                )
        for i, (spec, out, log) in enumerate(paths):
            for p in (spec, out, log):
                p.unlink(missing_ok=True)
            if results[i] is None:
                results[i] = ChildFailed(f"{jobs[i].name}: {why or 'the zygote reported nothing'}")
        return [r for r in results if r is not None]

    def _send(self, msg: dict[str, Any]) -> str | None:
        proc = self._proc
        if proc is None or proc.stdin is None:
            return "the valgrind zygote is not running"
        try:
            proc.stdin.write((json.dumps(msg) + "\n").encode())
            proc.stdin.flush()
        except OSError:
            return self._died()
        return None

    def _receive(self) -> tuple[dict[str, Any] | None, str | None]:
        """The zygote's next line, or (None, why it ended)."""
        import select

        proc = self._proc
        assert proc is not None and proc.stdout is not None
        fd = proc.stdout.fileno()
        deadline = time.monotonic() + _LINE_TIMEOUT_S
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self._died(grace_s=0.0)
                return None, f"the valgrind zygote answered nothing for {_LINE_TIMEOUT_S:.0f} s"
            chunk = os.read(fd, 65536)
            if not chunk:
                return None, self._died()
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        try:
            msg = json.loads(line)
        except ValueError:
            self._died(grace_s=0.0)
            return None, f"the valgrind zygote wrote {line[:80]!r}"
        return msg, None

    def _died(self, grace_s: float = 5.0) -> str:
        """Why the zygote ended (its stdout closed, or it stopped answering): the last line
        it wrote to stderr, else its exit status.  Killed with the children it leaves
        behind (its process group) after ``grace_s``."""
        proc = self._proc
        assert proc is not None
        end = time.monotonic() + grace_s
        while time.monotonic() < end:  # exited (not reaped: its pid still names its group)?
            try:
                if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT):
                    break
            except ChildProcessError:
                break
            time.sleep(0.05)
        _kill(proc)
        why = _last_line(self._dir / "zygote.stderr") or _exit_text(proc.returncode)
        self.close()
        return f"the valgrind zygote died ({why})"

    def _collect(
        self, name: str, pid: int, status: int, out: Path, log: Path
    ) -> ChildCount | ChildFailed:
        import signal

        cg = self._dir / f"callgrind.out.{pid}"
        try:
            code = os.waitstatus_to_exitcode(status)
            if code == -signal.SIGALRM:
                return ChildFailed(f"{name}: the valgrind child ran over {CHILD_TIMEOUT_S:.0f} s")
            if code != 0 or not out.is_file():
                why = _last_line(log) or _exit_text(code)
                return ChildFailed(f"{name}: the valgrind child failed ({why})")
            text = cg.read_text(encoding="utf-8", errors="replace") if cg.is_file() else ""
            totals = _TOTALS.findall(text)
            if not totals:
                return ChildFailed(f"{name}: callgrind wrote no instruction total ({cg.name})")
            from ..store.records import RecordError, read_value

            try:
                data = json.loads(out.read_text(encoding="utf-8"))
                key = read_value(CountKey, {**data["key"], **self.static}, "child", "key")
                return ChildCount(key, int(totals[-1]), int(data["steps"]), int(data["iterations"]))
            except (RecordError, KeyError, TypeError, ValueError) as exc:
                return ChildFailed(f"{name}: the child's report is malformed ({exc})")
        finally:
            cg.unlink(missing_ok=True)
            (self._dir / f"valgrind.log.{pid}").unlink(missing_ok=True)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    """Kill the zygote's process group (the zygote and its children), then reap the zygote;
    only before it is reaped, so that its pid still names its group."""
    import signal

    if proc.returncode is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except OSError:  # the group is gone already
            pass
    proc.wait()


#: a live counter per (shim, zygote environment, parent-side key fields): what the probe
#: measures depends on nothing else, so a second gate in one process (the tests, the Python
#: API) does not pay for a second zygote start and probe (about 5 s); closed at exit
_PROBED: dict[tuple[str, tuple[tuple[str, str], ...], tuple[tuple[str, str], ...]], Counter] = {}


@atexit.register
def _close_counters() -> None:
    for counter in _PROBED.values():
        counter.close()
    _PROBED.clear()


def start_counter() -> Counter:
    """Build the shim, start the zygote and run the probe child (method, step 3), once per
    process and environment while its zygote lives; BaselineError with one line when that
    fails (nothing can be counted here)."""
    shim = build_shim()
    static = {"compiler": compiler_version(), "valgrind": _first_line(["valgrind", "--version"])}
    memo = (str(shim), tuple(sorted(child_env().items())), tuple(sorted(static.items())))
    old = _PROBED.pop(memo, None)
    if old is not None:
        if old.alive:
            _PROBED[memo] = old
            return old
        old.close()
    try:
        counter = Counter(shim, static)
    except ChildFailed as exc:
        raise BaselineError(f"the instruction gate cannot count here: {exc}") from None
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
    """Count every entry ``runs`` times in one batch, ``jobs`` children at a time: (the
    counts, one line per entry whose child failed or ran under another key than the probe's)."""
    extra = extra or {}
    work = [n for _ in range(runs) for n in names]
    results = counter.run([Job(n, states[n], extra.get(n, 0)) for n in work], jobs)
    counts: dict[str, list[ChildCount]] = {n: [] for n in names}
    failures: dict[str, str] = {}
    for n, r in zip(work, results, strict=True):
        if isinstance(r, ChildFailed):
            failures.setdefault(n, str(r))
        else:
            counts[n].append(r)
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


if __name__ == "__main__":  # the zygote under valgrind (method, step 2)
    if sys.argv[1:2] != ["--zygote"] or len(sys.argv) != 3:
        sys.exit(
            "usage: python -m mpc_bench.jobs.regress_icount --zygote SHIM (the gate starts it)"
        )
    sys.exit(zygote_main(sys.argv[2]))
