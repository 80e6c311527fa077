"""How long a compiled kernel takes: per call from Python, and inside the compiled code.

Method (indicative numbers on a loaded machine; medians of ``repeats`` blocks of ``n`` calls):

- ``python_call_us``: wall time of :meth:`Kernel.call` from Python (the ctypes call on
  preallocated buffers), timed with ``perf_counter_ns`` around a block of calls;
- ``step_call_us``: the same for a wrapper call of the kernel (the ``__call__`` of
  :class:`~.pmp_hand.PMPHandKernel` or :class:`~.pmp_step.PMPStepKernel`): input copies, the
  call, output copies;
- ``ctypes_noop_us``: the same ctypes call of an empty C function with the kernel's signature:
  the fixed cost of crossing from Python into C;
- ``c_us``: time per call inside C: a small C loop (compiled and cached like every kernel) calls
  the entry point ``n`` times between two ``clock_gettime(CLOCK_MONOTONIC)`` reads, so neither
  Python nor ctypes is in the number.
"""

from __future__ import annotations

import ctypes
import statistics
import time
from collections.abc import Callable

from ..errors import SolverError
from .build import build_source
from .kernel import Kernel

_TIMER_C = r"""
#include <time.h>

typedef int (*mpc_bench_entry)(const double**, double**, long long int*, double*, int);

/* ns per call of `fn` over n calls; negative if a call reports an error */
double mpc_bench_time_calls(void* fn, long long int n, const double** arg, double** res,
                            long long int* iw, double* w, int mem) {
  struct timespec t0, t1;
  mpc_bench_entry f = (mpc_bench_entry) fn;
  long long int i;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (i = 0; i < n; ++i) {
    if (f(arg, res, iw, w, mem)) return -1.0;
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  return ((double) (t1.tv_sec - t0.tv_sec) * 1e9 + (double) (t1.tv_nsec - t0.tv_nsec)) / n;
}

int mpc_bench_noop(const double** arg, double** res, long long int* iw, double* w, int mem) {
  (void) arg; (void) res; (void) iw; (void) w; (void) mem;
  return 0;
}
"""


def _timer_library() -> ctypes.CDLL:
    _, handle, _, _ = build_source(_TIMER_C)
    handle.mpc_bench_time_calls.restype = ctypes.c_double
    handle.mpc_bench_noop.restype = ctypes.c_int
    handle.mpc_bench_noop.argtypes = None  # type: ignore[assignment]
    return handle


def _median_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    blocks = []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        for _ in range(n):
            fn()
        blocks.append((time.perf_counter_ns() - t) / n / 1e3)
    return statistics.median(blocks)


def time_kernel(
    kernel: Kernel, n: int = 2000, repeats: int = 15, step: Callable[[], object] | None = None
) -> dict[str, float]:
    """Timings of one kernel in µs (module docstring); ``step`` is an optional wrapper call."""
    timer = _timer_library()
    fn_ptr = ctypes.cast(kernel.c_function, ctypes.c_void_p)
    arg, res, iw, w, mem = kernel.c_args
    inside = [
        timer.mpc_bench_time_calls(fn_ptr, ctypes.c_longlong(n), arg, res, iw, w, mem) / 1e3
        for _ in range(repeats)
    ]
    if min(inside) < 0:
        raise SolverError(f"compiled kernel {kernel.name} returned an error while timed")
    noop = timer.mpc_bench_noop
    out = {
        "c_us": statistics.median(inside),
        "c_min_us": min(inside),
        "python_call_us": _median_us(kernel.call, n, repeats),
        "ctypes_noop_us": _median_us(lambda: noop(*kernel.c_args), n, repeats),
    }
    if step is not None:
        out["step_call_us"] = _median_us(step, n, repeats)
    return out


_CALIBRATION_C = r"""
#include <math.h>

/* A fixed piece of dense double-precision work in the shape of a compiled MPC step: a 32 × 32
   Cholesky factorisation and solve, then elementwise sqrt / exp / division; returns a checksum
   so that the compiler cannot drop the work. */
double mpc_bench_calibration_unit(void) {
  enum { n = 32 };
  double a[n][n], b[n], acc = 0.0;
  int i, j, k, rep;
  for (rep = 0; rep < 4; ++rep) {
    for (i = 0; i < n; ++i) {
      b[i] = 1.0 + 0.01 * i + rep;
      for (j = 0; j < n; ++j) a[i][j] = (i == j ? n : 0.0) + 1.0 / (1.0 + i + j);
    }
    for (j = 0; j < n; ++j) {
      for (k = 0; k < j; ++k) a[j][j] -= a[j][k] * a[j][k];
      a[j][j] = sqrt(a[j][j]);
      for (i = j + 1; i < n; ++i) {
        for (k = 0; k < j; ++k) a[i][j] -= a[i][k] * a[j][k];
        a[i][j] /= a[j][j];
      }
    }
    for (i = 0; i < n; ++i) {
      for (k = 0; k < i; ++k) b[i] -= a[i][k] * b[k];
      b[i] /= a[i][i];
    }
    for (i = 0; i < n; ++i) acc += exp(-b[i] * b[i]) + sqrt(fabs(b[i]) + 1.0) / (1.0 + b[i] * b[i]);
  }
  return acc;
}
"""


def c_calibration_unit() -> Callable[[], float]:
    """One unit of fixed compiled work (a C loop built and cached like every kernel), for the
    regression gate: a compiled controller's step is normalised by work of its own kind, which
    the machine's state (frequency, a neighbour's cache use) slows alike, unlike numpy's
    interpreter-bound calibration."""
    _, handle, _, _ = build_source(_CALIBRATION_C)
    fn = handle.mpc_bench_calibration_unit
    fn.restype = ctypes.c_double
    fn.argtypes = []
    return fn
