"""What a frame measures of a continuous disturbance, and how its noise changes with the frame rate.

Names only (no numerical imports), so that the command line can offer them as choices
without loading the libraries: the mathematics is in :mod:`ttlqg.continuous`.
"""

from __future__ import annotations

__all__ = ["SAMPLING_LAWS", "NOISE_LAWS"]

SAMPLING_LAWS = ("exposure", "point")
"""``"exposure"``: a frame is the disturbance's average over the frame (a camera integrating
over its whole period, as FAST and every sensor ttlqg reads do); ``"point"``: its value at
one instant (an exposure short against the frame)."""

NOISE_LAWS = ("constant", "photon")
"""``"constant"``: the measurement noise's variance per frame does not change with the frame
rate; ``"photon"``: it grows in proportion to the rate (photon-limited: half the exposure,
half the photons)."""
