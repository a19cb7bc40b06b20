"""numba, where it is installed (the ``fast`` extra): the one place the bench's loops are compiled."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

__all__: list[str] = []  # helpers of ttlqg.optics.photons and ttlqg.optics.simulated


@cache
def jit() -> Callable[[Any], Any] | None:
    """A decorator compiling a function with numba (no Python objects, no GIL), or None without numba.

    Each function compiles on its first call and is cached on disk (``__pycache__``, or the
    user's cache directory); where no cache directory is writable it compiles in memory,
    once per process.
    """
    try:
        import numba
    except ImportError:
        return None

    def compile_function(function: Any) -> Any:
        try:
            return numba.njit(cache=True, nogil=True)(function)
        except RuntimeError:  # no writable cache anywhere
            return numba.njit(nogil=True)(function)

    return compile_function


@cache
def power_kernel() -> Callable[..., Any] | None:
    """``power(field, scale, out)``: ``out = scale |field|^2`` in one pass (complex64 in, float32 out), or None.

    The same float32 operations, in the same order, as numpy's ``re^2 + im^2`` then the
    product, so the same image; one pass over the frame instead of three.
    """
    compile_function = jit()
    if compile_function is None:
        return None

    @compile_function
    def power(field, scale, out):  # pragma: no cover - compiled
        values = field.reshape(-1)
        result = out.reshape(-1)
        for i in range(values.size):
            v = values[i]
            result[i] = (v.real * v.real + v.imag * v.imag) * scale

    return power


def _product(terms, basis, out):  # pragma: no cover - compiled
    # Term by term over all pixels (the inner loop vectorises across pixels; each pixel's
    # sum runs in the terms' order, float32 as numpy's product).
    n_terms, n_pixels = basis.shape
    first = terms[0]
    for p in range(n_pixels):
        out[p] = first * basis[0, p]
    for t in range(1, n_terms):
        weight = terms[t]
        for p in range(n_pixels):
            out[p] += weight * basis[t, p]
    for p in range(n_pixels):
        out[p] = max(out[p], np.float32(0.0))


@cache
def product_kernel() -> Callable[..., Any] | None:
    """``product(terms, basis, out)``: ``out = max(terms @ basis, 0)`` in float32, or None without numba.

    The quadratic image's product (:mod:`ttlqg.optics.quadratic`), summed in the terms'
    order so that the compiled frame (:mod:`ttlqg.optics.frame_kernel`) and the numpy path
    give the same image: both call this where numba is installed.
    """
    compile_function = jit()
    return None if compile_function is None else compile_function(_product)
