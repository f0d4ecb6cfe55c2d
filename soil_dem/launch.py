"""Kernel launches with fixed arguments at a few microseconds each.

Taichi 1.7.4 processes every argument of every kernel call in Python: about 5 us per ndarray
argument on the machines this was measured on, so a kernel over 30 arrays costs ~0.15 ms to
launch whatever it computes.  :class:`BoundKernel` binds a kernel to its arrays once; each
call then only passes the ndarray handles and the scalars to the kernel's C++ launch context
(~1 us per array).  It uses taichi's internal API (``Kernel.compiled_kernels``,
``make_launch_context``, ``Program.launch_kernel``), pinned by the ``taichi==1.7.4``
requirement; where that API does not work as expected the first call says so in
:attr:`BoundKernel.fast_path_error` and every call takes the ordinary path.
``SOIL_DEM_PLAIN_LAUNCH=1`` forces the ordinary path (for comparisons).
"""
from __future__ import annotations

import os


class BoundKernel:
    """``kernel`` with its leading ``arrays`` fixed; call it with the trailing int scalars.
    ``templates``: the values of the kernel's last parameters, compile-time (``ti.template()``)
    switches after the scalars, fixed too."""

    def __init__(self, kernel, arrays: list, templates: tuple = ()):
        self.kernel = kernel
        self.arrays = list(arrays)
        self.templates = tuple(templates)
        self._fast = None
        self._scalar_count = None
        self.fast_path_error: str | None = None
        if os.environ.get("SOIL_DEM_PLAIN_LAUNCH", "") not in ("", "0"):
            self.fast_path_error = "disabled by SOIL_DEM_PLAIN_LAUNCH"

    def __call__(self, *scalars: int) -> None:
        if self._fast is not None and len(scalars) == self._scalar_count:
            self._fast(scalars)
            return
        self.kernel(*self.arrays, *scalars, *self.templates)  # compiles on the first call
        if self._fast is None and self.fast_path_error is None:
            try:
                self._fast = self._bind(scalars)
                self._scalar_count = len(scalars)
            except Exception as exc:  # noqa: BLE001 - any change of taichi's internals
                self.fast_path_error = f"{type(exc).__name__}: {exc}"

    def _bind(self, scalars):
        import taichi as ti
        from taichi.lang import impl

        primal = self.kernel._primal
        key = primal.ensure_compiled(*self.arrays, *scalars, *self.templates)
        t_kernel = primal.compiled_kernels[key]
        prog = impl.get_runtime().prog
        compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        context = t_kernel.make_launch_context()
        handles = []
        for index, array in enumerate(self.arrays):
            if not isinstance(array, ti.Ndarray) or array.grad is not None:
                raise TypeError(f"argument {index} is not a plain taichi ndarray")
            handles.append(((index,), array.arr))
        first_scalar = len(self.arrays)
        set_ndarray, set_int, launch = context.set_arg_ndarray, context.set_arg_int, prog.launch_kernel

        def fast(values):
            # the context gives its arrays up at each launch: set them every time
            for index, handle in handles:
                set_ndarray(index, handle)
            for k, value in enumerate(values):
                set_int((first_scalar + k,), int(value))
            launch(compiled, context)

        return fast
