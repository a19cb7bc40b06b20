"""Bridges from ttlqg to the real-time controllers labs already run.

Nothing in the rest of ttlqg imports this package. Each bridge imports its host system
itself, so the core installs and runs without it:

* :mod:`ttlqg.integrations.model_predictor`: the steady-state Kalman predictor of a
  :class:`~ttlqg.DisturbanceModel`, ``h`` frames ahead, as a few products into
  preallocated buffers (what a host RTC's "predictor" slot needs; no host imported).
* :mod:`ttlqg.integrations.pyrtc`: that predictor registered in pyRTC
  (``pip install ttlqg[pyrtc]``) as ``predictor: {type: ttlqg}``.
* :mod:`ttlqg.integrations.pyrtc_synthetic`: pyRTC's own synthetic Shack-Hartmann loop,
  stepped in one process, to compare pyRTC's controllers and ttlqg's on one disturbance.
"""
__all__: list[str] = []
