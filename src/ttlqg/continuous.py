r"""The continuous-time form of a disturbance model: its discrete model over any interval, at any rate.

A :class:`~ttlqg.DisturbanceModel` is discrete: AR components at the rate it was
identified at. Each of its components is read here as the sampling of a continuous-time
Gaussian process whose autocovariance is a sum of damped complex exponentials,

.. math::

    R(\tau) = \sum_i c_i\, e^{s_i |\tau|}, \qquad \operatorname{Re} s_i < 0,

with the poles :math:`s_i = f_s \ln p_i` of the component's discrete roots :math:`p_i`
(a vibration's pair is then exactly :math:`-\zeta\omega \pm i\omega\sqrt{1-\zeta^2}`, the
damped oscillator of the paper's section 2.2; a negative real root, which no single real
continuous pole samples to, is the pair :math:`\ln|p| f_s \pm i\pi f_s` at the Nyquist
frequency of the identification rate, whose samples are exactly :math:`c\,p^k`).

**How the coefficients are fixed (the embedding).** The component's discrete
autocovariance :math:`\tilde r(k) = \sum_i \tilde c_i p_i^k` (an AR(p) model: exact for
every lag ``k >= 1 - p``) must be what the sensor sees of :math:`R`:

- ``sampling="point"`` (a sensor whose exposure is short against the frame): the samples
  themselves, :math:`r(k) = R(kT)`, so :math:`c_i = \tilde c_i`;
- ``sampling="exposure"`` (default: a camera that integrates over the whole frame, as
  FAST does): averages over each frame, whose autocovariance is, for :math:`u = s T`,
  :math:`\sum_i c_i\, g(u_i)\, e^{u_i k}` for ``k >= 1`` with
  :math:`g(u) = (2\cosh u - 2)/u^2`, and :math:`\sum_i c_i\, g_0(u_i)` at ``k = 0`` with
  :math:`g_0(u) = 2(e^u - 1 - u)/u^2`. So :math:`c_i = \tilde c_i / g(u_i)` matches every
  lag from 1 on, and what is left at lag 0 is white: it joins the measurement noise.

The result must be a process: its spectrum
:math:`S(\omega) = \sum_i c_i (-2 s_i)/(s_i^2 + \omega^2)` non-negative at every
frequency. Then it is realised exactly (a CARMA(p, p-1) process: the numerator of
:math:`S` factored into its minimum-phase half, a real modal realisation driven by one
white noise), and the component is ``exact``: its samples at the identification rate
are the identified AR model's, to rounding. Where :math:`S` would go negative (an AR(2)
line above about ``fs/4`` sampled at points; an atmosphere with a negative root and a
dip), the component is the non-negative combination of the valid damped modes of the
same poles (each real pole's exponential, each pair's oscillator position and velocity)
that best matches the identified autocovariance over its decay (non-negative least
squares), and ``mismatch`` states by how much it misses (largest error over the fitted
lags, relative to the variance).

**Discretisation** (:meth:`ContinuousModel.discretise`): the state over an interval
``dt`` by the matrix exponential, its process noise by Van Loan's method
(:func:`van_loan`), and for an exposure-averaging sensor the frame's average carried as
a state of its own (the generator augmented by the integral of the output), so that
the discrete model at any ``dt`` is exact, not an approximation.

**Another rate** (:meth:`ContinuousModel.at_rate`, :meth:`ttlqg.DisturbanceModel.at_rate`):
the paper's model form at the new period ``T'``: every component keeps its continuous
poles (a vibration its frequency and damping; aliased where it lies above the new
Nyquist frequency), the sampled poles :math:`e^{s_i T'}` give its AR coefficients, and
its driving sigma is the least-squares match, over the lags from 1 to its decay, of the
exact sampled autocovariance at ``T'`` (what the AR form cannot hold at lag 0 is white
and joins the noise). At the identification rate this is the model itself. Measurement
noise is white per exposure: its variance per frame is kept (``noise="constant"``) or
scales with the frame rate (``"photon"``: a photon-limited sensor, half the exposure,
half the photons).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import NDArray

from . import _validation as check
from .errors import ParameterError
from .models import StateSpace, ar_component, vibration_coefficients
from .sampling_laws import NOISE_LAWS, SAMPLING_LAWS

if TYPE_CHECKING:
    from .disturbance import AxisModel, DisturbanceModel

__all__ = [
    "ContinuousComponent",
    "ContinuousAxis",
    "ContinuousModel",
    "continuous_form",
    "van_loan",
    "SAMPLING_LAWS",
    "NOISE_LAWS",
    "MAX_FIT_LAGS",
]


MAX_FIT_LAGS = 400
"""Most lags a component's autocovariance is matched over (fallback embedding, projection to a new rate)."""

EXACT_TOLERANCE = 1e-8
"""Largest relative autocovariance error at the identification rate for which a component is called exact."""

REPEATED_ROOT_SPREAD = 1e-4
"""Relative spread given to repeated AR roots before embedding (its error is in the component's mismatch)."""

_SMALL_ROOT = 1e-6  # a discrete root this small is white within rounding after one lag


@dataclass(frozen=True)
class _Block:
    """A valid autocovariance ``R(tau) = sum_i c_i exp(s_i |tau|)`` over a conjugate-closed set of poles (1/s)."""

    poles: tuple[complex, ...]
    coefficients: tuple[complex, ...]


@dataclass(frozen=True)
class ContinuousComponent:
    """One component of an axis (its atmosphere or one vibration) in continuous time.

    Attributes
    ----------
    kind : {"atmosphere", "vibration"}
        What it was in the discrete model.
    blocks : tuple
        Independent processes whose autocovariances sum to the component's (one when
        ``exact``).
    exact : bool
        True when its samples at the identification rate are the discrete model's.
    mismatch : float
        Largest error of its sampled autocovariance at the identification rate against
        the discrete model's, over the fitted lags, relative to the variance (0 when exact).
    white : float
        What the embedding left at lag 0 (units squared per frame at the identification
        rate), carried by the measurement noise.
    """

    kind: str
    blocks: tuple[_Block, ...]
    exact: bool
    mismatch: float
    white: float

    @property
    def poles(self) -> tuple[complex, ...]:
        """The distinct continuous poles (1/s) of the component's blocks."""
        unique: list[complex] = []
        for block in self.blocks:
            for s in block.poles:
                if not any(abs(s - t) <= 1e-9 * max(abs(s), 1.0) for t in unique):
                    unique.append(s)
        return tuple(unique)

    def autocovariance(self, lags: NDArray) -> NDArray:
        """``R(tau)`` at ``lags`` seconds, in units squared."""
        tau = np.abs(np.asarray(lags, dtype=float))
        total = np.zeros(tau.shape)
        for block in self.blocks:
            for s, c in zip(block.poles, block.coefficients, strict=True):
                total += (c * np.exp(s * tau)).real
        return total

    def sampled_autocovariance(self, period: float, n_lags: int, sampling: str) -> NDArray:
        """The autocovariance at lags ``0 .. n_lags - 1`` of what a sensor of frame ``period`` (s) sees."""
        return sum(
            (_sampled(np.array(b.poles), np.array(b.coefficients), period, n_lags, sampling) for b in self.blocks),
            np.zeros(n_lags),
        )

    def realisation(self, reference_period: float) -> tuple[NDArray, NDArray, NDArray]:
        """A real state-space realisation ``dx = F x dt + G dW``, ``y = h x`` (``W`` standard Wiener).

        Parameters
        ----------
        reference_period : float
            The identification rate's period (s): the time unit the factorisation is done
            in, so that its polynomials stay well scaled.

        Returns
        -------
        F : ndarray, shape (n, n)
            Generator, in 1/s.
        G : ndarray, shape (n, r)
            Noise input, units per sqrt(s) per state unit.
        h : ndarray, shape (n,)
            Output row.
        """
        parts = [_realise(block, reference_period) for block in self.blocks]
        if not parts:
            return np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0)
        F = scipy.linalg.block_diag(*(p[0] for p in parts))
        G = scipy.linalg.block_diag(*(p[1] for p in parts))
        h = np.concatenate([p[2] for p in parts])
        return F, G, h


@dataclass(frozen=True)
class ContinuousAxis:
    """One axis in continuous time: its components and the white noise per exposure.

    Attributes
    ----------
    name : str
        Axis name.
    components : tuple of ContinuousComponent
        Atmosphere first (when the axis has one), then the vibrations in the model's order.
    noise_variance : float
        Variance per frame of the white measurement noise at the identification rate
        (units squared): the model's noise and what the embedding left white.
    noise_clipped : bool
        True when what the embedding left white was negative and larger than the model's
        noise, so the noise was set to zero (the embedding then misses that much at lag 0).
    """

    name: str
    components: tuple[ContinuousComponent, ...]
    noise_variance: float
    noise_clipped: bool = False


@dataclass(frozen=True)
class ContinuousModel:
    """A disturbance model in continuous time (module docstring): its discrete form over any interval.

    Attributes
    ----------
    axes : tuple of ContinuousAxis
        One per axis of the discrete model (its axes, before any mixing).
    fs : float
        The rate the discrete model was made at (Hz); its noise variances are per frame at it.
    sampling : {"exposure", "point"}
        What a frame measures of the process.
    mixing : tuple of tuple of float or None
        The discrete model's mixing (measured = mixing @ model axes).
    units : str
        Measurement units.
    source : DisturbanceModel
        The discrete model this was made from.
    """

    axes: tuple[ContinuousAxis, ...]
    fs: float
    sampling: str
    mixing: tuple[tuple[float, ...], ...] | None
    units: str
    source: DisturbanceModel

    @property
    def exact(self) -> bool:
        """True when every component reproduces the discrete model at its rate."""
        return all(c.exact for axis in self.axes for c in axis.components) and not any(
            axis.noise_clipped for axis in self.axes
        )

    @property
    def mismatch(self) -> float:
        """The largest component mismatch (relative, at the identification rate)."""
        return max((c.mismatch for axis in self.axes for c in axis.components), default=0.0)

    def noise_variance(self, axis: int, dt: float, noise: str = "constant") -> float:
        """Variance per frame of axis ``axis``'s measurement noise for frames of ``dt`` seconds."""
        law = _check_noise(noise)
        factor = 1.0 if law == "constant" else (1.0 / self.fs) / dt
        return self.axes[axis].noise_variance * factor

    def sampled_autocovariance(self, dt: float, n_lags: int, *, noise: str = "constant") -> NDArray:
        """Autocovariance of each model axis as a sensor of frame ``dt`` seconds sees it.

        Parameters
        ----------
        dt : float
            Frame interval in seconds.
        n_lags : int
            Lags ``0 .. n_lags - 1``.
        noise : {"constant", "photon"}, optional
            The measurement noise's law (:data:`NOISE_LAWS`).

        Returns
        -------
        ndarray, shape (n_lags, n_axes)
            Units squared; the noise is in lag 0.
        """
        dt = check.positive(dt, "dt")
        n_lags = check.count(n_lags, "n_lags", minimum=1)
        out = np.zeros((n_lags, len(self.axes)))
        for i, axis in enumerate(self.axes):
            for component in axis.components:
                out[:, i] += component.sampled_autocovariance(dt, n_lags, self.sampling)
            out[0, i] += self.noise_variance(i, dt, noise)
        return out

    def discretise(self, dt: float, *, noise: str = "constant") -> StateSpace:
        """The exact discrete disturbance model for frames of ``dt`` seconds.

        Each component's state over ``dt`` by the matrix exponential, its process noise
        by Van Loan's method; with ``sampling="exposure"`` the frame's average is a state
        too (the generator augmented by the integral of the output), so the measurement
        is exactly what an exposure-averaging sensor reads. ``B = 0``, ``D = I`` and the
        mixing as in :meth:`ttlqg.DisturbanceModel.to_statespace`.

        Parameters
        ----------
        dt : float
            Frame interval in seconds.
        noise : {"constant", "photon"}, optional
            The measurement noise's law (:data:`NOISE_LAWS`).

        Returns
        -------
        StateSpace
            Undelayed, with ``fs = 1 / dt``; close a loop on ``.with_delay(d)``.
        """
        dt = check.positive(dt, "dt")
        blocks_A, blocks_W, rows = [], [], []
        for axis in self.axes:
            A_axis, W_axis, c_axis = self._discretise_axis(axis, dt)
            blocks_A.append(A_axis)
            blocks_W.append(W_axis)
            rows.append(c_axis)
        A = scipy.linalg.block_diag(*blocks_A)
        W = scipy.linalg.block_diag(*blocks_W)
        C = scipy.linalg.block_diag(*(row[None, :] for row in rows))
        n_axes = len(self.axes)
        V = np.diag([self.noise_variance(i, dt, noise) for i in range(n_axes)])
        if self.mixing is not None:
            M = np.array(self.mixing)
            C, V = M @ C, M @ V @ M.T
        W = 0.5 * (W + W.T)
        return StateSpace(A, np.zeros((A.shape[0], n_axes)), C, np.eye(n_axes), W, V, fs=1.0 / dt)

    def _discretise_axis(self, axis: ContinuousAxis, dt: float) -> tuple[NDArray, NDArray, NDArray]:
        generator = self.generator(axis)
        if generator is None:  # pure noise: one zero-variance placeholder state keeps the shapes valid
            return np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1)
        F, Qc, row = generator
        A, W = self.frame_matrices(*van_loan(F, Qc, dt), dt)
        return A, W, row

    def generator(self, axis: ContinuousAxis) -> tuple[NDArray, NDArray, NDArray] | None:
        """An axis's generator, noise intensity and measurement row, as its frames see it; None for noise alone.

        For ``sampling="point"`` the components' realisations side by side. For
        ``"exposure"`` one more state, ``z' = h x`` (the output's integral over the frame,
        zero at its start), whose average ``z / dt`` the measurement reads:
        :meth:`frame_matrices` turns the interval's transition into the frame's.

        Parameters
        ----------
        axis : ContinuousAxis
            One of :attr:`axes`.

        Returns
        -------
        tuple of ndarray or None
            ``(F, Qc, row)``: 1/s, state units squared per second, and the row ``C`` of the
            frame's state.
        """
        F_parts, G_parts, h_parts = [], [], []
        for component in axis.components:
            F, G, h = component.realisation(1.0 / self.fs)
            if F.size:
                F_parts.append(F)
                G_parts.append(G)
                h_parts.append(h)
        if not F_parts:
            return None
        F = scipy.linalg.block_diag(*F_parts)
        G = scipy.linalg.block_diag(*G_parts)
        h = np.concatenate(h_parts)
        if self.sampling == "point":
            return F, G @ G.T, h
        n = F.shape[0]
        augmented = np.zeros((n + 1, n + 1))
        augmented[:n, :n] = F
        augmented[n, :n] = h
        noise = np.zeros((n + 1, n + 1))
        noise[:n, :n] = G @ G.T
        row = np.zeros(n + 1)
        row[n] = 1.0
        return augmented, noise, row

    def frame_matrices(self, Phi: NDArray, Q: NDArray, dt: float) -> tuple[NDArray, NDArray]:
        """The frame's ``(A, W)`` from the generator's transition and noise over ``dt`` (:meth:`generator`).

        With exposure averaging the integral state becomes the frame's average, which depends
        on the state at the frame's start only; with point sampling they are returned as given.
        """
        if self.sampling == "point":
            return Phi, Q
        n = Phi.shape[0] - 1
        A = np.zeros_like(Phi)
        A[:n, :n] = Phi[:n, :n]
        A[n, :n] = Phi[n, :n] / dt
        scale = np.ones(n + 1)
        scale[n] = 1.0 / dt
        return A, Q * np.outer(scale, scale)

    def at_rate(self, fs: float, *, noise: str = "constant") -> DisturbanceModel:
        """The paper's discrete model at another frame rate (module docstring).

        Parameters
        ----------
        fs : float
            The new frame rate in Hz.
        noise : {"constant", "photon"}, optional
            The measurement noise's law (:data:`NOISE_LAWS`). Default ``"constant"``.

        Returns
        -------
        DisturbanceModel
            At ``fs``: the source model itself when ``fs`` is its own rate; else its
            components with the same continuous poles, sigmas matched to the exact
            sampled autocovariance, no fit statistics or standard errors (they belong to
            the data the source was fitted to), and ``config["resampled_from"]`` saying
            where it came from.
        """
        fs = check.positive(fs, "fs")
        law = _check_noise(noise)
        if math.isclose(fs, self.fs, rel_tol=1e-12) and law == "constant":
            return self.source
        period = 1.0 / fs
        axes = []
        for index, (axis, original) in enumerate(zip(self.axes, self.source.axes, strict=True)):
            # Each continuous component stands for the source component of the same place
            # (atmosphere first, then the vibrations in order): the new values replace its
            # fields, so the model keeps its own types (no fit statistics, no standard errors).
            sources = ([original.atmosphere] if original.atmosphere is not None else []) + list(original.vibrations)
            pairs = [(c, o) for c, o in zip(axis.components, sources, strict=True) if c.blocks]
            forms = []  # per component: its AR coefficients at the new rate, and (frequency, damping) for a line
            for component, _ in pairs:
                roots = np.exp(np.array(component.poles) * period)
                if component.kind == "vibration":
                    frequency, damping = _oscillator(roots, fs)
                    forms.append((np.array(vibration_coefficients(frequency, damping, fs)), (frequency, damping)))
                else:
                    forms.append((-np.real(np.poly(roots))[1:], None))
            variances, white = _project_axis(
                [c for c, _ in pairs], [f[0] for f in forms], self.noise_variance(index, period, law), period,
                self.sampling,
            )  # fmt: skip
            atmosphere, vibrations = None, []
            # Every component is kept, a zero sigma where the new frame sees nothing of it (a line
            # at a null of the exposure's average): the model's components stay the source's.
            for (_, before), (coefficients, line), variance in zip(pairs, forms, variances, strict=True):
                sigma = math.sqrt(max(float(variance), 0.0))
                if line is not None:
                    vibrations.append(replace(before, frequency=line[0], damping=line[1], sigma=sigma,
                                              frequency_stderr=None, damping_stderr=None, sigma_stderr=None,
                                              damping_determined=True))  # fmt: skip
                else:
                    atmosphere = replace(before, coefficients=tuple(float(a) for a in coefficients), sigma=sigma,
                                         coefficients_stderr=None, sigma_stderr=None)  # fmt: skip
            axes.append(
                replace(
                    original,
                    atmosphere=atmosphere,
                    vibrations=tuple(vibrations),
                    noise_sigma=math.sqrt(white),
                    noise_sigma_stderr=None,
                    fit=None,
                    residual=None,
                )
            )
        config = {
            **self.source.config,
            "resampled_from": {"fs": self.fs, "sampling": self.sampling, "noise": law},
        }
        return replace(self.source, axes=tuple(axes), fs=fs, config=config)


def van_loan(F: NDArray, Qc: NDArray, dt: float) -> tuple[NDArray, NDArray]:
    r"""The exact discrete transition and process-noise covariance of ``dx = F x dt + dw`` over ``dt``.

    .. math::

        \Phi = e^{F\,dt}, \qquad Q = \int_0^{dt} e^{F\tau} Q_c\, e^{F^T\tau}\, d\tau,

    both from one matrix exponential (Van Loan 1978, "Computing integrals involving the
    matrix exponential"): :math:`\exp\begin{bmatrix}-F & Q_c\\ 0 & F^T\end{bmatrix} dt`
    holds :math:`\Phi^T` in its lower right block and :math:`\Phi^{-1} Q` in its upper right.

    Parameters
    ----------
    F : ndarray, shape (n, n)
        Generator (1/s).
    Qc : ndarray, shape (n, n)
        Noise intensity (state units squared per second), symmetric positive semi-definite.
    dt : float
        Interval in seconds.

    Returns
    -------
    Phi, Q : ndarray, shape (n, n)
    """
    F = np.asarray(F, dtype=float)
    n = F.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -F
    big[:n, n:] = Qc
    big[n:, n:] = F.T
    exponential = scipy.linalg.expm(big * dt)
    Phi = exponential[n:, n:].T
    Q = Phi @ exponential[:n, n:]
    return Phi, 0.5 * (Q + Q.T)


def continuous_form(model: DisturbanceModel, sampling: str | None = None) -> ContinuousModel:
    """The continuous-time form of a discrete disturbance model (module docstring).

    Parameters
    ----------
    model : DisturbanceModel
        The discrete model, at the rate it was identified at.
    sampling : {"exposure", "point"}, optional
        What a frame measured; default the model's own (``model.sampling``).

    Returns
    -------
    ContinuousModel

    Raises
    ------
    ParameterError
        An axis with a residual (an AR model of the innovations at one rate, with no
        continuous-time form), or an AR atmosphere with repeated roots.
    """
    law = model.sampling if sampling is None else _check_sampling(sampling)
    period = 1.0 / model.fs
    axes = []
    for index, axis in enumerate(model.axes):
        if axis.residual is not None:
            raise ParameterError(
                f"axis {axis.name or index} has a residual (an AR({axis.residual.order}) model of its innovations "
                f"at {model.fs:g} Hz), which has no continuous-time form: identify at the loop's rate, or with "
                "escalate=False for a model of lines and atmosphere alone"
            )
        components = []
        for kind, (coefficients, sigma) in _components(axis, model.fs):
            components.append(_embed(kind, coefficients, sigma, period, law, f"axis {axis.name or index}"))
        white = axis.noise_sigma**2 + sum(c.white for c in components)
        axes.append(ContinuousAxis(axis.name, tuple(components), max(white, 0.0), white < 0.0))
    return ContinuousModel(tuple(axes), model.fs, law, model.mixing, model.units, model)


def _components(axis: AxisModel, fs: float) -> list[tuple[str, tuple[NDArray, float]]]:
    kinds = (["atmosphere"] if axis.atmosphere is not None else []) + ["vibration"] * len(axis.vibrations)
    return list(zip(kinds, axis.ar_components(fs), strict=True))


def _check_sampling(sampling: str) -> str:
    if sampling not in SAMPLING_LAWS:
        raise ParameterError(f"sampling must be one of {list(SAMPLING_LAWS)}, got {sampling!r}")
    return sampling


def _check_noise(noise: str) -> str:
    if noise not in NOISE_LAWS:
        raise ParameterError(f"noise must be one of {list(NOISE_LAWS)}, got {noise!r}")
    return noise


def _ar_autocovariance(coefficients: NDArray, sigma: float, n_lags: int) -> NDArray:
    """Autocovariance of an AR process at lags ``0 .. n_lags - 1`` (its companion state's Lyapunov solution)."""
    component = ar_component(coefficients, sigma)
    P = component.stationary_covariance()
    p = coefficients.size
    out = np.empty(n_lags)
    out[: min(p, n_lags)] = P[0, : min(p, n_lags)]  # the companion state is [x_k, ..., x_{k-p+1}]
    for k in range(p, n_lags):
        out[k] = float(np.dot(coefficients, out[k - p : k][::-1]))
    return out


def _gains(u: NDArray) -> tuple[NDArray, NDArray]:
    """``g(u) = (2 cosh u - 2) / u^2`` and ``g0(u) = 2 (e^u - 1 - u) / u^2``, with their series near 0."""
    u = np.asarray(u, dtype=complex)
    small = np.abs(u) < 1e-4
    safe = np.where(small, 1.0, u)
    g = np.where(small, 1.0 + u**2 / 12.0, (2.0 * np.cosh(safe) - 2.0) / safe**2)
    g0 = np.where(small, 1.0 + u / 3.0 + u**2 / 12.0, 2.0 * (np.expm1(safe) - safe) / safe**2)
    return g, g0


def _sampled_weights(u: NDArray, coefficients: NDArray, sampling: str) -> tuple[NDArray, NDArray]:
    """What multiplies ``e^{u k}`` in the sampled autocovariance for ``k >= 1``, and what makes lag 0."""
    if sampling == "point":
        return coefficients, coefficients
    g, g0 = _gains(u)
    return coefficients * g, coefficients * g0


def _sampled(poles: NDArray, coefficients: NDArray, period: float, n_lags: int, sampling: str) -> NDArray:
    """Autocovariance at lags ``0 .. n_lags - 1`` of ``sum c_i exp(s_i |tau|)`` as sampled (module docstring)."""
    k = np.arange(n_lags)
    u = poles * period
    weights, zero = _sampled_weights(u, coefficients, sampling)
    values = (weights[None, :] * np.exp(np.outer(k, u))).sum(axis=1).real
    values[0] = float(np.sum(zero).real)
    return values


def _continuous_poles(roots: NDArray, coefficients: NDArray, fs: float) -> tuple[NDArray, NDArray]:
    """Continuous poles (1/s) and sample-matching coefficients of discrete roots; a negative root as a Nyquist pair."""
    poles, weights = [], []
    for p, c in zip(roots, coefficients, strict=True):
        if abs(p.imag) <= 1e-12 * abs(p) and p.real < 0:
            base = math.log(-p.real) * fs
            poles += [complex(base, math.pi * fs), complex(base, -math.pi * fs)]
            weights += [c.real / 2.0 + 0j, c.real / 2.0 + 0j]
        elif abs(p.imag) <= 1e-12 * abs(p):
            poles.append(complex(math.log(p.real) * fs, 0.0))
            weights.append(complex(c.real, 0.0))
        else:
            poles.append(complex(np.log(complex(p))) * fs)
            weights.append(complex(c))
    return np.array(poles), np.array(weights)


def _embed(
    kind: str, coefficients: NDArray, sigma: float, period: float, sampling: str, where: str
) -> ContinuousComponent:
    """One AR component's continuous form (module docstring: the embedding)."""
    a = np.asarray(coefficients, dtype=float)
    while a.size and abs(a[-1]) < 1e-14:
        a = a[:-1]
    p = a.size
    if p == 0 or sigma == 0.0:  # white, or nothing
        return ContinuousComponent(kind, (), True, 0.0, float(sigma**2))
    roots = np.roots(np.concatenate([[1.0], -a])).astype(complex)
    # A real polynomial's double root comes back from np.roots as a pair a rounding off the axis: real.
    roots = _separate(np.where(np.abs(roots.imag) <= 1e-6 * np.abs(roots), roots.real + 0j, roots))
    if np.max(np.abs(roots)) >= 1.0:
        raise ParameterError(
            f"{where}: the {kind} is not stationary (an AR root of modulus {np.max(np.abs(roots)):.6g} >= 1): "
            "a process with infinite variance has no continuous-time form"
        )
    fs = 1.0 / period
    decay = min(-math.log(max(abs(r), 1e-300)) for r in roots)  # per frame
    n_lags = int(np.clip(np.ceil(4.0 / max(decay, 1e-12)), 2 * p + 2, MAX_FIT_LAGS))
    target = _ar_autocovariance(a, sigma, max(n_lags, p))
    vandermonde = roots[None, :] ** np.arange(p)[:, None]
    discrete = np.linalg.solve(vandermonde, target[:p].astype(complex))
    keep = np.abs(roots) >= _SMALL_ROOT
    white = float(np.sum(discrete[~keep]).real)  # white within rounding after one lag
    poles, weights = _continuous_poles(roots[keep], discrete[keep], fs)
    if sampling == "exposure":
        g, g0 = _gains(poles * period)
        weights = weights / g
        white += float(np.sum(discrete[keep]).real - np.sum(weights * g0).real)
    if not _valid(poles * period, weights):
        return _fallback(kind, poles, target[:n_lags], period, sampling)
    block = _Block(tuple(poles), tuple(weights))
    first = 1 if sampling == "exposure" else 0
    sampled = _sampled(poles, weights, period, n_lags, sampling)
    mismatch = float(np.max(np.abs(sampled[first:] - target[first:n_lags])) / target[0])
    return ContinuousComponent(kind, (block,), mismatch <= EXACT_TOLERANCE, mismatch, white)


def _separate(roots: NDArray) -> NDArray:
    """The roots, a repeated one spread by a relative :data:`REPEATED_ROOT_SPREAD`.

    A sum of exponentials has one term per distinct root: a double root's ``k p^k`` term
    is two close roots' difference, exact to the spread (in the component's mismatch).
    """
    out = roots.copy()
    for i in range(out.size):
        for j in range(i):
            if abs(out[i] - out[j]) < REPEATED_ROOT_SPREAD * max(abs(out[j]), 1e-300):
                # Spread along the radius: real roots stay real, and a repeated pair's two
                # members are spread alike (each is the other's conjugate's twin).
                out[i] *= math.exp(REPEATED_ROOT_SPREAD)
                out[j] *= math.exp(-REPEATED_ROOT_SPREAD)
    return out


def _spectrum_numerator(u: NDArray, c: NDArray) -> NDArray:
    """Coefficients (highest power first) of ``N(x)``, ``S(w) = N(w^2) / prod_i (u_i^2 + w^2)``, in frame units."""
    numerator = np.zeros(1, dtype=complex)
    for i in range(u.size):
        term = np.array([-2.0 * u[i] * c[i]], dtype=complex)
        for j in range(u.size):
            if j != i:
                term = np.polymul(term, [1.0, u[j] ** 2])
        numerator = np.polyadd(numerator, term)
    return numerator


def _real_numerator(u: NDArray, c: NDArray) -> NDArray | None:
    """``N`` of :func:`_spectrum_numerator`, real, its terms that cancelled to rounding set to zero.

    None when it is not real to rounding (coefficients that are not a conjugate-closed set).
    """
    numerator = _spectrum_numerator(u, c)
    scale = float(np.max(np.abs(numerator)))
    if scale == 0.0 or np.max(np.abs(numerator.imag)) > 1e-8 * scale:
        return None
    real = numerator.real / scale
    real[np.abs(real) <= 1e-12] = 0.0  # cancelled to rounding: a zero at x = 0 stays exactly there
    return real[np.argmax(real != 0.0) :] * scale


def _valid(u: NDArray, c: NDArray) -> bool:
    """Whether ``sum c_i exp(u_i |t|)`` is an autocovariance: its spectrum positive at every frequency (frame units).

    The spectrum is ``N(w^2) / prod_i (u_i^2 + w^2)`` with a positive denominator, so it is
    positive exactly when ``N`` has a positive leading coefficient and no root on the
    positive real axis. A root there is a sign change or a spectral null: both are left
    to the fallback of separate modes.
    """
    real = _real_numerator(u, c)
    if real is None:
        return False
    if real[0] <= 0:
        return False
    roots = np.roots(real) if real.size > 1 else np.zeros(0)
    return not any(abs(r.imag) <= 1e-9 * max(abs(r), 1.0) and r.real > 0 for r in roots)


def _fallback(kind: str, poles: NDArray, target: NDArray, period: float, sampling: str) -> ContinuousComponent:
    """The non-negative combination of valid damped modes of these poles closest to the sampled target."""
    basis: list[_Block] = []
    for s in poles:
        if abs(s.imag) <= 1e-12 * abs(s):
            basis.append(_Block((s,), (1.0 + 0j,)))
        elif s.imag > 0:
            kappa = -s.real / s.imag
            for sign in (-1.0, 1.0):  # the oscillator's position (-), velocity (+), each of unit variance
                c = (1.0 + sign * 1j * kappa) / 2.0
                basis.append(_Block((s, s.conjugate()), (c, c.conjugate())))
    n_lags = target.size
    first = 1 if sampling == "exposure" else 0  # with averaging, lag 0 is left to the white noise
    columns = np.column_stack(
        [_sampled(np.array(b.poles), np.array(b.coefficients), period, n_lags, sampling) for b in basis]
    )
    weights, _ = scipy.optimize.nnls(columns[first:], target[first:])
    fitted = columns @ weights
    mismatch = float(np.max(np.abs(fitted[first:] - target[first:])) / target[0])
    blocks = tuple(
        _Block(b.poles, tuple(w * c for c in b.coefficients)) for b, w in zip(basis, weights, strict=True) if w > 0
    )
    return ContinuousComponent(kind, blocks, False, mismatch, float(target[0] - fitted[0]))


def _realise(block: _Block, period: float) -> tuple[NDArray, NDArray, NDArray]:
    """The CARMA realisation of one valid block: minimum-phase spectral factor, real modal form (module docstring)."""
    u = np.array(block.poles) * period  # frame units: well-scaled polynomials
    c = np.array(block.coefficients)
    numerator = _real_numerator(u, c)
    if numerator is None:  # pragma: no cover - blocks are made valid (real) before they are realised
        raise ParameterError("an autocovariance block is not real: no realisation")
    lead = numerator[0]
    zeros = -np.sqrt(-np.roots(numerator).astype(complex)) if numerator.size > 1 else np.zeros(0)
    residues = []
    for i, ui in enumerate(u):
        value = math.sqrt(max(lead, 0.0)) * np.prod(ui - zeros) if zeros.size else math.sqrt(max(lead, 0.0))
        others = np.prod([ui - uj for j, uj in enumerate(u) if j != i]) if u.size > 1 else 1.0
        residues.append(value / others)
    # Real modal form: a real pole is one state; a pair (u, conj u) is (Re z, Im z) of dz = u z dt + dW.
    F_blocks, G_rows, h = [], [], []
    for ui, rho in zip(u, residues, strict=True):
        if abs(ui.imag) <= 1e-12 * abs(ui):
            F_blocks.append(np.array([[ui.real]]))
            G_rows.append([1.0])
            h.append(float(np.real(rho)))
        elif ui.imag > 0:
            F_blocks.append(np.array([[ui.real, -ui.imag], [ui.imag, ui.real]]))
            G_rows += [[1.0], [0.0]]
            h += [2.0 * float(np.real(rho)), -2.0 * float(np.imag(rho))]
    # From frame units to seconds: F / T, and a unit Wiener process in frames is W / sqrt(T) in seconds.
    F = scipy.linalg.block_diag(*F_blocks) / period
    G = np.array(G_rows) / math.sqrt(period)
    return F, G, np.array(h)


def _oscillator(roots: NDArray, fs: float) -> tuple[float, float]:
    """Frequency (Hz) and damping of the AR(2) vibration with these sampled roots (aliased into the band)."""
    root = roots[np.argmax(np.abs(roots.imag))]
    log_radius = math.log(abs(root))
    angle = float(np.clip(abs(np.angle(root)), 1e-9, math.pi - 1e-9))
    x = math.hypot(log_radius, angle)  # 2 pi f / fs
    return x * fs / (2.0 * math.pi), -log_radius / x


def _project_axis(
    components: list[ContinuousComponent], forms: list[NDArray], noise: float, period: float, sampling: str
) -> tuple[NDArray, float]:
    """Driving variances of the AR forms and the white variance whose spectrum best matches the exact one.

    The exact spectrum at ``period`` is the sampled spectrum of every component plus the
    noise; the paper's form with these AR coefficients is linear in the variances, which
    are chosen non-negative to minimise the squared relative error over frequency (the
    second-order expansion of the Whittle divergence, the likelihood's own measure of a
    spectral misfit), on a grid that resolves every line. At the identification rate of
    an exact embedding this returns the model's own values.
    """
    omega = _grid(forms, components, period)
    weight = np.sqrt(np.gradient(omega))
    z = np.exp(-1j * omega)
    exact = np.full(omega.size, noise)
    for component in components:
        exact += _sampled_spectrum(component, period, sampling, z)
    columns = [1.0 / np.abs(np.polyval(np.concatenate([[1.0], -a])[::-1], z)) ** 2 for a in forms]
    columns.append(np.ones(omega.size))
    matrix = np.column_stack(columns) * (weight / exact)[:, None]
    solution, _ = scipy.optimize.nnls(matrix, weight)
    return solution[:-1], float(solution[-1])


def _sampled_spectrum(component: ContinuousComponent, period: float, sampling: str, z: NDArray) -> NDArray:
    """Two-sided spectrum (variance per frame per radian / 2 pi) of the sampled component at ``z = e^{-i w}``."""
    total = np.zeros(z.size)
    for block in component.blocks:
        poles, c = np.array(block.poles), np.array(block.coefficients)
        u = poles * period
        weights, zero = _sampled_weights(u, c, sampling)
        q = np.exp(u)
        tail = (weights[None, :] * q[None, :] * z[:, None] / (1.0 - q[None, :] * z[:, None])).sum(axis=1)
        total += float(np.sum(zero).real) + 2.0 * tail.real
    return np.maximum(total, 0.0)


def _grid(forms: list[NDArray], components: list[ContinuousComponent], period: float) -> NDArray:
    """Frequencies (rad per frame) on [0, pi]: a uniform grid and a dense one across every sampled line."""
    parts = [np.linspace(0.0, math.pi, 2049)]
    for component in components:
        for s in component.poles:
            q = np.exp(s * period)
            width = max(-math.log(max(abs(q), 1e-300)), 1e-7)  # half-power half-width, rad per frame
            centre = abs(np.angle(q))
            parts.append(np.clip(centre + width * np.linspace(-20.0, 20.0, 201), 0.0, math.pi))
    return np.unique(np.concatenate(parts))
