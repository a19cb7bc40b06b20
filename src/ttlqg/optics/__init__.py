"""The FAST bench: a focal-plane wavefront sensor (self-coherent camera) and its corrector.

``SimulatedBench`` is a physical (Fourier-optics) model of SEAL's FAST bench and the
default; a lab implements :class:`Optics` once for its own camera and deformable mirror.
This subpackage depends on the core of ttlqg, never the reverse.
"""

from __future__ import annotations

from .align import AlignmentError, AlignmentResult, align, alignment_metric, check_alignment
from .calibration import Calibration, CalibrationError, calibrate
from .config import BenchConfig
from .fast import FastSensor, SidelobeGeometry, sidelobe_geometry, validate_frame
from .linearity import LinearityResult, measure_linearity
from .protocol import DM_CHANNELS, Frame, Optics
from .setup import BenchSetup, bring_up
from .shared import BenchProcessError, SharedMemoryOptics
from .shared_bench import CostProbe, SharedBench
from .simulated import SimulatedBench
from .zernike import MODE_NAMES, zernike_basis

__all__ = [
    "BenchConfig",
    "SimulatedBench",
    "Optics",
    "Frame",
    "DM_CHANNELS",
    "SharedBench",
    "CostProbe",
    "SharedMemoryOptics",
    "BenchProcessError",
    "FastSensor",
    "SidelobeGeometry",
    "sidelobe_geometry",
    "validate_frame",
    "Calibration",
    "CalibrationError",
    "calibrate",
    "AlignmentResult",
    "AlignmentError",
    "align",
    "alignment_metric",
    "check_alignment",
    "LinearityResult",
    "measure_linearity",
    "BenchSetup",
    "bring_up",
    "zernike_basis",
    "MODE_NAMES",
]
