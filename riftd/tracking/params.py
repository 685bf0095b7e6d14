"""What the parts of the tracker share: units, the guard thresholds, the counters and the array types.

Arrays are typed by dtype; shapes are given where each is used. A batch of samples is a structured array
of ``riftd.core.sensor.SAMPLE_DTYPE`` (``SampleArray``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from riftd.core.sensor import STANDARD_GRAVITY

#: float64 arrays: vectors [3] or [N, 3] (rad/s, m/s^2, gauss), quaternions [4] or [N, 4] (w, x, y, z).
FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]
#: A structured array of ``riftd.core.sensor.SAMPLE_DTYPE`` records, [N].
SampleArray = NDArray[np.void]
#: The tracker's counters by name (``COUNTER_NAMES``), shared by its parts.
Counters = dict[str, int]
#: VQF's own parameters by name (``tauAcc``, ``magDistRejectionEnabled``, ...), VQF defaults for the rest.
VqfParams = dict[str, float | bool]

GRAVITY_MS2 = STANDARD_GRAVITY
GAUSS_TO_UT = 100.0  # VQF is unit-agnostic for mag (relative thresholds); µT keeps values O(10)
WRAP_S = 2.0**32 * 1e-6  # DK2 32-bit µs timestamp period (docs/dk2-protocol.md §7)
MODES = ("6d", "9d")

COUNTER_NAMES = (
    "samples",  # samples given to update()
    "fused",  # samples that advanced the estimator
    "gyro_rejected",  # non-finite or implausible gyro (last valid rate held)
    "accel_rejected",  # non-finite accelerometer
    "accel_gated",  # finite but |a| far from g: gyro-only step
    "mag_rejected",  # non-finite magnetometer
    "mag_gated",  # zero or implausible field norm
    "clipped",  # gyro samples at the range limit
    "accel_clipped",  # accelerometer samples with an axis at the range limit
    "accel_rebuilt",  # of those, samples re-fed with the rebuilt peak
    "accel_rebuild_abandoned",  # clipped episodes left as measured (irregular time, plateau, gated sample)
    "accel_impulse_blocks",  # blocks re-fed with the impulse fill (riftd.tracking.impulse)
    "accel_impulse_filled",  # samples those fills changed
    "accel_impulse_abandoned",  # blocks with clipping left as measured (irregular time, gated sample)
    "refeed_delay_max_ms",  # the longest look-back of a re-feed: how late a correction arrives
    "refeed_correction_max_mdeg",  # the largest change of the estimate a re-feed made (millidegrees)
    "saturation_events",
    "recoveries",  # inclination re-seeds (after saturation or a long gap)
    "duplicates",  # dt == 0
    "out_of_order",  # dt < 0 (small)
    "early",  # 0 < dt < Ts/2
    "time_rejected",  # non-finite timestamp
    "gaps",  # bridged short gaps
    "bridged_samples",  # gyro-only steps inserted for them
    "long_gaps",  # gaps held, not integrated
    "time_wraps",
    "time_resets",
    "estimator_resets",
)


@dataclass
class TrackerParams:
    """Guard thresholds; VQF's own parameters go in ``vqf`` (VQF defaults otherwise)."""

    gyro_range_rad_s: float = math.radians(
        2000.0
    )  # the DK2 firmware's default ramp (docs/dk2-protocol.md §3.4)
    # The DK2's power-on accelerometer Range is +-4 g (docs/dk2-protocol.md §3.4); the device's Range report
    # overrides it.
    accel_range_ms2: float = 4.0 * GRAVITY_MS2
    # Clipped accelerometer (riftd.tracking.saturation): stage 1 rebuilds short peaks from their slopes,
    # stage 2 fills what is left from each block's velocity balance. Each can be switched off on its own.
    rebuild_clipped_accel: bool = True
    fill_clipped_impulse: bool = True
    clip_fraction: float = 0.98  # |ω_axis| >= this x range counts as clipped
    implausible_factor: float = 4.0  # |ω_axis| beyond this x range is garbage, not motion
    # Accept |a| in [min, max]. VQF low-passes the vector in an almost-inertial frame, so transient
    # accelerations average out and a narrow band only throws information away (on BROAD's hand-held
    # trials a g ± 0.75 g band rejected 16 % of trial 30 and tripled its error). The gate removes what is
    # meaningless as gravity: near free fall, and beyond the DK2's ±16 g ramp.
    accel_min_ms2: float = 0.2 * GRAVITY_MS2
    accel_max_ms2: float = 16.5 * GRAVITY_MS2
    mag_min_gauss: float = 0.01
    mag_max_gauss: float = 20.0
    # Gaps up to this are bridged with rates interpolated between the samples either side (exact for
    # constant rate, e.g. a 0.4 s stall while turning); longer ones are held: head motion reverses within
    # about half a second, so extrapolating further is a guess, not a measurement.
    max_bridge_s: float = 0.5
    accel_window_s: float = 0.014  # angular-acceleration LS window (5 samples at BROAD's 285.7 Hz)
    recover_heading_9d: bool = True
    vqf: VqfParams = field(default_factory=dict)
