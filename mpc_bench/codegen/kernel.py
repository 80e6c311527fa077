"""Calling one compiled entry point through ctypes, on buffers allocated once.

The generated C of a Function ``f`` exports
``int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)``
and ``int f_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w)``.
A :class:`Kernel` asks ``f_work`` for the work sizes once, allocates the ``arg``/``res`` pointer
arrays, the ``iw``/``w`` work vectors and one numpy array per input and output (CasADi's dense
column-major layout, so an (n, m) matrix is a Fortran-ordered (n, m) array), and fixes the
ctypes arguments.  A call then only copies the given inputs into their buffers and calls the C
function: no allocation, no conversion.  Outputs are the kernel's own buffers, overwritten by the
next call; copy what must outlive it.  One Kernel is not thread-safe; build one per user.
"""

from __future__ import annotations

import ctypes
import weakref

import casadi as ca
import numpy as np

from ..errors import SolverError

_c_ll = ctypes.c_longlong


#: (rows, columns) of one dense input or output
Shape = tuple[int, int]


def function_shapes(function: ca.Function) -> tuple[list[Shape], list[Shape]]:
    """Input and output shapes of a CasADi Function whose arguments are all dense."""
    sparsities = {
        "input": [function.sparsity_in(i) for i in range(function.n_in())],
        "output": [function.sparsity_out(i) for i in range(function.n_out())],
    }
    for kind, sps in sparsities.items():
        for i, sp in enumerate(sps):
            if not sp.is_dense():
                raise SolverError(f"{function.name()}: {kind} {i} is sparse; densify it first")
    ins, outs = ([(sp.size1(), sp.size2()) for sp in sps] for sps in sparsities.values())
    return ins, outs


class Kernel:
    """One compiled entry point with preallocated inputs, outputs and work vectors.

    ``inputs``/``outputs`` are dense (rows, columns) shapes in the entry point's argument order:
    those of the CasADi Function it was generated from (:func:`function_shapes`), or of a
    hand-written C function that follows the same calling convention.
    """

    def __init__(self, handle: ctypes.CDLL, name: str, inputs: list[Shape], outputs: list[Shape]):
        self.name = name
        self.n_in, self.n_out = len(inputs), len(outputs)
        self.inputs = tuple(_buffer(shape) for shape in inputs)
        self.outputs = tuple(_buffer(shape) for shape in outputs)
        try:
            fn = handle[name]
            work = handle[f"{name}_work"]
        except AttributeError:
            raise SolverError(f"the compiled library has no entry point {name!r}") from None
        sz = [_c_ll() for _ in range(4)]
        work.restype = ctypes.c_int
        if work(*(ctypes.byref(s) for s in sz)):
            raise SolverError(f"{name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (max(int(s.value), 1) for s in sz)
        # the C code may use arg/res slots beyond n_in/n_out as scratch for nested calls
        self._arg = (ctypes.c_void_p * max(sz_arg, self.n_in))(
            *(a.ctypes.data for a in self.inputs)
        )
        self._res = (ctypes.c_void_p * max(sz_res, self.n_out))(
            *(a.ctypes.data for a in self.outputs)
        )
        self._iw = np.zeros(sz_iw, dtype=np.int64)
        self._w = np.zeros(sz_w, dtype=np.float64)
        self._mem = self._checkout(handle, name)
        fn.restype = ctypes.c_int
        fn.argtypes = None  # type: ignore[assignment]  # ctypes objects already: no conversion
        #: the C entry point and its fixed ctypes arguments (for timing loops in C)
        self.c_function = fn
        self.c_args = (
            self._arg,
            self._res,
            ctypes.c_void_p(self._iw.ctypes.data),
            ctypes.c_void_p(self._w.ctypes.data),
            ctypes.c_int(self._mem),
        )
        self._handle = handle  # keeps the library loaded as long as the kernel lives

    def _checkout(self, handle: ctypes.CDLL, name: str) -> int:
        """Memory slot of the generated ``checkout``/``release`` protocol (0 when stateless)."""
        try:
            incref, checkout = handle[f"{name}_incref"], handle[f"{name}_checkout"]
            release, decref = handle[f"{name}_release"], handle[f"{name}_decref"]
        except AttributeError:
            return 0
        checkout.restype = ctypes.c_int
        incref()
        mem = int(checkout())
        if mem < 0:
            raise SolverError(f"{name}_checkout failed")
        weakref.finalize(self, _release, release, decref, mem)
        return mem

    def args_with_input(self, index: int, buffer: np.ndarray) -> tuple:
        """:attr:`c_args` with input ``index`` read from ``buffer`` (e.g. one of the outputs, so
        that a step's output is the next step's input in place) instead of its own buffer.
        ``buffer`` must outlive the arguments and hold the input's dense layout."""
        arg, *rest = self.c_args
        alias = (ctypes.c_void_p * len(arg))(*arg)
        alias[index] = buffer.ctypes.data
        return (alias, *rest)

    def call(self) -> None:
        """Run the C function on the current contents of :attr:`inputs`."""
        if self.c_function(*self.c_args):
            raise SolverError(f"compiled kernel {self.name} returned an error")

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        """Copy ``args`` into the input buffers, run, return the output buffers (not copies)."""
        if len(args) != self.n_in:
            raise TypeError(f"{self.name} takes {self.n_in} inputs, got {len(args)}")
        for buf, a in zip(self.inputs, args, strict=True):
            buf[...] = a
        self.call()
        return self.outputs


def _buffer(shape: Shape) -> np.ndarray:
    """Dense float64 buffer: a vector for n×1, else (n, m) column-major as CasADi stores it."""
    n, m = shape
    if m == 1:
        return np.zeros(n)
    return np.zeros((n, m), order="F")


def _release(release, decref, mem: int) -> None:
    release(ctypes.c_int(mem))
    decref()
