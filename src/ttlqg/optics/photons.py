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
   Brighter pixels split once more, :math:`\mu = q H + \mu'`: a coarse table on the means
   :math:`q H` draws the first part with a uniform of its own, the fine table the rest.
3. **The small remainder** :math:`\delta < h` is zero unless a second arrival
   :math:`E_2 < \delta` (probability below :math:`h`), and is then
   :math:`1 + \mathrm{Poisson}(\delta - E_2)`, drawn by numpy.

Means :math:`\mu` beyond both tables (:data:`COARSE_LIMIT`) are drawn by numpy's Poisson:
the core of a bright image. :math:`E_1` is drawn for every pixel; the uniforms and
:math:`E_2` only for the pixels that see a photon, from pools sized for the bench's flat
image and topped up in the frame when a frame lights more pixels.

Two implementations of the same sums: numpy's vectorised one, always there, and a compiled
loop over the pixels (numba, the ``fast`` extra: ``pip install 'ttlqg[fast]'``), where a
pixel's look-ups cost a few nanoseconds instead of a pass of numpy per step
(``benchmarks/bench_fast.py`` times both). They read the same numbers drawn ahead and call numpy's generator in the
same order, so they give the same counts (tested draw by draw); :attr:`ShotNoise.sampler`
says which one runs.

The arrivals :math:`E_1, E_2` are exponentials by inversion, :math:`-\log(1 - U)` of a
float32 uniform (:func:`standard_exponential`: two thirds of numpy's own float32 exponential's
cost here), so their probabilities are those of the uniform, multiples of :math:`2^{-24}`,
and none lies beyond :math:`24 \ln 2 = 16.6` (:math:`P < 6 \times 10^{-8}`).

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
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..errors import ParameterError
from ._compiled import jit as compiled_jit

__all__ = ["PoissonTable", "ShotNoise", "poisson_tables", "compiled_available", "standard_exponential",
           "TABLE_LIMIT", "TABLE_STEP", "COARSE_STEP", "COARSE_LIMIT"]  # fmt: skip

TABLE_LIMIT = 30.0
"""Remainder means :math:`\\mu` below this are drawn from the fine table alone."""
TABLE_STEP = 1.0 / 16.0
"""Spacing :math:`h` of the fine table's means: the remainder :math:`\\delta < h` needs a draw with probability < h."""
GUIDE_LEVELS = 128
"""Guide-table entries per mean of the fine table (:math:`M`)."""
COARSE_STEP = 16.0
"""Spacing :math:`H` of the coarse table's means :math:`H, 2H, \\dots`."""
COARSE_ROWS = 32
"""Means in the coarse table: remainders up to :data:`COARSE_LIMIT` use it."""
COARSE_LIMIT = COARSE_STEP * (COARSE_ROWS + 1)
"""Remainder means :math:`\\mu` from here up are drawn by numpy (its PTRS rejection sampler)."""
COARSE_LEVELS = 256
"""Guide-table entries per mean of the coarse table."""
_SEARCH_STEPS = 2
"""Forward steps from the guide before the last few searches bisect instead."""


def standard_exponential(rng: np.random.Generator, out: NDArray) -> NDArray:
    """Fill ``out`` (float32) with Exp(1) draws by inversion: :math:`-\\log(1 - U)`, ``U`` a float32 uniform.

    ``1 - U`` lies in :math:`(0, 1]`, so every draw is finite, at most :math:`24 \\ln 2`. A
    uniform and three vectorised passes cost less than numpy's float32 ziggurat (0.26
    against 0.39 ms for 102 400 draws, measured on a 2-core Xeon VM).

    Parameters
    ----------
    rng : numpy.random.Generator
        The generator (one float32 uniform per draw).
    out : ndarray, float32
        Written in place.

    Returns
    -------
    ndarray
        ``out``.
    """
    rng.random(dtype=np.float32, out=out)
    np.subtract(np.float32(1.0), out, out=out)
    np.log(out, out=out)
    return np.negative(out, out=out)


class PoissonTable:
    """Cumulative Poisson distributions for a list of means, with guide tables for inversion.

    Each row holds the distribution over a window of counts ``offset + 0 .. support - 1``
    that leaves out less than 1e-20 of its probability on either side.

    Parameters
    ----------
    means : array_like
        The tabulated means (>= 0).
    levels : int
        Guide-table entries per mean.

    Attributes
    ----------
    offset : ndarray of int64, shape (n_means,)
        First count of each row's window.
    cdf : ndarray, shape (n_means * support,)
        Row ``g``: :math:`P(X \\le \\mathrm{offset}_g + i)` for :math:`X \\sim
        \\mathrm{Poisson}(\\mathrm{means}_g)`, the last entry set to exactly 1.
    guide : ndarray, shape (n_means * levels,)
        Row ``g``, entry ``j``: the smallest ``i`` with ``cdf[g, i] >= j / levels``.
    """

    def __init__(self, means: ArrayLike, levels: int):
        self.means = check.as_finite(means, "means").reshape(-1)
        if np.any(self.means < 0):
            raise ParameterError("means must be >= 0")
        self.levels = check.count(levels, "levels", minimum=1)
        spread = 10.0 * np.sqrt(self.means)  # beyond 10 sigma (and the margins) less than 1e-20 remains
        self.offset = np.maximum(np.floor(self.means - spread - 10.0), 0).astype(np.int64)
        last = np.ceil(self.means + spread + 20.0).astype(np.int64)
        self.support = int(np.max(last - self.offset) + 1)
        counts = self.offset[:, None] + np.arange(self.support)[None, :]
        cdf = scipy.stats.poisson.cdf(counts, self.means[:, None])
        cdf = np.maximum.accumulate(cdf, axis=1)  # nondecreasing to the last bit, so every search agrees
        cdf[:, -1] = 1.0
        fractions = np.arange(self.levels) / self.levels
        guide = np.array([np.searchsorted(row, fractions, side="left") for row in cdf])
        self.cdf = np.ascontiguousarray(cdf).reshape(-1)
        # As small as the support allows: the look-ups should stay in cache.
        self.guide = guide.astype(np.uint8 if self.support <= 256 else np.uint16).reshape(-1)

    def invert(self, row: NDArray, uniform: NDArray) -> NDArray:
        """Draws by inversion: ``offset[row] + i`` with the smallest ``i`` where ``cdf[row, i] >= uniform``.

        Parameters
        ----------
        row : ndarray of int
            Index ``g`` of each draw's mean.
        uniform : ndarray of float64
            Uniforms in [0, 1).

        Returns
        -------
        ndarray of int64
            Poisson(``means[g]``) draws.
        """
        start = row * self.support
        k = self.guide[row * self.levels + (uniform * self.levels).astype(np.int64)].astype(np.int64)
        behind = np.flatnonzero(self.cdf[start + k] < uniform)
        for _ in range(_SEARCH_STEPS):  # most draws are within a step or two of the guide
            if not behind.size:
                break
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
        return self.offset[row] + k


@cache
def poisson_tables() -> tuple[PoissonTable, PoissonTable]:
    """The process's shared tables, built once (about 20 ms, 0.6 MB): the fine one and the coarse one.

    Fine: means ``g h`` for ``g h <`` :data:`TABLE_LIMIT`. Coarse: means ``q H`` for ``q = 1
    ..`` :data:`COARSE_ROWS`.
    """
    fine = PoissonTable(np.arange(int(np.ceil(TABLE_LIMIT / TABLE_STEP))) * TABLE_STEP, GUIDE_LEVELS)
    coarse = PoissonTable(COARSE_STEP * np.arange(1, COARSE_ROWS + 1), COARSE_LEVELS)
    return fine, coarse


# The loops of the compiled sampler, at module level: numba caches a function on disk by its
# module and name, and a function defined inside another (a closure, as these were) is new in
# every process, so its cache never hit: each bench process compiled them again (0.5 s before
# its first frame) and left one more cache file (270 of them, 24 MB).
_compiled_search: Any = None
"""``_search`` compiled, once numba is known to be there (:func:`_compiled_kernel`); ``_invert`` calls it."""


def _lit_count(mean, first, limit, coarse_limit):  # pragma: no cover - compiled
    """How many pixels see a photon, and how many of them need the coarse table."""
    lit = 0
    coarse = 0
    for i in range(mean.size):
        if first[i] < mean[i]:
            lit += 1
            remainder = mean[i] - first[i]
            coarse += (remainder >= limit) and (remainder < coarse_limit)
    return lit, coarse


def _search(cdf, guide, support, levels, row, u):  # pragma: no cover - compiled
    """The count whose cumulative probability in table ``row`` first reaches ``u`` (from its guide)."""
    start = row * support
    k = np.int64(guide[row * levels + int(u * levels)])
    while cdf[start + k] < u:
        k += 1
    return k


def _invert(mean, first, uniform, second, coarse_uniform, fine, coarse, limits,
           counts, bright, bright_mean, extra, extra_mean, lit):  # fmt: skip  # pragma: no cover - compiled
    # The numpy implementation's sums, pixel by pixel, in its order (ShotNoise._sample_numpy),
    # with the pools as they are: at the first lit pixel a pool cannot serve it stops and
    # returns that pixel's index (mean.size when it went through), so the caller tops the
    # pools up and starts again. The pools are then read in the same order from the start.
    fine_cdf, fine_guide, fine_support, fine_levels = fine
    coarse_cdf, coarse_guide, coarse_support, coarse_levels, coarse_offset = coarse
    limit, coarse_limit, scale, coarse_scale, step, coarse_step = limits
    n_bright = 0
    n_extra = 0
    j = 0  # the lit pixel's index into the pools
    c = 0  # the coarse pixel's index into its pool
    # The lit pixels first, without a branch: which pixels see a photon is random, and a
    # mispredicted branch per lit pixel cost a third of the loop.
    n_lit = 0
    for i in range(mean.size):
        counts[i] = 0.0
        lit[n_lit] = i
        n_lit += first[i] < mean[i]
    for index in range(n_lit):
        i = lit[index]
        if j >= uniform.size:
            return n_bright, n_extra, i
        remainder = mean[i] - first[i]  # float32, as numpy's
        if remainder >= coarse_limit:
            bright[n_bright] = i
            bright_mean[n_bright] = remainder
            n_bright += 1
            j += 1
            continue
        base = 1
        if remainder >= limit:
            if c >= coarse_uniform.size:
                return n_bright, n_extra, i
            q = int(remainder * coarse_scale)
            base += coarse_offset[q - 1] + _compiled_search(coarse_cdf, coarse_guide, coarse_support, coarse_levels,
                                                  q - 1, coarse_uniform[c])  # fmt: skip
            c += 1
            remainder = remainder - np.float32(q * coarse_step)
        row = int(remainder * scale)
        k = _compiled_search(fine_cdf, fine_guide, fine_support, fine_levels, row, uniform[j])
        small = np.float64(remainder) - row * np.float64(step)
        if second[j] < small:
            extra[n_extra] = i
            extra_mean[n_extra] = small - np.float64(second[j])
            n_extra += 1
        counts[i] = base + k
        j += 1
    return n_bright, n_extra, mean.size


@cache
def _compiled_kernel() -> Any:
    """The numba loops of :meth:`ShotNoise.sample`, or None without numba (:func:`ttlqg.optics._compiled.jit`)."""
    global _compiled_search
    jit = compiled_jit()
    if jit is None:
        return None
    _compiled_search = jit(_search)  # resolved by _invert when it compiles (a global, as numba needs)
    return jit(_lit_count), jit(_invert)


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
    expected_coarse : float, optional
        Of them, pixels expected to need the coarse table (its pool's size, with a margin).
    compiled : bool, optional
        Use the compiled loop (numba). Default: when numba is installed. True without
        numba is an error.
    """

    def __init__(self, n_pixels: int, rng: np.random.Generator, expected_lit: float, expected_coarse: float = 0.0,
                 *, compiled: bool | None = None):  # fmt: skip
        self.n_pixels = check.count(n_pixels, "n_pixels", minimum=1)
        self.rng = rng
        self.fine, self.coarse = poisson_tables()
        kernel = _compiled_kernel() if compiled is None or compiled else None
        if compiled and kernel is None:
            raise ParameterError("compiled=True needs numba (pip install 'ttlqg[fast]'), which is not installed")
        self._kernel = kernel
        if kernel is not None:  # the loop's arguments, and its output buffers (at most one entry per pixel)
            fine, coarse = self.fine, self.coarse
            self._tables = (
                (fine.cdf, fine.guide, fine.support, fine.levels),
                (coarse.cdf, coarse.guide, coarse.support, coarse.levels, coarse.offset),
                (np.float32(TABLE_LIMIT), np.float32(COARSE_LIMIT), np.float32(1.0 / TABLE_STEP),
                 np.float32(1.0 / COARSE_STEP), TABLE_STEP, COARSE_STEP),
            )  # fmt: skip
            self._bright = np.empty(n_pixels, dtype=np.int64)
            self._bright_mean = np.empty(n_pixels, dtype=np.float64)
            self._extra = np.empty(n_pixels, dtype=np.int64)
            self._extra_mean = np.empty(n_pixels, dtype=np.float64)
            self._lit = np.empty(n_pixels, dtype=np.int32 if n_pixels < 2**31 else np.int64)

        def pool(expected: float) -> int:
            return int(min(n_pixels, np.ceil(1.25 * float(expected) + 64)))

        self._first = np.empty(n_pixels, dtype=np.float32)
        self._uniform = np.empty(pool(expected_lit), dtype=np.float64)
        self._second = np.empty(pool(expected_lit), dtype=np.float32)
        self._coarse_uniform = np.empty(pool(expected_coarse), dtype=np.float64)
        self.ready = False

    @classmethod
    def for_image(cls, expected: NDArray, rng: np.random.Generator, *, compiled: bool | None = None) -> ShotNoise:
        """A sampler sized for images like ``expected`` (mean counts per pixel)."""
        counts = np.asarray(expected, dtype=np.float64).reshape(-1)
        lit = float(np.sum(-np.expm1(-counts)))
        # The coarse table sees the remainder lambda - E_1: a pixel a little above its limit often lands in it.
        coarse = float(np.count_nonzero((counts >= TABLE_LIMIT) & (counts < COARSE_LIMIT + 1)))
        return cls(counts.size, rng, lit, coarse, compiled=compiled)

    @property
    def sampler(self) -> str:
        """Which implementation runs: ``"compiled"`` (numba) or ``"numpy"``."""
        return "numpy" if self._kernel is None else "compiled"

    def prepare(self) -> None:
        """Draw the image-independent part of the next frame: E_1 per pixel, the pools of uniforms and E_2."""
        if self.ready:
            return
        standard_exponential(self.rng, self._first)
        self.rng.random(out=self._uniform)
        standard_exponential(self.rng, self._second)
        self.rng.random(out=self._coarse_uniform)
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
        fine, coarse, rng, first = self.fine, self.coarse, self.rng, self._first
        lit = np.flatnonzero(first < mean)
        counts.fill(0.0)
        if not lit.size:
            return
        remainder = mean[lit] - first[lit]  # the count is 1 + Poisson(remainder)
        uniform, second = self._pools(lit.size)
        draws = np.ones(lit.size, dtype=np.int64)
        middle = np.flatnonzero((remainder >= TABLE_LIMIT) & (remainder < COARSE_LIMIT))
        if middle.size:  # Poisson(q H) from the coarse table, the rest from the fine one
            q = (remainder[middle] * np.float32(1.0 / COARSE_STEP)).astype(np.int64)
            draws[middle] += coarse.invert(q - 1, self._coarse_pool(middle.size))
            remainder[middle] -= (q * COARSE_STEP).astype(np.float32)
        bright = np.flatnonzero(remainder >= COARSE_LIMIT)
        if bright.size:  # beyond the tables: numpy's sampler
            drawn = rng.poisson(remainder[bright]).astype(np.float32)
            remainder[bright] = 0.0
        row = (remainder * np.float32(1.0 / TABLE_STEP)).astype(np.int64)
        draws += fine.invert(row, uniform)
        small = remainder - row * np.float64(TABLE_STEP)
        extra = np.flatnonzero(second < small)  # a photon in the small remainder too
        if extra.size:
            draws[extra] += 1 + rng.poisson(small[extra] - second[extra])
        values = draws.astype(np.float32)
        if bright.size:
            values[bright] = 1.0 + drawn
        counts[lit] = values

    def _sample_compiled(self, mean: NDArray, counts: NDArray) -> None:
        rng = self.rng
        lit_count, invert = self._kernel
        buffers = (counts, self._bright, self._bright_mean, self._extra, self._extra_mean, self._lit)
        # One pass with the pools drawn ahead; a frame that lights more pixels than they
        # hold is counted, the pools are topped up as the numpy sums top them up, and the
        # pass runs again (the same numbers in the same order: the same counts).
        pools = (self._uniform, self._second, self._coarse_uniform)
        n_bright, n_extra, stopped = invert(mean, self._first, *pools, *self._tables, *buffers)
        if stopped < mean.size:
            n_lit, n_coarse = lit_count(mean, self._first, np.float32(TABLE_LIMIT), np.float32(COARSE_LIMIT))
            pools = (*self._pools(n_lit), self._coarse_pool(n_coarse))
            n_bright, n_extra, stopped = invert(mean, self._first, *pools, *self._tables, *buffers)
        if n_bright:  # numpy's draws in the numpy implementation's order: the bright pixels, then the extras
            counts[self._bright[:n_bright]] = 1.0 + rng.poisson(self._bright_mean[:n_bright]).astype(np.float32)
        if n_extra:
            counts[self._extra[:n_extra]] += 1 + rng.poisson(self._extra_mean[:n_extra])

    def _pools(self, needed: int) -> tuple[NDArray, NDArray]:
        """``needed`` uniforms and second arrivals: the pools drawn ahead, topped up now if short."""
        rng = self.rng
        uniform = _topped_up(self._uniform, needed, rng.random)
        second = _topped_up(self._second, needed, lambda more: standard_exponential(rng, np.empty(more, np.float32)))
        return uniform, second

    def _coarse_pool(self, needed: int) -> NDArray:
        """``needed`` uniforms for the coarse table: its pool, topped up now if short."""
        return _topped_up(self._coarse_uniform, needed, self.rng.random)


def _topped_up(pool: NDArray, needed: int, draw: Any) -> NDArray:
    """The first ``needed`` numbers of ``pool``, with ``draw(missing)`` fresh ones after it when it is short."""
    if needed <= pool.size:
        return pool[:needed]
    return np.concatenate([pool, draw(needed - pool.size)])
