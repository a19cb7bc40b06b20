"""Does the simulated bench keep up on this machine? Its frame cost, measured, against its budget.

A real-time frame ``k`` is computed from the mirror's shape at its exposure start and
must be ready ``exposure + readout_time`` later; the next frame's image-independent
noise is drawn in what is left of the period. So the bench keeps up when, measured warm
on this machine,

* the frame (image and its shot noise) fits ``headroom * (exposure + readout_time)``, and
* the frame plus the next frame's noise draw fits ``headroom * period``,

at the 99th percentile. ``headroom`` (default 0.75) is what the host's jitter needs: on a
shared 2-core VM a frame computed right after the process lost its core takes 20-80% longer
than a warm one.

Where and how a cost is measured decides whether it says anything about the run. A bench
process runs its frames at a real-time priority, one frame a period, sleeping between
them; measured at normal priority with CPU-bound work beside it, the same frames took
up to 50 times their median (p99 4.1 ms against 0.08 ms at 1 kHz, a scheduler slice of
the competitor's), and the run was refused although at its priority it kept up. So the
budget is judged on a measurement made as the bench runs (:func:`measure_frame_cost`
with ``paced=True`` after the process has its priority and CPU; :func:`fit_bench` with
the ``measure`` of a :class:`~ttlqg.optics.CostProbe`) and on its *steady* 99th
percentile: the median of the 99th percentiles of :data:`STEADY_BLOCKS` consecutive
blocks of frames, which one transient stall lifts in one block only, while a cost the
bench pays every frame lifts them all.

:func:`fit_bench` walks a small ladder of configurations (:func:`bench_ladder`: the
requested bench, then smaller detectors with the same optics in units of lambda/D, then
the same sizes with the quadratic image model) and returns the largest that fits, with
every measurement it made, so the choice can be recorded and reported.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import TtlqgError
from .config import BenchConfig

__all__ = [
    "BenchTooSlowError",
    "FrameCost",
    "BenchChoice",
    "DEFAULT_HEADROOM",
    "measure_frame_cost",
    "warm_up",
    "budget_shortfall",
    "bench_ladder",
    "fit_bench",
    "resized",
    "steady_p99",
    "suggest",
]

DEFAULT_HEADROOM = 0.75
STEADY_BLOCKS = 5
"""Consecutive blocks of timed frames whose 99th percentiles' median is the steady cost."""
MEASURE_SECONDS = 1.0
"""Seconds of frames a paced measurement times by default (50 to 1000 frames)."""
LADDER_SIZES = ((60, 320), (45, 240), (30, 160), (24, 128), (16, 64))
"""(pupil pixels, detector pixels) of the validated benches, largest first (5.4 px per lambda/D)."""


class BenchTooSlowError(TtlqgError, RuntimeError):
    """The simulated bench cannot produce its frames in time on this machine."""


@dataclass(frozen=True)
class FrameCost:
    """A bench's frame cost measured warm on this machine, in seconds.

    Attributes
    ----------
    frame_p50, frame_p99, frame_max : float
        One frame: mirror, image and the image-dependent shot noise.
    noise_p99 : float
        The next frame's image-independent noise, drawn while the bench is idle.
    n_frames : int
        Frames timed.
    sampler : str
        The bench's shot-noise sampler (``"compiled"`` or ``"numpy"``,
        :mod:`ttlqg.optics.photons`); empty when not known.
    frame_steady, noise_steady : float
        The steady 99th percentiles (module docstring): what the budget is judged on;
        0 when not measured (a cost from before they were), and the plain 99th
        percentiles then stand in.
    where : str
        How it was measured (process, scheduling, pacing); empty when not said.
    """

    frame_p50: float
    frame_p99: float
    frame_max: float
    noise_p99: float
    n_frames: int
    sampler: str = ""
    frame_steady: float = 0.0
    noise_steady: float = 0.0
    where: str = ""

    @property
    def budget_frame(self) -> float:
        """The frame cost the budget is judged on (s): the steady p99, or the p99 where it was not measured."""
        return self.frame_steady if self.frame_steady > 0 else self.frame_p99

    @property
    def budget_statistic(self) -> str:
        """Which statistic :attr:`budget_frame` is, for messages: ``"steady p99"`` or ``"p99"``."""
        return "steady p99" if self.frame_steady > 0 else "p99"

    @property
    def budget_noise(self) -> float:
        """The noise draw's cost the budget is judged on (s), as :attr:`budget_frame`."""
        return self.noise_steady if self.noise_steady > 0 else self.noise_p99

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FrameCost:
        """Build from :meth:`to_dict` output."""
        return cls(float(data["frame_p50"]), float(data["frame_p99"]), float(data["frame_max"]),
                   float(data["noise_p99"]), int(data["n_frames"]), str(data.get("sampler", "")),
                   float(data.get("frame_steady", 0.0)), float(data.get("noise_steady", 0.0)),
                   str(data.get("where", "")))  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "frame_p50": self.frame_p50,
            "frame_p99": self.frame_p99,
            "frame_max": self.frame_max,
            "noise_p99": self.noise_p99,
            "n_frames": self.n_frames,
            "sampler": self.sampler,
            "frame_steady": self.frame_steady,
            "noise_steady": self.noise_steady,
            "where": self.where,
        }


def steady_p99(values: NDArray, blocks: int = STEADY_BLOCKS) -> float:
    """The median of the 99th percentiles of ``blocks`` consecutive blocks of ``values`` (module docstring).

    Parameters
    ----------
    values : ndarray
        Per-frame costs in time order.
    blocks : int, optional
        Blocks; fewer than 5 values a block make it the plain 99th percentile.
    """
    values = np.asarray(values, dtype=float)
    if values.size < 5 * blocks:
        return float(np.percentile(values, 99))
    return float(np.median([np.percentile(block, 99) for block in np.array_split(values, blocks)]))


def warm_up(bench: Any, frames: int = 5) -> None:
    """Compute ``frames`` untimed frames (FFT plans, compiled kernels, caches), then restart the bench's clock.

    Parameters
    ----------
    bench : SimulatedBench
        The bench.
    frames : int, optional
        Frames computed (and their noise drawn).
    """
    for _ in range(frames):
        bench.prepare_noise()
        bench.get_frame()
    bench.restart()


def measure_frame_cost(
    bench: Any, n_frames: int | None = None, warm_frames: int = 5, *, paced: bool = False, where: str = ""
) -> FrameCost:
    """Time ``n_frames`` frames of a :class:`~ttlqg.optics.SimulatedBench`, then restart its clock.

    Parameters
    ----------
    bench : SimulatedBench
        The bench (its mirror as it is; its clock and mirror lag are restarted after).
    n_frames : int, optional
        Frames timed, after ``warm_frames`` untimed ones (FFT plans, caches). Default:
        half a second of frames at the bench's rate, 40 to 400 (``paced``:
        :data:`MEASURE_SECONDS` of them, 50 to 1000), so that the 99th percentile is a
        percentile and not one host stall among a few dozen frames.
    warm_frames : int, optional
        Untimed frames first.
    paced : bool, optional
        Start each timed frame on the frame grid, sleeping between frames as a bench
        process does (its caches as cold as in a run, and no stretch without a sleep that
        a real-time priority's runaway guard, :mod:`ttlqg._priority`, would end). A frame
        longer than a period starts on the next boundary a sleep away. Default False:
        back to back, as fast as the machine goes.
    where : str, optional
        How the measurement was made, kept in :attr:`FrameCost.where`.

    Returns
    -------
    FrameCost

    Notes
    -----
    Timed with one BLAS thread, as the bench process runs (:class:`~ttlqg.optics.SharedBench`):
    the image's matrix products would otherwise borrow the control loop's core.
    """
    from threadpoolctl import threadpool_limits

    from .._deadline import sleep_then_spin, spin_margin_ns

    rate = float(bench.config.frame_rate)
    if n_frames is None:
        seconds, fewest, most = (MEASURE_SECONDS, 50, 1000) if paced else (0.5, 40, 400)
        n_frames = int(np.clip(round(seconds * rate), fewest, most))
    period = round(1e9 / rate)
    margin = spin_margin_ns(period)  # the bench process's spin before each deadline
    frames, noise = [], []
    with threadpool_limits(1):  # as in the bench process, which has one core
        warm_up(bench, warm_frames)
        boundary = time.monotonic_ns() + period
        for _ in range(n_frames):
            if paced:
                # The next grid boundary at least a sleep away: a process at a real-time
                # priority must block once in a while.
                now = time.monotonic_ns()
                if boundary - now <= margin:
                    boundary += (now + margin - boundary) // period * period + period
                sleep_then_spin(boundary, margin)
                boundary += period
            started = time.perf_counter_ns()
            bench.prepare_noise()
            drawn = time.perf_counter_ns()
            bench.get_frame()
            done = time.perf_counter_ns()
            noise.append(drawn - started)
            frames.append(done - drawn)
    bench.restart()
    frame = np.array(frames) / 1e9
    drawn_s = np.array(noise) / 1e9
    return FrameCost(
        float(np.percentile(frame, 50)),
        float(np.percentile(frame, 99)),
        float(frame.max()),
        float(np.percentile(drawn_s, 99)),
        n_frames,
        str(getattr(bench, "shot_noise_sampler", "")),
        steady_p99(frame),
        steady_p99(drawn_s),
        where or ("paced at the frame rate" if paced else "back to back"),
    )


def budget_shortfall(config: BenchConfig, cost: FrameCost, headroom: float = DEFAULT_HEADROOM) -> str | None:
    """Why ``cost`` does not fit ``config``'s frame timing (module docstring), or None when it fits.

    Parameters
    ----------
    config : BenchConfig
        The bench and its frame timing.
    cost : FrameCost
        Its measured frame cost.
    headroom : float, optional
        Share of the frame period the bench may use (:data:`DEFAULT_HEADROOM`).
    """
    period = 1.0 / config.frame_rate
    critical = config.exposure + config.readout_time
    frame, noise, which = cost.budget_frame, cost.budget_noise, cost.budget_statistic
    if frame > headroom * critical:
        return (
            f"a frame takes {1e3 * frame:.2f} ms ({which}, median {1e3 * cost.frame_p50:.2f} ms) against "
            f"{1e3 * headroom * critical:.2f} ms ({headroom:g} x exposure + read-out)"
        )
    if frame + noise > headroom * period:
        return (
            f"a frame and its noise take {1e3 * (frame + noise):.2f} ms ({which}) against "
            f"{1e3 * headroom * period:.2f} ms ({headroom:g} x the {1e3 * period:g} ms period)"
        )
    return None


def bench_ladder(config: BenchConfig) -> list[BenchConfig]:
    """The benches :func:`fit_bench` tries for ``config``, largest first.

    ``config`` itself, then every smaller size of :data:`LADDER_SIZES` (same optics,
    timing, flux and seed), first with the Fourier image, then the same sizes with the
    quadratic one.

    Parameters
    ----------
    config : BenchConfig
        The bench asked for.
    """
    smaller = [
        replace(config, pupil_pixels=pupil, detector_pixels=detector)
        for pupil, detector in LADDER_SIZES
        if detector < config.detector_pixels
    ]
    fourier = [config, *smaller] if config.fidelity == "fourier" else []
    quadratic = [replace(c, fidelity="quadratic") for c in [config, *smaller]]
    return fourier + quadratic


@dataclass(frozen=True)
class BenchChoice:
    """The bench :func:`fit_bench` chose, and why.

    Attributes
    ----------
    config : BenchConfig
        The chosen bench.
    requested : BenchConfig
        The bench asked for.
    cost : FrameCost
        The chosen bench's measured cost.
    tried : list of dict
        Every bench measured, in order: size, fidelity, cost, and why it did not fit.
    headroom : float
        The fraction of each budget a frame may use.
    """

    config: BenchConfig
    requested: BenchConfig
    cost: FrameCost
    tried: list[dict[str, Any]] = field(default_factory=list)
    headroom: float = DEFAULT_HEADROOM

    @property
    def changed(self) -> bool:
        """True when the chosen bench is not the requested one."""
        return self.config != self.requested

    def describe(self) -> str:
        """One sentence for logs and reports."""
        c = self.config
        what = f"{c.detector_pixels} x {c.detector_pixels} {c.fidelity} bench at {c.frame_rate:g} Hz"
        sampler = f", {self.cost.sampler} shot noise" if self.cost.sampler else ""
        where = f", {self.cost.where}" if self.cost.where else ""
        measured = f"{1e3 * self.cost.budget_frame:.2f} ms a frame ({self.cost.budget_statistic}{sampler}{where})"
        if not self.changed:
            return f"the requested {what}: {measured} on this machine, within its budget"
        r = self.requested
        first = self.tried[0]
        return (
            f"a {what} ({measured}): the requested {r.detector_pixels} x {r.detector_pixels} {r.fidelity} bench "
            f"does not keep up on this machine ({first['shortfall']})"
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BenchChoice:
        """Build from :meth:`to_dict` output (``changed`` and ``description`` are derived, not read)."""
        return cls(BenchConfig.from_dict(data["config"]), BenchConfig.from_dict(data["requested"]),
                   FrameCost.from_dict(data["cost"]), list(data.get("tried", [])),
                   float(data.get("headroom", DEFAULT_HEADROOM)))  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (the configurations as :meth:`BenchConfig.to_dict`)."""
        return {
            "config": self.config.to_dict(),
            "requested": self.requested.to_dict(),
            "cost": self.cost.to_dict(),
            "tried": self.tried,
            "headroom": self.headroom,
            "changed": self.changed,
            "description": self.describe(),
        }


def fit_bench(
    config: BenchConfig,
    *,
    headroom: float = DEFAULT_HEADROOM,
    n_frames: int | None = None,
    measure: Callable[[BenchConfig], FrameCost] | None = None,
) -> BenchChoice:
    """The largest bench of :func:`bench_ladder` whose measured frame cost fits its budget.

    Parameters
    ----------
    config : BenchConfig
        The bench asked for.
    headroom : float, optional
        Fraction of each budget a frame may use (module docstring).
    n_frames : int, optional
        Frames timed per candidate in this process (default: :func:`measure_frame_cost`'s).
    measure : callable, optional
        ``measure(candidate) -> FrameCost``: where and how each candidate is timed. Default:
        built and timed back to back in this process, a quick estimate. A real-time run
        times them where its bench will run, in a process of its own at its priority and
        on its CPU, paced at the frame rate (:class:`~ttlqg.optics.CostProbe`: the module
        docstring says why).

    Returns
    -------
    BenchChoice

    Raises
    ------
    BenchTooSlowError
        When not even the smallest quadratic bench fits (the message lists every measurement).
    """
    if measure is None:
        from .simulated import SimulatedBench  # deferred: only fit_bench builds benches (the client never does)

        def measure(candidate: BenchConfig) -> FrameCost:
            return measure_frame_cost(SimulatedBench(candidate), n_frames)

    tried: list[dict[str, Any]] = []
    for candidate in bench_ladder(config):
        cost = measure(candidate)
        shortfall = budget_shortfall(candidate, cost, headroom)
        tried.append(
            {
                "detector_pixels": candidate.detector_pixels,
                "pupil_pixels": candidate.pupil_pixels,
                "fidelity": candidate.fidelity,
                "cost": cost.to_dict(),
                "shortfall": shortfall,
            }
        )
        if shortfall is None:
            return BenchChoice(candidate, config, cost, tried, headroom)
    lines = "; ".join(f"{t['detector_pixels']} px {t['fidelity']}: {t['shortfall']}" for t in tried)
    raise BenchTooSlowError(
        f"no simulated bench keeps up at {config.frame_rate:g} Hz on this machine ({lines}): lower the frame rate"
    )


def resized(config: BenchConfig, detector_pixels: int) -> BenchConfig:
    """``config`` on a ``detector_pixels`` detector, its pupil scaled to keep the sampling in lambda/D.

    The validated sizes of :data:`LADDER_SIZES` take their own pupil; any other size the
    pupil in the same proportion as ``config``'s (at least the 16 pixels a bench needs).

    Parameters
    ----------
    config : BenchConfig
        The bench.
    detector_pixels : int
        Side of the detector, pixels.
    """
    from .. import _validation as check

    detector = check.count(detector_pixels, "detector_pixels", minimum=32)
    pupils = {d: p for p, d in LADDER_SIZES}
    pupil = pupils.get(detector, max(16, round(detector * config.pupil_pixels / config.detector_pixels)))
    return replace(config, pupil_pixels=pupil, detector_pixels=detector)


def suggest(config: BenchConfig, cost: FrameCost, headroom: float = DEFAULT_HEADROOM) -> str:
    """Settings that would fit, estimated from ``cost``.

    A Fourier frame's cost scales as its detector's pixel count: the noise is drawn per
    pixel, and the last matrix transform (:mod:`ttlqg.optics.propagation`), the largest,
    computes each pixel from the Lyot plane's rows, whose number grows with the pupil.

    Parameters
    ----------
    config : BenchConfig
        The bench that did not fit.
    cost : FrameCost
        Its measured frame cost.
    headroom : float, optional
        As for :func:`budget_shortfall`.
    """
    fits = []
    for pupil, detector in LADDER_SIZES:
        candidate = replace(config, pupil_pixels=pupil, detector_pixels=detector, fidelity="fourier")
        scale = (detector / config.detector_pixels) ** 2 if config.fidelity == "fourier" else np.nan
        if np.isfinite(scale):
            estimate = FrameCost(
                cost.frame_p50 * scale,
                cost.frame_p99 * scale,
                cost.frame_max * scale,
                cost.noise_p99 * scale,
                cost.n_frames,
                cost.sampler,
                cost.frame_steady * scale,
                cost.noise_steady * scale,
            )
            if budget_shortfall(candidate, estimate, headroom) is None:
                fits.append(
                    f"detector_pixels={detector} (ttlqg --detector-pixels {detector}; about "
                    f"{1e3 * estimate.budget_frame:.1f} ms)"
                )
    options = "; ".join(fits[:2]) if fits else "a lower frame_rate"
    quadratic = "" if config.fidelity == "quadratic" else "; or fidelity='quadratic' (--fidelity quadratic)"
    return (
        f"settings that should fit: {options}{quadratic}; or let the run choose by measurement "
        "(fit_to_machine=True, ttlqg --fit-to-machine)"
    )
