"""Recovery from gyro saturation and long gaps: what the tracker does to VQF around such a fault so that
the estimate is right again within about a second instead of carrying the error for many seconds.

  * gyro clipped (``riftd.tracking.guards``): clipped samples are integrated (the best rate there is) and
    the bias estimate is frozen: the bias learnt from a wrong inclination is worse than none.
  * back in range, or after a long gap or a timeline reset (``riftd.tracking.timeline``): the inclination
    is re-seeded from the accelerometer (VQF's accelerometer low-pass restarts its averaging, so the next
    samples pull inclination to gravity at once) and, in 9D with an undisturbed field, heading
    re-converges quickly from the magnetometer (VQF's start-up gain, re-armed once VQF sees the field
    undisturbed again: while the inclination is still wrong the dip looks wrong too).
"""

from __future__ import annotations

from riftd.tracking.params import Counters, FloatArray
from riftd.tracking.vqf_filter import VqfFilter

#: How long after a re-seed the 9D heading re-arm waits for an undisturbed field, s.
HEADING_REARM_WINDOW_S = 3.0


class Recovery:
    """Saturation state and pending re-seeds; acts on the ``VqfFilter`` it is given."""

    def __init__(self, rate_hz: float, recover_heading: bool, counters: Counters):
        self._rate_hz = rate_hz
        self._recover_heading = recover_heading
        self._counters = counters
        self.saturated = False
        self.pending_reseed = False
        #: Samples left in which a 9D heading re-arm waits for an undisturbed field (0: none pending).
        self.heading_left = 0
        self._bias: tuple[FloatArray, FloatArray] | None = None

    def enter_saturation(self, filt: VqfFilter) -> None:
        self.saturated = True
        self._counters["saturation_events"] += 1
        self._bias = filt.bias_state()

    def leave_saturation(self, filt: VqfFilter) -> None:
        self.saturated = False
        if self._bias is not None:
            filt.set_bias_state(*self._bias)
            self._bias = None
        self.pending_reseed = True

    def reseed(self, filt: VqfFilter) -> None:
        """Re-seed the inclination now (heading untouched); in 9D arm the heading re-convergence."""
        self.pending_reseed = False
        self._counters["recoveries"] += 1
        filt.restart_inclination()
        if filt.nine_d and self._recover_heading:
            self.heading_left = int(HEADING_REARM_WINDOW_S * self._rate_hz)

    def after_steps(self, filt: VqfFilter, n: int, mag_disturbed: bool) -> None:
        """``n`` samples were fused while a heading re-arm waits; ``mag_disturbed``: VQF's verdict after
        the last of them."""
        self.heading_left -= n
        if not mag_disturbed:
            filt.rearm_heading()
            self.heading_left = 0
