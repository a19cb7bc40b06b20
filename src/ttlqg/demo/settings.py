"""What the demo runs: its settings, the disturbance it injects, its error and file names."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .. import _validation as check
from .._memory import available_memory
from .._priority import DEFAULT_PRIORITY, check_priority
from ..disturbance import Atmosphere, AxisModel, DisturbanceModel, Vibration
from ..errors import ParameterError, TtlqgError
from ..identification import IdentifyOptions
from ..optics import BenchConfig
from ..realtime.clock import SCHEDULING_MODES
from ..realtime.experiment import TELEMETRY_BYTES_PER_FRAME

__all__ = ["DemoSettings", "DemoError", "injected_disturbance", "ACQUISITION_FILE", "DELAY_FILE", "DEMO_FILE"]

ACQUISITION_FILE = "openloop_acquisition.h5"
"""The open-loop acquisition's telemetry file, in the demo's folder."""
DELAY_FILE = "delay_steps.h5"
"""The delay measurement's telemetry file."""
DEMO_FILE = "demo.h5"
"""The whole result in one file (:meth:`ttlqg.demo.DemoResult.load`)."""


class DemoError(TtlqgError, RuntimeError):
    """A stage of the demo failed; the message says which and why.

    Attributes
    ----------
    progress : DemoProgress or None
        What the demo had done when it failed (:mod:`ttlqg.demo.progress`), for
        :func:`ttlqg.demo.write_incomplete_demo`; None when raised before it started.
    """

    def __init__(self, message: str, *, progress: Any = None):
        super().__init__(message)
        self.progress = progress


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs.

    Attributes
    ----------
    bench : BenchConfig
        The simulated bench: the SEAL-like optics on a 160 x 160 detector (30 pupil
        pixels) by default, ``quick`` 128 x 128. The 320 x 320 bench takes ~5 ms of the
        10 ms frame to simulate on one core of a 2-core VM, and host stalls then make
        enough of its frames late to drop 0.5-2% of them; at 160 x 160 (2 ms) the
        real-time runs measure the controllers, not the simulator.
    open_loop_seconds : float
        Open-loop acquisition for identification (offline).
    closed_loop_seconds : float
        Each real-time closed-loop run.
    delay_seconds : float
        The real-time step-sequence run that measures the delay.
    settle_seconds : float
        Start of each closed-loop run left out of the statistics (the loop converging
        from a zero state onto a disturbance already under way).
    identify : IdentifyOptions
        How the open-loop acquisition is identified (:func:`ttlqg.identify`): by default
        ``n_vibrations="auto"`` (BIC; the paper fixed the count to match the injected
        model), an AR(2) atmosphere, refined, in ``rad rms``.
    seed : int
        Seed of the injected disturbance (acquisition ``seed``, closed loop ``seed + 1``).
    scheduling : {"sleep-spin", "spin"}
        How the real-time loop waits for its deadlines.
    pin_cpus : bool
        Pin the bench and control processes to separate CPUs.
    realtime_priority : int or None
        The ``SCHED_FIFO`` priority the real-time processes ask for (as
        :class:`~ttlqg.realtime.Experiment`); None: normal priority.
    fit_to_machine : bool
        Time the bench first where its process will run (its CPU, its priority, one frame
        a period: :func:`ttlqg.realtime.experiment.choose_bench`) and run the largest bench
        of the ladder that keeps up, stepping down by size, then fidelity (the choice and
        every step are in the report and ``summary.json``). Without it, the first real-time
        run judges the requested bench and may refuse it before its frame 0; either way no
        later run refuses it part-way.
    realtime : bool
        Run the delay measurement and the closed loops in real time (the demo's point);
        False runs them offline on the bench's simulated clock (deterministic: for tests
        of the physics).
    quick : bool
        The short version (about a minute), for tests and a first look.
    self_tune : bool
        Run the self-tuning loop too (:class:`ttlqg.SelfTuning`): the closed-loop run again,
        starting from the integrator and re-tuning an LQG from its own telemetry, as on sky.
    tune_interval_seconds : float
        Seconds between its re-tunes (each identifies from the interval before it).
    """

    bench: BenchConfig = field(default_factory=lambda: BenchConfig(pupil_pixels=30, detector_pixels=160))
    open_loop_seconds: float = 100.0
    closed_loop_seconds: float = 30.0
    delay_seconds: float = 5.0
    settle_seconds: float = 1.0
    identify: IdentifyOptions = field(default_factory=lambda: IdentifyOptions(n_vibrations="auto", units="rad rms"))
    seed: int = 1
    scheduling: str = "sleep-spin"
    pin_cpus: bool = False
    realtime_priority: int | None = DEFAULT_PRIORITY
    fit_to_machine: bool = True
    realtime: bool = True
    quick: bool = False
    self_tune: bool = True
    tune_interval_seconds: float = 10.0

    def __post_init__(self) -> None:
        # Refused here, in microseconds, not after the bench's bring-up and a minute of acquisition.
        longest = 0.0
        for name in ("open_loop_seconds", "closed_loop_seconds", "delay_seconds", "tune_interval_seconds"):
            value = check.positive(getattr(self, name), name)
            longest = max(longest, value)
        settle = check.positive(self.settle_seconds, "settle_seconds", allow_zero=True)
        if settle >= self.closed_loop_seconds:
            raise ParameterError(
                f"settle_seconds={settle:g} must be shorter than closed_loop_seconds={self.closed_loop_seconds:g}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ParameterError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.scheduling not in SCHEDULING_MODES:
            raise ParameterError(f"scheduling must be one of {list(SCHEDULING_MODES)}, got {self.scheduling!r}")
        check_priority(self.realtime_priority, "realtime_priority")
        if not isinstance(self.identify, IdentifyOptions):
            raise ParameterError(f"identify must be an IdentifyOptions, got {type(self.identify).__name__}")
        needed = longest * self.bench.frame_rate * TELEMETRY_BYTES_PER_FRAME
        if needed > available_memory():
            raise ParameterError(
                f"a run of {longest:g} s at {self.bench.frame_rate:g} Hz needs {needed / 2**30:.3g} GiB of telemetry, "
                f"more than the {available_memory() / 2**30:.3g} GiB available: shorten the runs"
            )

    @classmethod
    def quick_settings(cls, **overrides: Any) -> DemoSettings:
        """About a minute on two cores: a 128 x 128 bench, 30 s of open loop, 8 s per controller."""
        values: dict[str, Any] = dict(
            bench=BenchConfig(pupil_pixels=24, detector_pixels=128),
            open_loop_seconds=30.0,
            closed_loop_seconds=8.0,
            delay_seconds=2.0,
            settle_seconds=0.5,
            quick=True,
            tune_interval_seconds=3.0,
        )
        values.update(overrides)
        return cls(**values)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DemoSettings:
        """Build from :meth:`to_dict` output."""
        values = dict(data)
        values["bench"] = BenchConfig.from_dict(values["bench"])
        if "identify" in values:
            values["identify"] = IdentifyOptions.from_dict(values["identify"])
        else:  # written before the options were kept whole: the three the demo had
            values["identify"] = IdentifyOptions(n_vibrations=values.pop("n_vibrations"),
                                                 ar_order=values.pop("ar_order"), refine=values.pop("refine"),
                                                 units="rad rms")  # fmt: skip
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "bench": self.bench.to_dict(),
            "open_loop_seconds": self.open_loop_seconds,
            "closed_loop_seconds": self.closed_loop_seconds,
            "delay_seconds": self.delay_seconds,
            "settle_seconds": self.settle_seconds,
            "identify": self.identify.to_dict(),
            "seed": self.seed,
            "scheduling": self.scheduling,
            "pin_cpus": self.pin_cpus,
            "realtime_priority": self.realtime_priority,
            "fit_to_machine": self.fit_to_machine,
            "realtime": self.realtime,
            "quick": self.quick,
            "self_tune": self.self_tune,
            "tune_interval_seconds": self.tune_interval_seconds,
        }


def injected_disturbance(fs: float) -> DisturbanceModel:
    """The disturbance the demo puts on the mirror: AR(2) atmosphere and vibrations per axis.

    Tip carries the paper's 9 Hz vibration, tilt one at 14 Hz and one at 27 Hz, each
    axis about 0.03 rad RMS in total: a tenth of the FAST linear range, as the paper's
    discussion asks of a controlled experiment. No measurement noise: the bench adds its own.

    Parameters
    ----------
    fs : float
        Frame rate in Hz (frequencies above ``0.45 fs`` are left out).
    """
    atmosphere = Atmosphere((1.8, -0.81), 0.0012)
    tip = (Vibration(9.0, 0.02, 0.00225),)
    tilt = (Vibration(14.0, 0.02, 0.003), Vibration(27.0, 0.03, 0.0043))
    axes = []
    for name, vibrations in (("tip", tip), ("tilt", tilt)):
        kept = tuple(v for v in vibrations if v.frequency < 0.45 * fs)
        axes.append(AxisModel(atmosphere, kept, 0.0, name=name))
    return DisturbanceModel(tuple(axes), fs, units="rad rms", config={"injected": True})
