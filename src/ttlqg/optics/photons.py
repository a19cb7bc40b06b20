r"""Shot noise for the simulated detector: exact Poisson counts, most of the randomness drawn ahead.

A pixel with mean count :math:`\lambda` (photo-electrons per frame) reads a Poisson count.
Three exact identities turn each draw into table look-ups and comparisons on numbers drawn
before the image is known (while a real-time bench waits for its next exposure):

1. **The first photon.** The count is the number of points of a unit-rate Poisson process in
   :math:`[0, \lambda]`. Its first point :math:`E_1 \sim \mathrm{Exp}(1)` does not depend on
   the image: the pixel is dark when :math:`E_1 \ge \lambda`, and otherwise reads
   :math:`1 + \mathrm{Poisson}(\mu)` with :math:`\mu = \lambda - E_1` (the process starts
   afresh at each point). A coronagraphic image is mostly dark, so most pixels cost one
   comparison.
2. **Superposition.** With :math:`\mu = g h + \delta`, :math:`g = \lfloor \mu / h \rfloor`,
   :math:`\mathrm{Poisson}(\mu) = \mathrm{Poisson}(g h) + \mathrm{Poisson}(\delta)`,
   independent. The first is drawn by inversion, :math:`A = \min\{k : F_{gh}(k) \ge U\}`
   with :math:`U` uniform, from the cumulative distributions :math:`F_{gh}` tabulated once
   on the grid of means :math:`g h` (:class:`PoissonTable`; a guide table indexed by
   :math:`\lfloor M U \rfloor` starts each search within a step or two of its answer).
3. **The small remainder** :math:`\delta < h` is zero unless a second arrival
   :math:`E_2 < \delta` (probability below :math:`h`), and is then
   :math:`1 + \mathrm{Poisson}(\delta - E_2)`, drawn by numpy.

Means :math:`\mu` beyond the table (:data:`TABLE_LIMIT`) are drawn by numpy's Poisson: a
few per cent of the pixels of a bright frame. :math:`E_1` is drawn for every pixel;
:math:`U` and :math:`E_2` only for the pixels that see a photon, from pools sized for the
bench's flat image and topped up in the frame when a frame lights more pixels.

Two implementations of the same sums: numpy's vectorised one, always there, and a compiled
loop over the pixels (numba, the ``fast`` extra: ``pip install 'ttlqg[fast]'``), where a
pixel's look-ups cost a few nanoseconds instead of a pass of numpy per step
(``benchmarks/bench_fast.py`` times both). They read the same numbers drawn ahead and call numpy's generator in the
same order, so they give the same counts (tested draw by draw); :attr:`ShotNoise.sampler`
says which one runs.

Exact up to rounding: of the tabulated distributions (float64, ``scipy.stats.poisson``), of
the uniforms (float64) and of the arrivals (float32, as the image): no approximation in the
distribution of the counts
(``tests/test_optics.py``: the counts against ``scipy.stats.poisson.ppf`` draw by draw, and
their moments for means from 1e-3 to 1e5).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import scipy.stats
from numpy.typing import NDArray

from .. import _validation as check
from ..errors import ParameterError

__all__ = ["PoissonTable", "ShotNoise", "poisson_table", "compiled_available", "TABLE_LIMIT", "TABLE_STEP"]

TABLE_LIMIT = 30.0
"""Remainder means :math:`\\mu` from here up are drawn by numpy (its PTRS rejection sampler)."""
TABLE_STEP = 1.0 / 16.0
"""Spacing :math:`h` of the tabulated means: the remainder :math:`\\delta < h` needs a draw with probability < h."""
GUIDE_LEVELS = 128
"""Guide-table entries per tabulated mean (:math:`M`)."""
_SEARCH_STEPS = 2
"""Forward steps from the guide before the last few searches bisect instead."""


class PoissonTable:
    """Cumulative Poisson distributions on a grid of means, with guide tables for inversion.

    Parameters
    ----------
    limit : float
        Largest tabulated mean (exclusive): means ``g * step`` for ``g * step < limit``.
    step : float
        Grid spacing of the means.
    levels : int
        Guide-table entries per mean.

    Attributes
    ----------
    cdf : ndarray, shape (n_means * support,)
        Row ``g``: :math:`P(X \\le k)` for :math:`X \\sim \\mathrm{Poisson}(g h)`, ``k = 0 ..
        support - 1``, the last entry set to exactly 1 (the tail beyond it is below 1e-30).
    guide : ndarray, shape (n_means * levels,)
        Row ``g``, entry ``j``: the smallest ``k`` with ``cdf[g, k] >= j / levels``.
    """

    def __init__(self, limit: float = TABLE_LIMIT, step: float = TABLE_STEP, levels: int = GUIDE_LEVELS):
        self.limit = check.positive(limit, "limit")
        self.step = check.positive(step, "step")
        self.levels = check.count(levels, "levels", minimum=1)
        n_means = int(np.ceil(self.limit / self.step))
        self.support = int(np.ceil(self.limit + 12.0 * np.sqrt(self.limit) + 20.0))
        means = np.arange(n_means) * self.step
        cdf = scipy.stats.poisson.cdf(np.arange(self.support)[None, :], means[:, None])
        cdf = np.maximum.accumulate(cdf, axis=1)  # nondecreasing to the last bit, so every search agrees
        cdf[:, -1] = 1.0
        fractions = np.arange(self.levels) / self.levels
        guide = np.array([np.searchsorted(row, fractions, side="left") for row in cdf])
        self.cdf = np.ascontiguousarray(cdf).reshape(-1)
        # As small as the support allows: the look-ups should stay in cache.
        self.guide = guide.astype(np.uint8 if self.support <= 256 else np.int32).reshape(-1)

    def invert(self, row: NDArray, uniform: NDArray) -> NDArray:
        """The smallest ``k`` with ``cdf[row, k] >= uniform``, element by element.

        Parameters
        ----------
        row : ndarray of int
            Index ``g`` of each draw's mean, ``0 <= g < n_means``.
        uniform : ndarray of float64
            Uniforms in [0, 1).

        Returns
        -------
        ndarray of int64
            Poisson(``g * step``) draws.
        """
        start = row * self.support
        k = self.guide[row * self.levels + (uniform * self.levels).astype(np.int64)].astype(np.int64)
        behind = np.flatnonzero(self.cdf[start + k] < uniform)
        for _ in range(_SEARCH_STEPS):  # most draws are within a step or two of the guide
            if not behind.size:
                return k
            k[behind] += 1
            behind = behind[self.cdf[start[behind] + k[behind]] < uniform[behind]]
        if behind.size:  # the far tail of a few: bisect between k and the last entry (which is 1)
            low, high = k[behind], np.full(behind.size, self.support - 1)
            base, target = start[behind], uniform[behind]
            while np.any(low < high):
                middle = (low + high) // 2
                short = self.cdf[base + middle] < target
                low = np.where(short, middle + 1, low)
                high = np.where(short, high, middle)
            k[behind] = low
        return k


@cache
def poisson_table(limit: float = TABLE_LIMIT, step: float = TABLE_STEP, levels: int = GUIDE_LEVELS) -> PoissonTable:
    """The process's shared :class:`PoissonTable` (built once: about 10 ms and 0.7 MB)."""
    return PoissonTable(limit, step, levels)


@cache
def _compiled_kernel() -> Any:
    """The numba loop of :meth:`ShotNoise.sample`, or None without numba (compiled on first call, cached on disk)."""
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=True, nogil=True)
    def lit_count(mean, first):  # pragma: no cover - compiled
        lit = 0
        for i in range(mean.size):
            lit += first[i] < mean[i]
        return lit

    @numba.njit(cache=True, nogil=True)
    def invert(mean, first, uniform, second, cdf, guide, support, levels, scale, step, limit,
               counts, bright, bright_mean, extra, extra_mean):  # fmt: skip  # pragma: no cover - compiled
        # The numpy implementation's sums, pixel by pixel, in its order (ShotNoise._sample_numpy).
        n_bright = 0
        n_extra = 0
        j = 0  # the lit pixel's index into the pools
        for i in range(mean.size):
            if not first[i] < mean[i]:
                counts[i] = 0.0
                continue
            remainder = mean[i] - first[i]  # float32, as numpy's
            if remainder >= limit:
                bright[n_bright] = i
                bright_mean[n_bright] = remainder
                n_bright += 1
                j += 1
                continue
            u = uniform[j]
            row = int(remainder * scale)
            start = row * support
            k = guide[row * levels + int(u * levels)]
            while cdf[start + k] < u:
                k += 1
            small = np.float64(remainder) - row * np.float64(step)
            if second[j] < small:
                extra[n_extra] = i
                extra_mean[n_extra] = small - np.float64(second[j])
                n_extra += 1
            counts[i] = 1 + k
            j += 1
        return n_bright, n_extra

    return lit_count, invert


def compiled_available() -> bool:
    """Whether the compiled sampler (numba) can run here."""
    return _compiled_kernel() is not None


class ShotNoise:
    """Poisson counts for one detector, drawn in two parts (module docstring).

    Parameters
    ----------
    n_pixels : int
        Pixels per frame.
    rng : numpy.random.Generator
        The bench's generator; :meth:`prepare` and :meth:`sample` draw from it in a fixed
        order, so a seed gives the same counts whether or not :meth:`prepare` ran ahead.
    expected_lit : float
        Pixels expected to see a photon in a frame (the pools' size, with a margin).
    compiled : bool, optional
        Use the compiled loop (numba). Default: when numba is installed. True without
        numba is an error.
    """

    def __init__(self, n_pixels: int, rng: np.random.Generator, expected_lit: float, *, compiled: bool | None = None):
        self.n_pixels = check.count(n_pixels, "n_pixels", minimum=1)
        self.rng = rng
        self.table = poisson_table()
        kernel = _compiled_kernel() if compiled is None or compiled else None
        if compiled and kernel is None:
            raise ParameterError("compiled=True needs numba (pip install 'ttlqg[fast]'), which is not installed")
        self._kernel = kernel
        if kernel is not None:  # the loop's output buffers: at most one entry per pixel
            self._bright = np.empty(n_pixels, dtype=np.int64)
            self._bright_mean = np.empty(n_pixels, dtype=np.float64)
            self._extra = np.empty(n_pixels, dtype=np.int64)
            self._extra_mean = np.empty(n_pixels, dtype=np.float64)
        pool = int(min(n_pixels, np.ceil(1.25 * float(expected_lit) + 64)))
        self._first = np.empty(n_pixels, dtype=np.float32)
        self._uniform = np.empty(pool, dtype=np.float64)
        self._second = np.empty(pool, dtype=np.float32)
        self.ready = False

    @classmethod
    def for_image(cls, expected: NDArray, rng: np.random.Generator, *, compiled: bool | None = None) -> ShotNoise:
        """A sampler sized for images like ``expected`` (mean counts per pixel)."""
        counts = np.asarray(expected, dtype=np.float64).reshape(-1)
        return cls(counts.size, rng, float(np.sum(-np.expm1(-counts))), compiled=compiled)

    @property
    def sampler(self) -> str:
        """Which implementation runs: ``"compiled"`` (numba) or ``"numpy"``."""
        return "numpy" if self._kernel is None else "compiled"

    def prepare(self) -> None:
        """Draw the image-independent part of the next frame: E_1 per pixel, the pools of U and E_2."""
        if self.ready:
            return
        self.rng.standard_exponential(dtype=np.float32, out=self._first)
        self.rng.random(out=self._uniform)
        self.rng.standard_exponential(dtype=np.float32, out=self._second)
        self.ready = True

    def sample(self, expected: NDArray, out: NDArray) -> NDArray:
        """Poisson counts for mean counts ``expected`` into ``out`` (module docstring).

        Parameters
        ----------
        expected : ndarray, float32, n_pixels elements
            Mean count per pixel (photo-electrons), finite and >= 0.
        out : ndarray, float32, n_pixels elements
            Written with the counts (contiguous, C order).

        Returns
        -------
        ndarray
            ``out``.
        """
        self.prepare()
        self.ready = False
        mean, counts = expected.reshape(-1), out.reshape(-1)
        if self._kernel is None:
            self._sample_numpy(mean, counts)
        else:
            self._sample_compiled(mean, counts)
        return out

    def _sample_numpy(self, mean: NDArray, counts: NDArray) -> None:
        table, rng, first = self.table, self.rng, self._first
        lit = np.flatnonzero(first < mean)
        counts.fill(0.0)
        if not lit.size:
            return
        remainder = mean[lit] - first[lit]  # the count is 1 + Poisson(remainder)
        uniform, second = self._pools(lit.size)
        bright = np.flatnonzero(remainder >= table.limit)
        if bright.size:  # beyond the table: numpy's sampler
            drawn = rng.poisson(remainder[bright]).astype(np.float32)
            remainder[bright] = 0.0
        row = (remainder * np.float32(1.0 / table.step)).astype(np.int64)
        draws = table.invert(row, uniform)
        small = remainder - row * np.float64(table.step)
        extra = np.flatnonzero(second < small)  # a photon in the small remainder too
        if extra.size:
            draws[extra] += 1 + rng.poisson(small[extra] - second[extra])
        values = (draws + 1).astype(np.float32)
        if bright.size:
            values[bright] = 1.0 + drawn
        counts[lit] = values

    def _sample_compiled(self, mean: NDArray, counts: NDArray) -> None:
        table, rng = self.table, self.rng
        lit_count, invert = self._kernel
        uniform, second = self._pools(lit_count(mean, self._first))
        n_bright, n_extra = invert(mean, self._first, uniform, second, table.cdf, table.guide, table.support,
                                   table.levels, np.float32(1.0 / table.step), table.step, np.float32(table.limit),
                                   counts, self._bright, self._bright_mean, self._extra, self._extra_mean)  # fmt: skip
        if n_bright:  # numpy's draws in the numpy implementation's order: the bright pixels, then the extras
            counts[self._bright[:n_bright]] = 1.0 + rng.poisson(self._bright_mean[:n_bright]).astype(np.float32)
        if n_extra:
            counts[self._extra[:n_extra]] += 1 + rng.poisson(self._extra_mean[:n_extra])

    def _pools(self, needed: int) -> tuple[NDArray, NDArray]:
        """``needed`` uniforms and second arrivals: the pools drawn ahead, topped up now if short."""
        have = self._uniform.size
        if needed <= have:
            return self._uniform[:needed], self._second[:needed]
        more = needed - have
        uniform = np.concatenate([self._uniform, self.rng.random(more)])
        second = np.concatenate([self._second, self.rng.standard_exponential(more, dtype=np.float32)])
        return uniform, second
