"""Real-time priority where permitted, its runaway guard, and drops that can be audited.

Whether this machine permits ``SCHED_FIFO`` is its own business: each test asserts what must
hold either way (granted: the policy, the restore; refused: the reason), and the refusal
path is also forced, so both are tested on every machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import _priority
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig
from ttlqg.optics.budget import BenchTooSlowError
from ttlqg.realtime.telemetry import (
    CRITERION_COMPUTED_LONG,
    CRITERION_PICKED_UP_LATE,
    CRITERION_WOKE_LATE,
    DROP_HOST,
)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="scheduling policies are Linux's")

SLOW = BenchConfig(pupil_pixels=16, detector_pixels=48, frame_rate=50.0, exposure=0.01, readout_time=0.004, seed=5)


def test_no_priority_asked_changes_nothing():
    before = os.sched_getscheduler(0)
    grant, restore = _priority.request_realtime(None)
    assert grant.requested is None and not grant.granted and grant.policy == "SCHED_OTHER"
    assert "not requested" in grant.describe()
    restore()
    assert os.sched_getscheduler(0) == before


@pytest.mark.parametrize("priority", [0, 100, -3, 2.5, True, "50"])
def test_a_priority_outside_1_to_99_is_refused_by_name(priority):
    with pytest.raises(tt.ParameterError, match="priority"):
        _priority.request_realtime(priority)
    with pytest.raises(tt.ParameterError, match="realtime_priority"):
        rt.Experiment(rt.NoDisturbance(), 0.1, config=SLOW, realtime_priority=priority)


def test_a_refused_priority_says_why_and_leaves_the_process_as_it_was(monkeypatch):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    grant, restore = _priority.request_realtime(20)
    assert grant.requested == 20 and not grant.granted and grant.priority == 0 and not grant.memory_locked
    assert "RLIMIT_RTPRIO" in grant.reason and "CAP_SYS_NICE" in grant.reason
    assert grant.describe().startswith("normal scheduling:")
    restore()  # nothing to undo, and it must not fail
    assert _priority.PriorityGrant.from_dict(grant.to_dict()) == grant


def test_a_granted_priority_is_restored_with_the_limits_and_the_handler():
    import resource
    import signal

    policy, limit, handler = os.sched_getscheduler(0), resource.getrlimit(resource.RLIMIT_RTTIME), signal.getsignal(
        signal.SIGXCPU
    )
    grant, restore = _priority.request_realtime(5)
    try:
        if not grant.granted:
            pytest.skip(f"this machine refuses SCHED_FIFO: {grant.reason}")
        assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 5
        assert resource.getrlimit(resource.RLIMIT_RTTIME)[0] == round(_priority.RUNAWAY_S * 1e6)
        assert grant.guard and "RLIMIT_RTTIME" in grant.guard
    finally:
        restore()
    assert os.sched_getscheduler(0) == policy
    assert resource.getrlimit(resource.RLIMIT_RTTIME) == limit and signal.getsignal(signal.SIGXCPU) == handler


RUNAWAY = """
import os, time
from ttlqg import _priority
grant, restore = _priority.request_realtime(3, lock_memory=False, runaway_s=0.05)
if not grant.granted:
    print("refused", grant.reason)
    raise SystemExit(0)
end = time.monotonic() + 1.0
while time.monotonic() < end and not _priority.demoted():
    pass  # a loop that never sleeps: the guard must end its real-time priority
print("demoted" if _priority.demoted() else "still real-time", os.sched_getscheduler(0) == os.SCHED_OTHER)
"""


def test_a_loop_that_never_sleeps_is_put_back_to_normal_scheduling():
    """The runaway guard (RLIMIT_RTTIME -> SIGXCPU): 0.05 s without a sleep ends the real-time priority."""
    done = subprocess.run([sys.executable, "-c", RUNAWAY], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    if done.stdout.startswith("refused"):
        pytest.skip(done.stdout.strip())
    assert done.stdout.split() == ["demoted", "True"], done.stdout


class _SlowOnce(tt.Integrator):
    """An integrator whose step at one frame takes ``seconds`` longer (a stand-in for a stalled CPU)."""

    def __init__(self, gain: float, frame: int, seconds: float):
        super().__init__(gain)
        self.slow_frame, self.seconds, self.steps = frame, seconds, 0

    def reset(self):
        super().reset()
        self.steps = 0

    def step(self, y):
        self.steps += 1
        if self.steps == self.slow_frame:
            time.sleep(self.seconds)
        return super().step(y)


@pytest.fixture(scope="module")
def slow_calibration():
    return rt.Experiment(rt.NoDisturbance(), duration=0.1, config=SLOW).prepare()


@pytest.mark.parametrize("priority", [rt.DEFAULT_PRIORITY, None])
def test_every_drop_says_which_test_attributed_it_and_by_how_much(slow_calibration, priority):
    """A step 30 ms late (1.5 periods) at frame 40: the next frame is dropped, 'computed long' by at least 30 ms.

    The bench may use its whole exposure and read-out (``headroom=1``; its median frame is
    about 1 ms of those 14), and a start the bench process refuses because a busy CPU beside
    it made its measured p99 too long is tried again: that refusal is the budget's own test
    (``tests/test_realtime.py``), not this one's.
    """
    experiment = rt.Experiment(
        rt.NoDisturbance(), 1.6, config=SLOW, calibration=slow_calibration, offline=False,
        verify_alignment=False, realtime_priority=priority, headroom=1.0,
    )  # fmt: skip
    controller = _SlowOnce(0.3, 40, 0.030)
    for attempt in range(3):
        try:
            result = experiment.run(controller)
            break
        except BenchTooSlowError as error:
            if attempt == 2:
                pytest.skip(f"the bench process's CPU was too busy to host the bench three times running: {error}")
    assert result.completed, result.reason
    a = result.arrays
    dropped = ~result.kept
    assert np.all(a["drop_criterion"][dropped] > 0) and np.all(a["drop_criterion"][~dropped] == 0)
    assert sum(result.drops_by_criterion().values()) == result.n_dropped
    host_tests = (CRITERION_WOKE_LATE, CRITERION_PICKED_UP_LATE, CRITERION_COMPUTED_LONG)
    host = dropped & np.isin(a["drop_criterion"], host_tests)
    assert np.all(a["drop_value_ns"][host] > a["drop_threshold_ns"][host])  # a host test fired by its own measure
    assert np.all(a["drop_cause"][host] == DROP_HOST)
    slow = np.flatnonzero(a["frame"] == a["frame"][result.kept][39])[0]  # the frame of the 40th step
    following = slow + 1
    assert dropped[following] and a["drop_criterion"][following] == CRITERION_COMPUTED_LONG
    assert a["drop_value_ns"][following] >= 30_000_000
    # The bench says its own costs per frame, and the loop's wake lateness is never negative.
    assert np.all(a["bench_compute_ns"][result.kept] > 0)
    assert np.all(a["bench_noise_ns"][1:][result.kept[1:]] > 0)  # frame 0's noise was drawn in the warm-up
    assert np.all(a["wake_late_ns"] >= 0)
    said = result.metadata["realtime"]["priority"]
    loop = rt.PriorityGrant.from_dict(said["loop"])
    assert loop.requested == priority
    if loop.granted:  # the bench process asked for the same and, on the same machine, had it
        assert said["bench"]["priority"] == priority and not said["loop_demoted"]
    else:
        assert said["bench"]["priority"] == 0 and (priority is None or loop.reason)
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the calling process is back as it was
    thresholds = result.metadata["realtime"]["thresholds_ns"]
    assert thresholds["stalled"] > 0 and thresholds["computed_long"] > 0


def test_ttlqg_run_says_what_its_processes_ran_with(tmp_path, small_bench_json):
    """A real-time `ttlqg run` prints its scheduling line, and --no-realtime-priority is honoured and recorded."""
    from click.testing import CliRunner

    from ttlqg.cli import cli

    output = tmp_path / "run.h5"
    arguments = ["run", "--controller", "integrator", "--duration", "1", "--config", small_bench_json]
    result = CliRunner().invoke(cli, [*arguments, "--no-fit-to-machine", "--no-realtime-priority", "-o", str(output)])
    assert result.exit_code == 0, result.output
    line = "scheduling: loop normal scheduling (real-time priority not requested); bench process normal scheduling"
    assert line in " ".join(result.output.split())  # the console wraps long lines at its width
    said = rt.ExperimentResult.load(output).metadata["realtime"]["priority"]
    assert said["loop"]["requested"] is None and said["bench"]["priority"] == 0


def test_the_spin_before_a_deadline_is_a_tenth_of_the_period_and_outlasts_a_wake_up_above_1_khz():
    """100 Hz and 1 kHz keep their tenth (1 ms, 100 us); faster, a sleep's own lateness is not a tenth."""
    from ttlqg._deadline import WAKE_ALLOWANCE_NS, spin_margin_ns

    assert spin_margin_ns(10_000_000) == 1_000_000 and spin_margin_ns(1_000_000) == 100_000
    assert spin_margin_ns(100_000_000) == 1_000_000  # at most 1 ms however slow the loop
    assert spin_margin_ns(500_000) == WAKE_ALLOWANCE_NS  # 2 kHz: 120 us, not 50
    assert spin_margin_ns(250_000) == WAKE_ALLOWANCE_NS  # 4 kHz: a sleep's p99.9 lateness and more, not 25 us
    assert spin_margin_ns(125_000) == 125_000 // 2  # 8 kHz: half the period; the other half sleeps
    assert WAKE_ALLOWANCE_NS >= 100_000  # a SCHED_FIFO sleep's p99.9 lateness on a 2-core VM (_deadline)
    for period in (62_500, 125_000, 250_000, 500_000, 1_000_000, 10_000_000):
        assert period // 10 <= spin_margin_ns(period) <= period // 2
