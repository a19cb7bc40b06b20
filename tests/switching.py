"""Loops around a controller switch, for the self-tuning tests and benchmark.

:class:`Forcing` hands a self-tuning loop to a given LQG at a chosen frame, bumplessly or
with the estimate started from zero; :func:`forced_switch_residuals` collects the residuals
right after such switches; :class:`Increments` drives the paper's integrating identity model
with a position controller.
"""

from __future__ import annotations

import numpy as np

import ttlqg as tt


class Forcing:
    """Steps a self-tuning loop and hands it to ``new`` at frame ``switch_at`` (bumplessly, or cold)."""

    name = "forcing"
    n_inputs = n_measurements = 2

    def __init__(self, tuning, new, switch_at, warm):
        self.tuning, self.new, self.switch_at, self.warm = tuning, new, switch_at, warm
        self.k = -1

    def reset(self):
        self.tuning.reset()
        self.k = -1

    def step(self, y):
        self.k += 1
        if self.k == self.switch_at:  # before this frame's step: its command is the new one's
            if self.warm:
                self.tuning.switch(self.new)
            else:
                self.new.reset()
                self.tuning._running = self.new  # a cold switch: the estimate starts from zero
        return self.tuning.step(y)

    __call__ = step

    def state_space(self):
        return self.tuning.state_space()


def forced_switch_residuals(plant, new, n_switches, seed, *, warm):
    """Residuals of the 50 frames after each of ``n_switches`` switches from an integrator to ``new``."""
    rng = np.random.default_rng(seed)
    tuning = tt.SelfTuning(plant.fs, 1, initial=tt.Integrator(0.3), interval=np.inf)
    switch_at = 600
    after = []
    for _ in range(n_switches):
        # The frame of the switch was measured under the old commands; the new controller's
        # first command acts on the next (delay 1).
        forcing = Forcing(tuning, new, switch_at, warm)
        run = tt.simulate(plant, {"f": forcing}, switch_at + 51, seed=int(rng.integers(1 << 31)))["f"]
        after.append(run.residuals[switch_at + 1 : switch_at + 51])
        if warm:
            assert tuning.events[-1].accepted and tuning.events[-1].frame == switch_at
    return np.array(after)


class Increments:
    """A position controller driving the paper's integrating plant: ``u_k = c_k - c_{k-1}``.

    The identity model's commands are increments (the plant integrates them); ttlqg's
    loops command positions. Differencing the positions makes one the other, and its
    realisation, on the state ``[xi_k, c_{k-1}]``, lets the closed loop on the identity
    model be analysed exactly.
    """

    name = "increments"

    def __init__(self, positions):
        self.positions = positions
        self.n_inputs = self.n_measurements = 1
        self._last = np.zeros(1)
        self._u = np.zeros(1)

    def reset(self):
        self.positions.reset()
        self._last[:] = 0.0

    def step(self, y):
        c = self.positions.step(y)
        np.subtract(c, self._last, out=self._u)
        self._last[:] = c
        return self._u

    __call__ = step

    def state_space(self):
        inner = self.positions.state_space()
        n = inner.Ac.shape[0]
        return tt.ControllerStateSpace(
            np.block([[inner.Ac, np.zeros((n, 1))], [inner.Cc, np.zeros((1, 1))]]),
            np.vstack([inner.Bc, inner.Dc]),
            np.hstack([inner.Cc, -np.eye(1)]),
            inner.Dc,
        )
