r"""Identification of a disturbance model from open-loop telemetry (paper, section 2.2).

Per axis, on the one-sided Welch PSD with the paper's window (:func:`ttlqg.welch_psd`):

1. **Power law**: a line in log-log space over ``band`` (default ``[fs/120, 0.49 fs]``;
   the paper's ends at ``fs/3``, which hides lines in the noise band); points more than
   three standard deviations above it are masked and the fit repeated until the mask
   settles. The masked points are the candidate vibration peaks.
2. **Measurement noise** from the PSD above ``noise_edge`` (default ``fs/3``):
   :math:`\sigma_v^2 = \langle P \rangle f_s / 2` (one-sided), with peaks in that band
   excluded by a chi-square threshold.
3. **Atmosphere**: AR(p) fitted to the log PSD with the peaks masked, plus the noise
   floor; stationarity is enforced by fitting reflection coefficients in (-1, 1), so
   :math:`a_1` of an AR(2) ranges over (-2, 2).
4. **Vibrations**, largest first (height above the power law), each fitted by bounded
   least squares on the log PSD (scipy's trust-region reflective) in a window around
   its peak, over the background of everything fitted so far and with the other peaks masked: frequency
   bounded to one PSD bin around the detected peak, damping fitted as ``log k``,
   ``log sigma``. A peak a few bins wide is fitted through the *expected Welch
   estimate* of the oscillator (its autocovariance times the Hann window's lag
   weights), so the window's own broadening is not mistaken for damping. A peak
   narrower than one bin does not determine its damping; the model says so
   (``Vibration.damping_determined = False``): then only its variance is known.
5. A second pass refits the atmosphere with the vibrations in place and every
   vibration over the others (backfitting).
6. **Time-domain refinement** (:mod:`.refine`, ``refine=True``): the series'
   Gaussian likelihood under the model is maximised, its standard errors reported;
   what the fit could not settle becomes a flag, and a verdict on a held-back tail
   (``FitQuality.adequacy``) says how the model predicts against a data-driven AR
   predictor.

Before any of this, two axes coupled by the disturbance are turned into the pair of
axes it is independent in (``decouple=True``, :func:`ttlqg.prediction.decoupling_rotation`),
when that predicts the series more than :data:`DECOUPLING_GAIN` better; the steps
above then run in those axes and the model records the rotation
(``DisturbanceModel.mixing``).

The log of a Welch estimate averaging ``K`` segments is biased by
:math:`\psi(K) - \ln K` (about ``-1/(2K)``); the fits include that offset so sigmas come
out unbiased. ``n_vibrations="auto"`` chooses the count per axis by BIC on the Whittle
likelihood of the whole-axis model.

The modules, in the order the pipeline uses them: :mod:`.spectrum` (Welch statistics and
a model's expected Welch estimate), :mod:`.psd_fit` (one axis: power law, noise, peaks),
:mod:`.components` (the atmosphere and vibration fits), :mod:`.fitting` (bounded least
squares and its errors), :mod:`.innovations` and :mod:`.refine` (the time-domain fit),
:mod:`.quality` (flags, goodness of fit, the adequacy limit), :mod:`.options`
(:class:`IdentifyOptions`, the options every workflow passes on), :mod:`.pipeline`
(:func:`identify`), :mod:`.result` (:class:`IdentificationResult`) and :mod:`.report`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_names

if TYPE_CHECKING:  # the same names, eagerly, for type checkers and IDEs
    from .innovations import InnovationFilter, axis_innovation_filter, innovation_filter, prediction_errors
    from .options import IdentifyOptions
    from .pipeline import DECOUPLING_GAIN, MAX_AUTO_AR_ORDER, identify
    from .quality import ADEQUACY_LIMIT
    from .refine import RefinedAxis, refine_atmosphere, refine_axis
    from .result import AxisFit, IdentificationResult
    from .spectrum import MIN_SAMPLES, WelchSpectrum, expected_welch_psd, expected_welch_vibration, welch_spectrum

# Names resolve on first use (PEP 562): IdentifyOptions, which the command line builds
# before it reads a file, must not load the fitting libraries (scipy.optimize, scipy.signal).
_LAZY = {
    "InnovationFilter": "innovations",
    "axis_innovation_filter": "innovations",
    "innovation_filter": "innovations",
    "prediction_errors": "innovations",
    "IdentifyOptions": "options",
    "DECOUPLING_GAIN": "pipeline",
    "MAX_AUTO_AR_ORDER": "pipeline",
    "identify": "pipeline",
    "ADEQUACY_LIMIT": "quality",
    "RefinedAxis": "refine",
    "refine_atmosphere": "refine",
    "refine_axis": "refine",
    "AxisFit": "result",
    "IdentificationResult": "result",
    "MIN_SAMPLES": "spectrum",
    "WelchSpectrum": "spectrum",
    "expected_welch_psd": "spectrum",
    "expected_welch_vibration": "spectrum",
    "welch_spectrum": "spectrum",
}


__getattr__, __dir__ = lazy_names(__name__, _LAZY)

__all__ = [
    "identify",
    "IdentifyOptions",
    "IdentificationResult",
    "AxisFit",
    "MIN_SAMPLES",
    "MAX_AUTO_AR_ORDER",
    "ADEQUACY_LIMIT",
    "DECOUPLING_GAIN",
    "WelchSpectrum",
    "welch_spectrum",
    "expected_welch_vibration",
    "expected_welch_psd",
    "InnovationFilter",
    "innovation_filter",
    "axis_innovation_filter",
    "prediction_errors",
    "RefinedAxis",
    "refine_axis",
    "refine_atmosphere",
]
