"""Adversarial open-loop telemetry: the spectra that broke the identification elsewhere.

Each generator returns ``(series, fs)`` with two independent axes, seeded. Shapes that
no component of the model has (power laws, drifting lines) are drawn by shaping white
noise in the Fourier domain; the rest are simulated from state-space components.

- ``midband_minimum``: a steep atmosphere and a noise floor that *rises* towards
  Nyquist, so the level measured above fs/3 exceeds the PSD over most of the band
  (what collapsed the atmosphere's sigma on another Keck night).
- ``steep_low``: f^-3 and f^-4 power laws over white noise.
- ``lines_in_noise_band``: vibrations above fs/3, where the noise is measured.
- ``broad_humps``: heavily damped vibrations (damping 0.15-0.3).
- ``one_over_f``: 1/f noise over white noise.
- ``drifting_vibration``: a line whose frequency wanders by +-1.5 Hz over the record.
- ``short_record``: 5 s at 917 Hz, as on a small on-sky AO system.
- ``coupled_axes``: vibrations along directions between tip and tilt (35 degrees), so
  one process shows on both axes, as on a SEAL run (the only generator whose axes are
  not independent).

And apart from the family, ``crowded_spectrum`` (issue 26): a short on-sky record (5-8 s
at 900 Hz-1 kHz) whose spectrum is crowded with lines no Welch bin resolves, the kind on
which the model class falls short of the best linear predictor; the honest floor and the
long-memory predictor are checked on it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

import ttlqg as tt


def _shaped(psd: Callable[[np.ndarray], np.ndarray], n: int, fs: float, rng: np.random.Generator) -> np.ndarray:
    """A Gaussian series of length ``n`` whose spectrum is ``psd(f)`` (one-sided, units^2/Hz)."""
    freqs = np.fft.rfftfreq(n, 1 / fs)
    shape = np.zeros_like(freqs)
    shape[1:] = np.sqrt(psd(freqs[1:]) * fs / 2)
    spectrum = (rng.standard_normal(freqs.size) + 1j * rng.standard_normal(freqs.size)) / np.sqrt(2)
    return np.fft.irfft(spectrum * shape * np.sqrt(n), n)


def _simulated(axes: list[list[tt.StateSpace]], noise: list[float], fs: float, n: int, seed: int) -> np.ndarray:
    model = tt.disturbance_model(axes, noise, fs=fs)
    return tt.simulate(model.with_delay(1), {"ol": tt.OpenLoop(len(axes))}, n, seed=seed)["ol"].residuals


def midband_minimum(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    columns = []
    for axis in range(2):
        smooth = _simulated([[tt.ar_component([1.99 - 0.01 * axis, -0.9901], 0.002)]], [0.0], fs, n, seed + axis)[:, 0]
        white = rng.standard_normal(n + 1) * 0.02
        rising = white[1:] - 0.8 * white[:-1]  # MA(1): its PSD grows towards Nyquist
        columns.append(smooth + rising)
    return np.column_stack(columns), fs


def steep_low(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    columns = []
    for exponent in (3.0, 4.0):
        law = _shaped(lambda f, e=exponent: 1e-3 / (1 + (f / 0.2) ** e), n, fs, rng)  # corner at 0.2 Hz
        columns.append(law + 0.01 * rng.standard_normal(n))
    return np.column_stack(columns), fs


def lines_in_noise_band(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    axes = []
    for axis in range(2):
        axes.append(
            [
                tt.ar_component([1.8, -0.81], 0.003),
                tt.vibration_component(20.0 + axis, 0.005, 0.004, fs),
                tt.vibration_component(0.38 * fs, 0.002, 0.01, fs),
                tt.vibration_component(0.45 * fs + 3 * axis, 0.001, 0.008, fs),
            ]
        )
    return _simulated(axes, [0.02, 0.02], fs, int(seconds * fs), seed), fs


def broad_humps(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    axes = []
    for axis in range(2):
        axes.append(
            [
                tt.ar_component([1.9, -0.9025], 0.001),
                tt.vibration_component(8.0 + axis, 0.3, 0.01, fs),
                tt.vibration_component(40.0 + 2 * axis, 0.15, 0.01, fs),
            ]
        )
    return _simulated(axes, [0.01, 0.01], fs, int(seconds * fs), seed), fs


def one_over_f(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    columns = [_shaped(lambda f: 1e-4 / f, n, fs, rng) + 0.005 * rng.standard_normal(n) for _ in range(2)]
    return np.column_stack(columns), fs


def drifting_vibration(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    t = np.arange(n) / fs
    background = _simulated([[tt.ar_component([1.8, -0.81], 0.002)]] * 2, [0.01, 0.01], fs, n, seed)
    columns = []
    for axis in range(2):
        frequency = 20.0 + 5 * axis + 1.5 * np.sin(2 * np.pi * t / seconds + rng.uniform(0, 2 * np.pi))
        phase = 2 * np.pi * np.cumsum(frequency) / fs
        columns.append(background[:, axis] + 0.02 * np.sin(phase))
    return np.column_stack(columns), fs


def short_record(seed: int = 0, seconds: float = 5.0, fs: float = 917.0) -> tuple[np.ndarray, float]:
    axes = []
    for axis in range(2):
        axes.append(
            [
                tt.ar_component([1.85, -0.86], 0.004),
                tt.vibration_component(29.0 + 4 * axis, 0.01, 0.005, fs),
                tt.vibration_component(120.0 + 7 * axis, 0.004, 0.003, fs),
            ]
        )
    return _simulated(axes, [0.01, 0.012], fs, int(seconds * fs), seed), fs


def coupled_axes(seed: int = 0, seconds: float = 60.0, fs: float = 1000.0) -> tuple[np.ndarray, float]:
    angle = np.deg2rad(35.0)
    mixing = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    axes = [
        [tt.ar_component([1.9, -0.9025], 0.003), tt.vibration_component(23.0, 0.004, 0.02, fs)],
        [tt.ar_component([1.8, -0.81], 0.002), tt.vibration_component(61.0, 0.003, 0.01, fs)],
    ]
    independent = _simulated(axes, [0.01, 0.01], fs, int(seconds * fs), seed)
    return independent @ mixing.T, fs  # y = M z per sample


def crowded_spectrum(
    seed: int = 0, seconds: float | None = None, fs: float | None = None
) -> tuple[np.ndarray, float]:
    """A short record with a crowded spectrum, its traits drawn from ``seed``.

    Each axis: a von Karman-like atmosphere (corner 0.5-3 Hz); the mains fundamental (50
    or 60 Hz, the same on both axes) and its next 2-4 harmonics; a pair of lines 3-5 Hz
    apart between 100 and 250 Hz; more lines up to 8-15 in all; a broad hump in the upper
    band; white noise of 1e-4 to 1e-1 of the signal's RMS. The lines are sinusoids whose
    phase wanders as a random walk (a Lorentzian line 0.02-0.3 Hz wide, narrower than a
    Welch bin of the record), not damped oscillators: the shape the model's components
    only approximate.
    """
    rng = np.random.default_rng(seed)
    fs = float(rng.uniform(900.0, 1000.0)) if fs is None else fs
    seconds = float(rng.uniform(5.0, 8.0)) if seconds is None else seconds
    n = int(seconds * fs)
    t = np.arange(n) / fs
    mains = float(rng.choice([50.0, 60.0]))
    harmonics = int(rng.integers(3, 6))
    columns = []
    for _ in range(2):
        corner = rng.uniform(0.5, 3.0)
        signal = _shaped(lambda f, c=corner: 1.0 / (1 + (f / c) ** (11 / 3)), n, fs, rng)
        signal /= signal.std()
        centre, gap = rng.uniform(100.0, 250.0), rng.uniform(3.0, 5.0)
        lines = [mains * k for k in range(1, harmonics + 1) if mains * k < 0.45 * fs] + [centre, centre + gap]
        total = int(rng.integers(8, 16))
        while len(lines) < total:
            lines.append(float(rng.uniform(10.0, 0.45 * fs)))
        for frequency in lines:
            width = rng.uniform(0.02, 0.3)  # Hz, full width at half maximum
            wander = np.cumsum(rng.standard_normal(n)) * np.sqrt(2 * np.pi * width / fs)
            amplitude = 10 ** rng.uniform(np.log10(0.03), np.log10(0.3))
            signal += amplitude * np.cos(2 * np.pi * frequency * t + rng.uniform(0, 2 * np.pi) + wander)
        hump_centre, hump_width = rng.uniform(0.3, 0.42) * fs, rng.uniform(20.0, 50.0)
        hump = _shaped(lambda f, c=hump_centre, w=hump_width: np.exp(-0.5 * ((f - c) / w) ** 2), n, fs, rng)
        signal += 0.1 * hump / hump.std()
        signal += 10 ** rng.uniform(-4.0, -1.0) * signal.std() * rng.standard_normal(n)
        columns.append(signal)
    return np.column_stack(columns), fs


FAMILY: dict[str, Callable[..., tuple[np.ndarray, float]]] = {
    "midband_minimum": midband_minimum,
    "steep_low": steep_low,
    "lines_in_noise_band": lines_in_noise_band,
    "broad_humps": broad_humps,
    "one_over_f": one_over_f,
    "drifting_vibration": drifting_vibration,
    "short_record": short_record,
    "coupled_axes": coupled_axes,
}
"""Every generator by name."""
