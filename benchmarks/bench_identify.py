"""Identification time: 100 s at 1 kHz, two axes, 10 vibrations, against one scipy.signal.welch call.

Run: python benchmarks/bench_identify.py   (or `make bench`)

All are timed in the same run on the same series; the ratios are what to read. Aims on
a 2-core machine: the PSD fit alone (``refine=False``, no verdict) under 2 s, the
default identification (time-domain refinement, verdict, and the escalation of an
axis the verdict finds wanting; here the tip axis, one of whose ten vibrations the
PSD fit misses) under 5 s. The verdict's yardstick, the validated floor predictor
(:mod:`ttlqg.prediction`: up to 512 lags, ridge and coupling by blocked
cross-validation), is timed on its own on the same 80 s head the verdict fits it on,
beside the AIC-chosen predictor of at most 64 lags it replaced, and beside itself with its
solves in sequence on OpenBLAS's own threads (how it ran before :mod:`ttlqg._threads`).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.signal

import ttlqg as tt

FS = 1000.0
N_SAMPLES = 100_000
TARGET_SECONDS = 2.0
REFINED_TARGET_SECONDS = 5.0


def series_with_ten_vibrations(seed: int = 0) -> np.ndarray:
    """Two axes of atmosphere plus ten vibrations each, simulated open loop."""
    rng = np.random.default_rng(seed)
    axes = []
    for axis in range(2):
        components = [tt.ar_component([1.7, -0.72], 0.02)]
        for frequency in np.linspace(20.0, 300.0, 10) + 3.0 * axis:
            components.append(
                tt.vibration_component(frequency, 10 ** rng.uniform(-3, -1.5), rng.uniform(0.005, 0.02), FS)
            )
        axes.append(components)
    model = tt.disturbance_model(axes, [0.03, 0.03], fs=FS)
    return tt.simulate(model.with_delay(1), {"ol": tt.OpenLoop()}, N_SAMPLES, seed=seed)["ol"].residuals


def floor_on_blas_threads(head: np.ndarray) -> list:
    """The validated floor as it ran before :mod:`ttlqg._threads`: the ridge grid's solves one
    after another, each on OpenBLAS's own threads (the comparison that module's docstring cites)."""
    prediction = tt.prediction
    grid = tuple(p for p in prediction.RIDGE_ORDERS if p <= prediction.MAX_AR_ORDER)
    candidates = prediction._grid(grid, prediction.RIDGE_STRENGTHS, 0.25)
    return prediction._validated_fit(head, [1, 2], 0.0, *candidates, in_threads=False)


def best_of(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    data = series_with_ten_vibrations()
    nperseg = tt.welch_window_length(N_SAMPLES)
    welch = best_of(lambda: scipy.signal.welch(data, fs=FS, window="hann", nperseg=nperseg, axis=0), 20)
    # The paper's PSD fit alone (no refinement, no verdict) is what the 2 s aim was set for.
    fixed = best_of(lambda: tt.identify(data, FS, n_vibrations=10, refine=False, adequacy_delays=()).model, 3)
    auto = best_of(lambda: tt.identify(data, FS, n_vibrations="auto", refine=False, adequacy_delays=()).model, 3)
    verdict_only = best_of(lambda: tt.identify(data, FS, n_vibrations=10, refine=False).model, 1)
    refined = best_of(lambda: tt.identify(data, FS, n_vibrations=10).model, 3)
    plain = best_of(lambda: tt.identify(data, FS, n_vibrations=10, escalate=False).model, 1)
    escalated = tt.identify(data, FS, n_vibrations=10).model.config["escalated_axes"]
    refined_auto = best_of(lambda: tt.identify(data, FS, n_vibrations=10, ar_order="auto").model, 1)
    head = data[: int(0.8 * N_SAMPLES)]
    floor = best_of(lambda: tt.prediction.fit_ar_predictors(head, (1, 2)), 3)
    old_floor = best_of(lambda: tt.prediction.fit_ar_predictors(head, (1, 2), order="aic", max_order=64), 3)
    blas_floor = best_of(lambda: floor_on_blas_threads(head), 1)
    chosen = [p.order for p in tt.prediction.fit_ar_predictors(head, (1, 2))]
    found = [len(axis.vibrations) for axis in tt.identify(data, FS, n_vibrations=10, refine=False).model.axes]
    print(f"scipy.signal.welch (2 axes, {N_SAMPLES} samples): {welch * 1e3:8.2f} ms")
    print(f"identify, PSD fit only, n_vibrations=10:   {fixed:8.3f} s  ({fixed / welch:7.0f} x welch), found {found}")
    print(f"identify, PSD fit only, n_vibrations=auto: {auto:8.3f} s  ({auto / welch:7.0f} x welch)")
    print(f"identify, PSD fit + verdict, no refining: {verdict_only:8.3f} s  ({verdict_only / fixed:5.2f} x PSD fit)")
    print(f"identify, refined (default):               {refined:8.3f} s  ({refined / fixed:5.2f} x the PSD fit)")
    if escalated:
        print(
            f"  of which the escalation of {escalated} to a higher atmosphere order: "
            f"{refined - plain:6.3f} s (escalate=False: {plain:.3f} s)"
        )
    else:  # the two runs do the same work: their difference is only the machine's noise
        print(f"  no axis escalated to a higher atmosphere order (escalate=False: {plain:.3f} s)")
    print(
        f"identify, refined, ar_order=auto:          {refined_auto:8.3f} s  ({refined_auto / fixed:5.2f} x the PSD fit)"
    )
    print(
        f"floor predictor, validated (d = 1, 2; 80 s): {floor:6.3f} s  (orders {chosen}; "
        f"AIC up to 64 lags: {old_floor:.3f} s)"
    )
    print(
        f"  the same floor, its solves in sequence on OpenBLAS's own threads: {blas_floor:6.3f} s "
        f"({blas_floor / floor:4.2f} x; ttlqg._threads)"
    )
    verdict = "meets" if max(fixed, auto) < TARGET_SECONDS else "MISSES"
    print(f"PSD fit: {verdict} the aim of {TARGET_SECONDS:.0f} s")
    verdict = "meets" if refined < REFINED_TARGET_SECONDS else "MISSES"
    print(f"refined: {verdict} the aim of {REFINED_TARGET_SECONDS:.0f} s")


if __name__ == "__main__":
    main()
