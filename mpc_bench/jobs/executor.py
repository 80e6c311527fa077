"""The one executor of bench, tune and claims: cells run in local processes or on Dask.

A *cell* is one closed-loop run (:func:`mpc_bench.jobs.cell.run_cell`).  :func:`execute` runs one
cell wherever it is sent and returns its files as bytes (never raising: a failure comes back as
a failed result with the error); the client, the one process that owns the result folder,
writes them through :class:`~mpc_bench.store.results.ResultsStore`.  So workers need no shared file
system, and a cell is finished exactly when its ``run.json`` is in place.

Executors:

- :class:`LocalExecutor`: ``jobs`` worker processes (``spawn``, BLAS/OpenMP pinned to one thread
  before numpy is imported), never more than the cores so that timed cells do not share one;
  ``in_process`` runs the cells in this process instead (``--jobs 1``).  The default is one
  worker process (:data:`DEFAULT_JOBS`): cells one at a time, each isolated from the client.
  Cells that run side by side slow each other's steps although each has its own core (shared
  caches and memory; on this project's 2-core VM two concurrent cells raised p50 step times by
  15-110 %: ``ipopt`` 1.37 → 1.81 ms, ``fatrop`` 0.33 → 0.52 ms, ``sqp [c]`` 0.020 → 0.042 ms on
  fig5), so parallel cells are an explicit choice (``--jobs N``), for speed over timing fidelity.
- :class:`DaskExecutor`: the cells as tasks on a Dask cluster, ``address`` a scheduler
  (``tcp://host:8786``) or ``"local"`` for a ``LocalCluster`` of one single-threaded worker
  process per core (at most).  Remote workers should be started with one thread each and
  ``OPENBLAS_NUM_THREADS=1`` for timings to mean anything.

Both submit at most one cell per worker at a time, report progress through a
:class:`ProgressSink` (the command line draws it), and on Ctrl-C cancel what has not started,
keep what finished and return ``interrupted = True``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from ..errors import ConfigError
from ..sim.scenario import Scenario
from ..store.records import RunRecord
from ..store.results import RUN_JSON, ResultsStore

KILL_ENV = "MPC_BENCH_TEST_KILL"  #: test-only hook (:func:`_test_kill`)
THREAD_VARS = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


@dataclass
class Cell:
    """One run of a matrix or sweep, and what became of it."""

    scenario: str  #: scenario name (file stem)
    source: str | Scenario  #: a shipped name, a path, or the scenario itself
    controller: str
    config: str
    overrides: dict[str, Any]
    settings: dict[str, Any]  #: fully resolved (what run.json will hold)
    n_steps: int  #: control steps of the scenario (charged the budget if the cell fails)
    config_overrides: dict[str, Any] = field(default_factory=dict)  #: the --config part only
    status: str = "pending"  #: pending | ok | failed | resumed | cancelled
    error: str = ""
    elapsed_s: float = math.nan
    record: RunRecord | None = field(default=None, repr=False)
    #: ensemble member (docs/ensembles.md): 0 the unperturbed run, whose folder keeps the
    #: plain name; member m >= 1 runs in ``<name>__m<m>`` with ``member = m`` in its settings
    member: int = 0

    @property
    def name(self) -> str:
        from .cell import cell_name

        base = cell_name(self.scenario, self.controller, self.config)
        return base if self.member == 0 else f"{base}__m{self.member:03d}"

    def task(self) -> CellTask:
        return CellTask(self.name, self.source, self.controller, self.config, self.overrides)


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to run a cell (picklable)."""

    name: str
    source: str | Scenario
    controller: str
    config: str
    overrides: dict[str, Any]
    #: the cell's folder, when the worker shares the client's file system (a local executor
    #: writing to a store): trace.csv is then streamed to a temporary file there instead of
    #: coming back as bytes (``CellResult.spooled``)
    spool_dir: str | None = None


@dataclass(frozen=True)
class CellResult:
    """What a worker sends back."""

    name: str
    status: str  #: ok | failed
    error: str
    elapsed_s: float
    files: dict[str, bytes] | None  #: the cell's files (None when it failed)
    #: files written to temporary files in ``CellTask.spool_dir``: name -> temporary path,
    #: for the client to rename into place (``ResultsStore.write_cell``)
    spooled: dict[str, str] = field(default_factory=dict)


def execute(task: CellTask) -> CellResult:
    """Run one cell and render its files; never raises (a failure is a failed result).

    The files come back as bytes (what crosses a process or a Dask connection), except
    trace.csv when the task has a ``spool_dir``: it is streamed there a chunk at a time, so
    that no process holds a long run's trace whole (15 MB for 30,000 steps)."""
    t = time.perf_counter()
    _test_kill(task.name)
    spooled: dict[str, str] = {}
    try:
        from pathlib import Path

        from ..store import atomic
        from ..store.results import TRACE_CSV
        from .cell import run_cell, run_files, trace_csv_chunks

        outcome = run_cell(task.source, task.controller, task.overrides, config_name=task.config)
        if task.spool_dir is None:
            files = run_files(outcome)
        else:
            tmp = atomic.spool_chunks(Path(task.spool_dir) / TRACE_CSV, trace_csv_chunks(outcome))
            spooled[TRACE_CSV] = str(tmp)
            files = {RUN_JSON: atomic.json_bytes(outcome.record.to_dict())}
        return CellResult(task.name, "ok", "", time.perf_counter() - t, files, spooled)
    except Exception as exc:  # the library raises; the runner records and goes on
        _discard(spooled)
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        return CellResult(task.name, "failed", msg, time.perf_counter() - t, None)


def _discard(spooled: dict[str, str]) -> None:
    for tmp in spooled.values():
        try:
            os.unlink(tmp)
        except OSError:
            pass


def _test_kill(name: str) -> None:
    """Test-only hook: ``MPC_BENCH_TEST_KILL="cell[,cell...]"`` makes the worker process running
    one of these cells kill itself with SIGKILL (only in a worker, never the main process), so
    the tests can show that a bench survives a dead worker.  Never set it otherwise."""
    names = os.environ.get(KILL_ENV, "")
    if names and name in names.split(","):
        import multiprocessing as mp
        import signal

        if mp.parent_process() is not None:
            os.kill(os.getpid(), signal.SIGKILL)


class ProgressSink(Protocol):
    """Where an executor reports progress (the command line's progress bar)."""

    def update(self, done: int, running: int, left: int) -> None: ...

    def cell_done(self, cell: Cell) -> None: ...


class _Silent:
    def update(self, done: int, running: int, left: int) -> None:
        pass

    def cell_done(self, cell: Cell) -> None:
        pass


def pin_threads() -> None:
    """One BLAS/OpenMP thread per process (before numpy is imported in a worker)."""
    for k in THREAD_VARS:
        os.environ[k] = "1"


def _worker_init() -> None:
    import signal

    pin_threads()
    # Ctrl-C is the parent's business: it cancels pending cells and ends the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: worker processes when ``--jobs`` is not given (module docstring: timed cells run alone)
DEFAULT_JOBS = 1


def local_jobs(requested: int | None, n_cells: int, default: int | None = DEFAULT_JOBS):
    """(jobs, capped): ``requested`` (else ``default``; None: every core) capped at the cores and
    the cells."""
    cores = os.cpu_count() or 1
    if requested is not None and requested < 1:
        raise ConfigError(f"--jobs {requested} must be >= 1")
    if requested is None:
        requested = cores if default is None else default
    jobs = requested
    capped = jobs > cores
    return max(1, min(jobs, cores, n_cells)), capped


class Executor(Protocol):
    description: str

    def run(
        self, tasks: Sequence[CellTask], done: Callable[[CellResult], None], progress: ProgressSink
    ) -> bool: ...


class LocalExecutor:
    """Cells in ``jobs`` local worker processes (module docstring)."""

    #: the workers write to the client's file system (``CellTask.spool_dir``)
    shares_files = True

    def __init__(self, jobs: int, in_process: bool | None = None):
        """``in_process``: run the cells in this process (default: when ``jobs`` is 1)."""
        self.jobs = jobs
        self.in_process = jobs == 1 if in_process is None else in_process
        if self.in_process and jobs != 1:
            raise ConfigError(f"cells run in this process one at a time, not {jobs} at once")
        self.description = (
            "one cell at a time in this process"
            if self.in_process
            else f"{jobs} local worker process{'es' if jobs > 1 else ''}"
        )

    def run(self, tasks, done, progress) -> bool:
        if self.in_process:
            for i, t in enumerate(tasks):
                progress.update(i, 1, len(tasks) - i - 1)
                done(execute(t))
            return False
        return self._pool(list(tasks), done, progress)

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(
            max_workers=self.jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init
        )

    #: how long :meth:`_end_pool` waits for a terminated worker to exit [s]
    END_WAIT_S = 5.0

    @staticmethod
    def _end_pool(ex) -> None:
        """End a pool's workers now (SIGTERM), then reap them: a terminated worker that is not
        waited for stays a zombie of this process until it exits, and is then left to init
        (here: about 1.5 s more before the process group was gone)."""
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(LocalExecutor.END_WAIT_S)

    def _pool(self, queue: list[CellTask], done, progress) -> bool:
        """Run ``queue`` in a pool of ``jobs`` workers, surviving the death of a worker.

        When a worker process dies (SIGKILL, a segfault, the OOM killer), the pool breaks and
        every running future fails with ``BrokenProcessPool``, whichever worker died: the pool
        does not say which cell was at fault.  So every cell that was running then becomes a
        *suspect*: the broken pool is ended and replaced, and the suspects are rerun **one at a
        time, alone** in the new pool.  A suspect that finishes alone was not at fault (its
        first attempt wrote nothing: a cell's files are written by this process only after it
        returns) and is recorded as usual; a suspect whose worker dies again while it runs
        alone is the culprit and is recorded as failed with the cause, and the pool is
        replaced once more.  Then the queue goes on in parallel.  Cost: at most ``jobs``
        cells are run twice per death; no cell is ever blamed for another's death, and a
        death that does not recur (e.g. memory pressure from a neighbour) costs no cell."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        pin_threads()  # spawned workers inherit the environment before they import numpy
        pool = [self._new_pool()]  # a list: the KeyboardInterrupt handler ends the current one
        futures: dict[Any, CellTask] = {}
        suspects: list[CellTask] = []
        n_done = 0

        def replace() -> None:
            self._end_pool(pool[0])
            pool[0] = self._new_pool()

        try:
            while queue or futures or suspects:
                if suspects:  # isolate: one suspect alone in the fresh pool
                    t = suspects.pop(0)
                    progress.update(n_done, 1, len(queue) + len(suspects))
                    try:
                        res = pool[0].submit(execute, t).result()
                    except BrokenProcessPool:
                        res = CellResult(t.name, "failed", _DIED, 0.0, None)
                        replace()
                    except Exception as exc:
                        res = CellResult(t.name, "failed", f"worker: {exc}", 0.0, None)
                    n_done += 1
                    done(res)
                    continue
                # submit no more than `jobs` cells at a time so that "running" is what runs
                while queue and len(futures) < self.jobs:
                    t = queue.pop(0)
                    try:
                        futures[pool[0].submit(execute, t)] = t
                    except BrokenProcessPool:
                        # a worker died between the last wait and this submit: the cell
                        # never started, so it goes back to the queue, and the running
                        # ones are handled as below when their futures fail
                        queue.insert(0, t)
                        if not futures:  # nothing left to tell of the death: start anew
                            replace()
                            continue
                        break
                progress.update(n_done, len(futures), len(queue))
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                broken = False
                for f in finished:
                    t = futures.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken = True
                        suspects.append(t)
                        continue
                    except Exception as exc:  # e.g. a result that cannot be unpickled
                        res = CellResult(t.name, "failed", f"worker: {exc}", 0.0, None)
                    n_done += 1
                    done(res)
                if broken:
                    for f, t in list(futures.items()):
                        if f.done() and f.exception() is None:
                            n_done += 1
                            done(f.result())
                        else:
                            suspects.append(t)
                    futures.clear()
                    replace()
            pool[0].shutdown(wait=True)
            return False
        except KeyboardInterrupt:
            # Running cells are abandoned (their files are written by this process only after
            # they return, so nothing half-done counts as finished); the workers ignore SIGINT,
            # so end them here.
            self._end_pool(pool[0])
            return True


_DIED = (
    "worker process died while running this cell (killed or crashed, e.g. SIGKILL, a "
    "segfault or out of memory); it died again when rerun alone"
)


class DaskExecutor:
    """Cells as tasks on a Dask cluster (module docstring)."""

    #: a Dask worker may run on another machine: its files come back as bytes
    shares_files = False

    def __init__(self, address: str, jobs: int | None = None):
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise ConfigError(
                "--dask needs the optional Dask extra: pip install 'mpc_bench[dask]'"
            ) from None
        self.address = address
        self.jobs = jobs
        self.description = (
            "a local Dask cluster" if address == "local" else f"the Dask scheduler {address}"
        )

    def _client(self):
        from dask.distributed import Client, LocalCluster

        if self.address == "local":
            pin_threads()  # the worker processes inherit it before they import numpy
            n = local_jobs(self.jobs, 1 << 30, default=None)[0]
            cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
            )
            return Client(cluster), cluster
        try:
            return Client(self.address, timeout="10s"), None
        except Exception as exc:  # OSError, TimeoutError, ValueError from a bad address
            msg = " ".join(str(exc).split()) or type(exc).__name__
            raise ConfigError(
                f"cannot connect to the Dask scheduler at {self.address!r} ({msg}); "
                "start one with `dask scheduler` or check the address"
            ) from None

    def run(self, tasks, done, progress) -> bool:
        from dask.distributed import as_completed

        client, cluster = self._client()
        try:
            width = max(1, sum(client.nthreads().values()))
            queue = list(tasks)
            futures: dict[Any, CellTask] = {}
            n_done = 0
            stamp = time.time_ns()

            def submit(t: CellTask) -> Any:
                fut = client.submit(execute, t, pure=False, key=f"mpc-bench-{t.name}-{stamp}")
                futures[fut] = t
                return fut

            pending = as_completed([submit(queue.pop(0)) for _ in range(min(width, len(queue)))])
            progress.update(n_done, len(futures), len(queue))
            try:
                for fut in pending:
                    t = futures.pop(fut)
                    try:
                        res = fut.result()
                    except Exception as exc:  # a worker that died or a lost task
                        res = CellResult(t.name, "failed", f"dask worker: {exc}", 0.0, None)
                    n_done += 1
                    done(res)
                    if queue:
                        pending.add(submit(queue.pop(0)))
                    progress.update(n_done, len(futures), len(queue))
            except KeyboardInterrupt:
                client.cancel(list(futures))
                return True
            return False
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


def run_cells(
    cells: Sequence[Cell],
    store: ResultsStore | None,
    executor: Executor,
    progress: ProgressSink | None = None,
) -> bool:
    """Run the pending cells, write their files, update each cell; True if interrupted.

    Without a store nothing is written: each finished cell gets its record from the returned
    ``run.json`` (for jobs that only need the metrics, like the claims)."""
    sink = progress or _Silent()
    pending = [c for c in cells if c.status == "pending"]
    by_name = {c.name: c for c in pending}
    n_before = len(cells) - len(pending)

    def done(res: CellResult) -> None:
        c = by_name[res.name]
        c.status, c.error, c.elapsed_s = res.status, res.error, res.elapsed_s
        if res.status == "ok" and res.files is not None:
            if store is None:
                _discard(res.spooled)
                c.record = RunRecord.from_dict(json.loads(res.files[RUN_JSON]), c.name)
            else:
                try:
                    store.write_cell(c.name, res.files, res.spooled)
                except OSError as exc:
                    c.status, c.error = "failed", f"cannot write {store.cell_dir(c.name)}: {exc}"
        else:
            _discard(res.spooled)
        sink.cell_done(c)

    tasks = [c.task() for c in pending]
    if store is not None and getattr(executor, "shares_files", False):
        tasks = [replace(t, spool_dir=str(store.cell_dir(t.name))) for t in tasks]
    try:
        interrupted = executor.run(tasks, done, _Offset(sink, n_before, len(cells)))
    except KeyboardInterrupt:
        interrupted = True
    for c in cells:
        if c.status == "pending":
            c.status = "cancelled"
    return interrupted


class _Offset:
    """Progress of the pending cells, shown against the whole matrix (resumed cells count)."""

    def __init__(self, sink: ProgressSink, before: int, total: int):
        self.sink, self.before, self.total = sink, before, total

    def update(self, done: int, running: int, left: int) -> None:
        self.sink.update(self.before + done, running, left)

    def cell_done(self, cell: Cell) -> None:
        self.sink.cell_done(cell)
