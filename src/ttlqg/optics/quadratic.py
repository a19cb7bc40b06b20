r"""The simulated bench's fast image model: the Fourier image expanded to second order in the modes.

Around a mirror shape :math:`c_0` the noise-free detector intensity is a smooth function
of the mode amplitudes :math:`a = c - c_0`:

.. math::

    I(c_0 + a) = I_0 + \sum_i g_i a_i + \tfrac12 \sum_{i,j} H_{ij} a_i a_j + O(|a|^3),

with :math:`g_i = \partial I / \partial a_i` and :math:`H_{ij} = \partial^2 I / \partial a_i
\partial a_j`, images of the detector's shape. With ``n`` modes that is
``1 + n + n (n + 1) / 2`` images (21 for the bench's five), stacked as the rows of one
float32 matrix, and a frame is one product of that matrix with the monomials
:math:`(1, a_i, a_i^2, a_i a_j)` of the command: about a tenth of a millisecond at
160 x 160 against two milliseconds for the three planes of FFTs.

The derivatives are central finite differences of the full Fourier optics computed once
(in double precision, step ``step``), so the expansion is the Fourier image's own to
second order: its error grows as :math:`|a|^3` (tested), a few parts in a thousand of
the peak intensity at the edge of FAST's linear range. Beyond it, where FAST saturates
and the core leaves the pinhole, the quadratic image is wrong: it cannot fold the
fringes over, and its intensity can dip below zero (clipped to zero here), so
alignment searches far from the flat see a smooth bowl rather than the optics.
:func:`expansion_error` measures the error against the Fourier image for any amplitude.

The expansion point is the flat that cancels the bench's static aberration and
misalignment in the mirror's modes: what alignment finds on the Fourier bench.

In a run the loop moves tip and tilt (the first :data:`VARIABLES` modes) and the mirror
holds the others at the flat. With the held amplitudes :math:`h` fixed, the expansion is
a quadratic in tip and tilt alone, with images of its own:
:math:`I_0 + \sum_k g_k h_k + \tfrac12 \sum H_{kl} h_k h_l` for the constant, :math:`g_i +
\sum_k H_{ik} h_k` for each variable, :math:`H_{ij}` for their products: six images instead
of 21, so a frame streams 0.6 MB of basis instead of 2.1 MB (more than the 2 MB cache
of a core on the machines measured, where the shot noise's tables must stay too). Those six are built once the held
amplitudes are the same two frames running, and used while they stay; a frame that
changes them uses the full expansion. The two agree to single-precision rounding (tested).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..errors import ShapeError
from ._compiled import product_kernel

if TYPE_CHECKING:
    from .simulated import SimulatedBench

__all__ = ["QuadraticImage", "expansion_error", "VARIABLES"]

VARIABLES = 2
"""Modes the loop moves frame to frame (tip and tilt, first in the mirror's order); the rest are held."""


class QuadraticImage:
    """Second-order expansion of a Fourier bench's intensity (module docstring).

    Parameters
    ----------
    bench : SimulatedBench
        A bench with ``fidelity="fourier"``; its :meth:`~SimulatedBench.exact_intensity`
        is differentiated.
    center : array_like, shape (n_modes,)
        Mirror shape to expand around (radians RMS per mode).
    step : float, optional
        Finite-difference step, radians RMS (default 1e-3: truncation error ``step**2``
        relative, rounding ``1e-16 / step**2``).
    """

    def __init__(self, bench: SimulatedBench, center: ArrayLike, *, step: float = 1e-3):
        self.center = check.as_finite(center, "center").reshape(-1).copy()
        n = self.center.size
        if n != len(bench.modes):
            raise ShapeError(f"center must have shape ({len(bench.modes)},), got {np.shape(center)}")
        self.step = check.positive(step, "step")
        h = self.step
        shape = bench.frame_shape

        def image(offset: NDArray) -> NDArray:
            return bench.exact_intensity(self.center + offset).reshape(-1)

        unit = np.eye(n) * h
        base = image(np.zeros(n))
        plus = [image(unit[i]) for i in range(n)]
        minus = [image(-unit[i]) for i in range(n)]
        rows = [base]
        rows += [(plus[i] - minus[i]) / (2 * h) for i in range(n)]
        pairs = [(i, j) for i in range(n) for j in range(i, n)]
        for i, j in pairs:
            if i == j:  # monomial a_i^2 carries H_ii / 2
                rows.append((plus[i] - 2 * base + minus[i]) / (2 * h * h))
            else:  # monomial a_i a_j carries H_ij (both orders of the sum)
                cross = (
                    image(unit[i] + unit[j])
                    - image(unit[i] - unit[j])
                    - image(unit[j] - unit[i])
                    + image(-unit[i] - unit[j])
                )
                rows.append(cross / (4 * h * h))
        self._basis = np.ascontiguousarray(np.array(rows), dtype=np.float32)  # (terms, pixels)
        self._pairs = _pair_indices(pairs)
        self._monomials = np.empty(len(rows), dtype=np.float32)
        self._pixels = np.empty(self._basis.shape[1], dtype=np.float32)
        self.frame_shape: tuple[int, int] = shape
        # The expansion in the variables alone for held amplitudes (module docstring).
        v = min(VARIABLES, n)
        self._variables = v
        self._factors = [()] + [(i,) for i in range(n)] + pairs  # each term's modes, in the basis's order
        reduced_pairs = [(i, j) for i in range(v) for j in range(i, v)]
        self._reduced_factors = [()] + [(i,) for i in range(v)] + reduced_pairs
        self._reduced_pairs = _pair_indices(reduced_pairs)
        self._reduced_basis: NDArray | None = None
        self._reduced_for: tuple[float, ...] | None = None  # the held amplitudes it was built for
        self._last_held: tuple[float, ...] | None = None
        self._reduced_monomials = np.empty(len(self._reduced_factors), dtype=np.float32)
        self._product = product_kernel()  # None without numba: numpy's matmul

    @property
    def n_terms(self) -> int:
        """Images in the expansion: ``1 + n + n (n + 1) / 2``."""
        return self._basis.shape[0]

    def intensity(self, command: ArrayLike, *, scale: float = 1.0) -> NDArray:
        """The expanded intensity at mirror shape ``command`` (fraction of the input energy per pixel).

        Parameters
        ----------
        command : array_like, shape (n_modes,)
            Mirror shape, radians RMS per mode (the same convention as the Fourier bench's
            :meth:`~ttlqg.optics.SimulatedBench.intensity`).
        scale : float, optional
            Multiplies the image (the bench's photons per frame, for mean counts), folded
            into the monomials: no pass over the pixels of its own.

        Returns
        -------
        ndarray, shape frame_shape, float32
            Clipped at zero (the expansion can go negative far from its centre). A view of
            an internal buffer, overwritten by the next call.
        """
        a = np.asarray(command, dtype=np.float64).reshape(-1) - self.center
        held = tuple(a[self._variables :].tolist())
        if held != self._reduced_for and held == self._last_held:  # held two frames running: reduce
            self._reduce(held)
        self._last_held = held
        if held == self._reduced_for:
            terms, basis, pairs = self._reduced_monomials, self._reduced_basis, self._reduced_pairs
            a = a[: self._variables]
        else:
            terms, basis, pairs = self._monomials, self._basis, self._pairs
        n = a.size
        terms[0] = scale
        terms[1 : n + 1] = scale * a
        terms[n + 1 :] = scale * (a[pairs[0]] * a[pairs[1]])
        if self._product is not None:  # the compiled frame's own product: the same image (frame_kernel)
            self._product(terms, basis, self._pixels)
        else:
            np.matmul(terms, basis, out=self._pixels)
            np.maximum(self._pixels, 0.0, out=self._pixels)
        return self._pixels.reshape(self.frame_shape)

    def _reduce(self, held: tuple[float, ...]) -> None:
        """Build the images of the expansion in the variables for held amplitudes ``held``.

        Each term of the full expansion is a product of modes; its held factors, evaluated,
        make it a multiple of one monomial of the variables, whose image it adds to
        (accumulated in double precision).
        """
        v = self._variables
        values = dict(enumerate(held, start=v))
        row = {factors: index for index, factors in enumerate(self._reduced_factors)}
        weights = np.zeros((len(self._reduced_factors), len(self._factors)))
        for term, factors in enumerate(self._factors):
            variable = tuple(i for i in factors if i < v)
            weights[row[variable], term] = math.prod(values[i] for i in factors if i >= v)
        self._reduced_basis = np.ascontiguousarray(weights @ self._basis.astype(np.float64), dtype=np.float32)
        self._reduced_for = held


def _pair_indices(pairs: list[tuple[int, int]]) -> tuple[NDArray, NDArray]:
    """The first and the second mode of each pair, as index arrays (for the monomials ``a_i a_j``)."""
    return np.array([i for i, _ in pairs], dtype=int), np.array([j for _, j in pairs], dtype=int)


def expansion_error(bench: SimulatedBench, model: QuadraticImage, offset: ArrayLike) -> float:
    """Largest pixel error of the expansion at ``center + offset``, relative to the peak of the exact image.

    Parameters
    ----------
    bench : SimulatedBench
        The Fourier bench the expansion was built from.
    model : QuadraticImage
        The expansion.
    offset : array_like, shape (n_modes,)
        Distance from the expansion point, radians RMS per mode.

    Returns
    -------
    float
        ``max |I_quadratic - I_fourier| / max I_fourier``.
    """
    command = model.center + check.as_finite(offset, "offset").reshape(-1)
    exact = bench.exact_intensity(command)
    return float(np.max(np.abs(model.intensity(command) - exact)) / np.max(exact))
