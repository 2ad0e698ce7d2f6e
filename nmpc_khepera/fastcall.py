"""Calling a :class:`casadi.Function` from a control loop without per-call conversions.

A plain call converts every argument to a CasADi matrix and every result
back (tens of µs per call). :class:`FastFunction` binds numpy arrays to the
function's own buffers once (``casadi.Function.buffer``); a call copies the
arguments in, runs the function and returns the result arrays: well under a
microsecond of overhead.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class FastFunction:
    """A CasADi function with numpy buffers bound to its inputs and outputs.

    Parameters
    ----------
    function : casadi.Function
        Every input and output must be dense.

    Notes
    -----
    The returned arrays are the function's output buffers: they change on the
    next call, so copy what must be kept.
    """

    def __init__(self, function: ca.Function) -> None:
        for i in range(function.n_in()):
            if not function.sparsity_in(i).is_dense():
                raise ValueError(f"{function.name()}: input {function.name_in(i)} must be dense")
        for i in range(function.n_out()):
            if not function.sparsity_out(i).is_dense():
                raise ValueError(f"{function.name()}: output {function.name_out(i)} must be dense")
        self.function = function
        self._buffer, self._trigger = function.buffer()
        self._inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self._outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        # CasADi's stubs ask for a size argument and a Buffer type; its Python wrapper takes the memoryview alone.
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))  # type: ignore[call-arg, arg-type]
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))  # type: ignore[call-arg, arg-type]

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate with ``args`` (scalars or arrays, flattened column-major like CasADi)."""
        if len(args) != len(self._inputs):
            raise TypeError(f"{self.function.name()} takes {len(self._inputs)} arguments, got {len(args)}")
        for target, value in zip(self._inputs, args):
            # Vectors and scalars copy as they are; only matrices need CasADi's column-major flattening.
            if isinstance(value, (float, int)) or (isinstance(value, np.ndarray) and value.ndim <= 1):
                target[:] = value
            else:
                target[:] = np.ravel(value, order="F")
        self._trigger()
        return self._outputs

    def stats(self) -> dict:
        """The statistics of the last call: for a function wrapping an ``nlpsol``, the inner solver's.

        Inside another function a solver runs on a memory of that function's, so its own
        ``stats()`` stays empty; the buffer's are those of the call.
        """
        return self._buffer.stats()
