"""Alignment: find the best flat by a coarse-then-fine tip/tilt grid search on fringe visibility.

The figure of merit is the fringe power of the image: the energy of the OTF over the
side lobe, relative to the squared OTF at zero frequency (the total light). It peaks,
in both tip and tilt, when the PSF core sits on the focal-plane mask and is steered
into the pinhole. (The paper's "side-lobe fraction plus weighted inverse central
fraction", and the mean side-lobe modulus, were tried on this geometry: both are flat
or even dip at alignment across the pinhole direction, so they cannot locate the best
flat.) Each grid is median-filtered (3 x 3) against single noisy frames before its
maximum is taken; the best flat is the peak of a quadratic in log fringe power (a
Gaussian bump) fitted to the coarse neighbourhood of that maximum and the fine grid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft
import scipy.ndimage
from numpy.typing import NDArray

from .. import _validation as check
from ..errors import TtlqgError
from ..persistence import Document, as_array
from .calibration import Calibration, average_frames, calibrate
from .fast import FastSensor, SidelobeGeometry, validate_frame
from .protocol import Optics

__all__ = ["AlignmentError", "AlignmentResult", "alignment_metric", "align", "check_alignment"]

logger = logging.getLogger(__name__)


class AlignmentError(TtlqgError, RuntimeError):
    """Alignment did not converge, or the alignment check failed after every attempt."""


@dataclass(frozen=True)
class AlignmentResult(Document):
    """Outcome of :func:`align`.

    Attributes
    ----------
    best_flat : ndarray, shape (n_modes,)
        Mirror shape with the found tip and tilt (other modes as they were).
    coarse, fine : tuple of (ndarray, ndarray, ndarray)
        ``(tip values, tilt values, metric grid)`` of each search.
    image : ndarray
        Averaged image at the best flat.
    """

    SCHEMA = "ttlqg.fast_alignment"
    WHAT = "alignment"

    best_flat: NDArray
    coarse: tuple[NDArray, NDArray, NDArray]
    fine: tuple[NDArray, NDArray, NDArray]
    image: NDArray

    def to_dict(self) -> dict[str, Any]:
        """Header, best flat (rad rms), image (photo-electrons) and both searches (``save`` to ``.h5``)."""
        searches = {
            name: {"tip": tips, "tilt": tilts, "fringe_power": grid}
            for name, (tips, tilts, grid) in (("coarse", self.coarse), ("fine", self.fine))
        }
        return {**self.header(), "best_flat": self.best_flat, "image": self.image, **searches}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AlignmentResult:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)

        def search(name: str) -> tuple[NDArray, NDArray, NDArray]:
            part = data[name]
            return tuple(as_array(part[key], f"{name}.{key}") for key in ("tip", "tilt", "fringe_power"))  # type: ignore[return-value]

        return cls(as_array(data["best_flat"], "best_flat", ndim=1), search("coarse"), search("fine"),
                   as_array(data["image"], "image", ndim=2))  # fmt: skip


def alignment_metric(image: NDArray, geometry: SidelobeGeometry) -> float:
    """Fringe power of one image (module docstring); larger is better aligned.

    Parameters
    ----------
    image : ndarray
        Detector frame.
    geometry : SidelobeGeometry
        Lobe positions.

    Returns
    -------
    float
    """
    frame = validate_frame(image, geometry.shape)
    otf = scipy.fft.fft2(frame)
    total = abs(otf[0, 0])
    if total <= 0:
        raise AlignmentError("the image holds no light: cannot align")
    lobe = otf[geometry.sidelobe_mask()]
    return float(np.sum(lobe.real**2 + lobe.imag**2) / total**2)


def align(
    optics: Optics,
    geometry: SidelobeGeometry,
    *,
    start: NDArray | None = None,
    coarse_span: float | None = None,
    coarse_points: int = 9,
    fine_points: int = 9,
    n_average: int = 2,
) -> AlignmentResult:
    """Coarse then fine grid search over tip and tilt of the ``"flat"`` channel.

    Parameters
    ----------
    optics : Optics
        The bench; its ``"flat"`` channel ends at the best flat.
    geometry : SidelobeGeometry
        Lobe positions for the metric.
    start : ndarray, optional
        Mirror shape around which to search (default: zero).
    coarse_span : float, optional
        Half-width of the coarse grid, command units (default ``0.8 max_command``).
    coarse_points, fine_points : int, optional
        Points per axis of each grid (odd). The fine grid spans one coarse step each way.
    n_average : int, optional
        Frames averaged per grid point.

    Returns
    -------
    AlignmentResult

    Raises
    ------
    AlignmentError
        If the best point lies on the edge of the coarse grid (the optimum is outside
        the range searched) or the metric does not vary (no fringes anywhere).
    """
    n_modes = len(optics.modes)
    base = np.zeros(n_modes) if start is None else check.as_finite(start, "start").reshape(-1).copy()
    span = 0.8 * optics.max_command if coarse_span is None else check.positive(coarse_span, "coarse_span")
    coarse = _grid_search(optics, geometry, base, base[0], base[1], span, coarse_points, n_average)
    tips, tilts, grid = coarse
    i, j = np.unravel_index(np.argmax(scipy.ndimage.median_filter(grid, size=3, mode="nearest")), grid.shape)
    if np.ptp(grid) <= 1e-12 * max(abs(grid).max(), 1e-300):
        raise AlignmentError("the alignment metric does not vary over the coarse grid: no fringes to align on")
    if i in (0, grid.shape[0] - 1) or j in (0, grid.shape[1] - 1):
        raise AlignmentError(
            f"alignment did not converge: the best point ({tips[i]:.3g}, {tilts[j]:.3g}) is on the edge of the "
            f"coarse grid (±{span:g}); start nearer the optimum or widen coarse_span"
        )
    step = tips[1] - tips[0]
    # Across the pinhole direction the fringe power changes little near its peak: the
    # whole coarse grid, fitted as a Gaussian bump (a quadratic in log power) on the 5 x 5
    # points around the maximum, locates the centre far better than its noisiest maximum.
    near = _neighbourhood(tips, tilts, grid, i, j, 3)
    tip, tilt = _refine(near[0], near[1], np.log(near[2]))
    # The fine grid, one coarse step each way around that estimate, adds points where the
    # peak is; the best flat is the peak of one log-quadratic fitted to the coarse
    # neighbourhood and the fine grid together (the coarse points give the lever arm
    # across the pinhole direction, the fine ones the precision along it).
    fine = _grid_search(optics, geometry, base, tip, tilt, step, fine_points, n_average)
    points = [_as_points(*near), _as_points(*fine)]
    x, y, values = (np.concatenate(parts) for parts in zip(*points, strict=True))
    tip, tilt = _quadratic_peak(x, y, np.log(values), fallback=(tip, tilt))
    best = base.copy()
    best[0], best[1] = tip, tilt
    optics.set_dm("flat", best)
    image = average_frames(optics, max(4, n_average))
    logger.info("alignment: best flat tip %.4f, tilt %.4f", tip, tilt)
    return AlignmentResult(best, coarse, fine, image)


def check_alignment(
    optics: Optics,
    calibration: Calibration,
    *,
    threshold: float = 1e-3,
    attempts: int = 3,
    n_average: int = 4,
    geometry: SidelobeGeometry | None = None,
) -> Calibration:
    """Before an experiment: measure at the best flat; realign and recalibrate if off.

    Parameters
    ----------
    optics : Optics
        The bench.
    calibration : Calibration
        Current calibration.
    threshold : float, optional
        Largest accepted ``|coefficient|`` as a fraction of ``max_command``. Default 1e-3.
        A coefficient within four times the calibration's ``measurement_noise`` is not
        distinguishable from zero and is never counted as misalignment.
    attempts : int, optional
        Realign-and-recalibrate attempts before giving up.
    n_average : int, optional
        Frames averaged for the check.
    geometry : SidelobeGeometry, optional
        For realignment (default: the calibration's sensor geometry).

    Returns
    -------
    Calibration
        The calibration that passed (the given one, or a new one).

    Raises
    ------
    AlignmentError
        If the check still fails after ``attempts`` realignments.
    """
    fraction = check.positive(threshold, "threshold")
    geometry = geometry or calibration.sensor.geometry
    current = calibration
    for attempt in range(check.count(attempts, "attempts") + 1):
        optics.set_dm("flat", current.best_flat)
        optics.set_dm("calibration", np.zeros(len(optics.modes)))
        limits = np.maximum(fraction * optics.max_command, 4.0 * current.measurement_noise)
        measured = current.measure(average_frames(optics, n_average))
        worst = float(np.max(np.abs(measured) / limits))
        if worst <= 1.0:
            return current
        if attempt == attempts:
            break
        logger.warning(
            "alignment check: a coefficient is %.3g times its limit; realigning (attempt %d)", worst, attempt + 1
        )
        aligned = align(optics, geometry, start=current.best_flat)
        current = calibrate(optics, FastSensor(geometry, current.sensor.region_radius), aligned.best_flat)
    raise AlignmentError(
        f"alignment check failed after {attempts} realignment(s): coefficients {np.round(measured, 4).tolist()} "
        f"exceed their limits {np.round(limits, 4).tolist()} ({threshold:g} of max_command, or 4 noise sigma)"
    )


def _grid_search(
    optics: Optics,
    geometry: SidelobeGeometry,
    base: NDArray,
    tip0: float,
    tilt0: float,
    half: float,
    points: int,
    n_average: int,
) -> tuple[NDArray, NDArray, NDArray]:
    points = check.count(points, "points", minimum=3)
    tips = tip0 + np.linspace(-half, half, points)
    tilts = tilt0 + np.linspace(-half, half, points)
    grid = np.empty((points, points))
    command = base.copy()
    for i, tip in enumerate(tips):
        for j, tilt in enumerate(tilts):
            command[0], command[1] = tip, tilt
            optics.set_dm("flat", command)
            grid[i, j] = alignment_metric(average_frames(optics, n_average), geometry)
    return tips, tilts, grid


def _neighbourhood(
    tips: NDArray, tilts: NDArray, grid: NDArray, i: int, j: int, half: int
) -> tuple[NDArray, NDArray, NDArray]:
    """The sub-grid of ``half`` points each side of ``(i, j)``, cut at the edges."""
    rows = slice(max(i - half, 0), min(i + half + 1, grid.shape[0]))
    columns = slice(max(j - half, 0), min(j + half + 1, grid.shape[1]))
    return tips[rows], tilts[columns], grid[rows, columns]


def _as_points(tips: NDArray, tilts: NDArray, grid: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    x, y = np.meshgrid(tips, tilts, indexing="ij")
    return x.ravel(), y.ravel(), grid.ravel()


def _refine(tips: NDArray, tilts: NDArray, grid: NDArray) -> tuple[float, float]:
    """Peak of a quadratic fitted to a grid; the median-filtered maximum if it has none inside."""
    smooth = scipy.ndimage.median_filter(grid, size=3, mode="nearest")
    i, j = np.unravel_index(np.argmax(smooth), grid.shape)
    return _quadratic_peak(*_as_points(tips, tilts, grid), fallback=(float(tips[i]), float(tilts[j])))


def _quadratic_peak(x: NDArray, y: NDArray, values: NDArray, *, fallback: tuple[float, float]) -> tuple[float, float]:
    """Maximum of ``a + b x + c y + d x^2 + e y^2 + f x y`` fitted by least squares to
    scattered points, if it is a maximum inside their bounding box; else ``fallback``."""
    cx0, cy0 = x.mean(), y.mean()
    dx, dy = x - cx0, y - cy0
    design = np.column_stack([np.ones_like(dx), dx, dy, dx**2, dy**2, dx * dy])
    _, cx, cy, cxx, cyy, cxy = np.linalg.lstsq(design, values, rcond=None)[0]
    hessian = np.array([[2 * cxx, cxy], [cxy, 2 * cyy]])
    if np.all(np.linalg.eigvalsh(hessian) < 0):
        offset = np.linalg.solve(hessian, [-cx, -cy])
        tip, tilt = cx0 + offset[0], cy0 + offset[1]
        if x.min() <= tip <= x.max() and y.min() <= tilt <= y.max():
            return float(tip), float(tilt)
    return fallback
