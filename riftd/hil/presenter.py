"""The HIL run's presenter thread: 75 Hz latency frames on a ``riftd.hil.panel.HilPanel`` (the bench's
simulated panel, or a window on the DK2's monitor, which this thread opens, draws and closes, as glfw
requires), their probe patch white on the latency trigger.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from riftd.hil.panel import HilPanel, PanelClosed, PatchPlacement, PresentedPatch
from riftd.hil.profile import LatencyTrigger
from riftd.hil.recorder import RunRecorder
from riftd.hil.run_state import RunState, start_thread

log = logging.getLogger("riftd.hil")
MIN_DARK_S = 0.08  # the patch stays black this long before a flash (the edge finder needs 30 ms)


class PanelFailed(Exception):
    """The presenter window could not be opened (no display server, no DK2 monitor): says why."""


class PresenterThread:
    """Opens the panel (on this thread: glfw's windows belong to the thread that made them), presents
    until the run stops, records the panel's statistics, closes it."""

    def __init__(
        self,
        open_panel: Callable[[], HilPanel],
        clock: Callable[[], float],
        latency: LatencyTrigger,
        rec: RunRecorder,
        state: RunState,
    ):
        self.open_panel = open_panel
        self.clock, self.latency, self.rec, self.state = clock, latency, rec, state
        self.opened = threading.Event()
        self.error: BaseException | None = None
        self.stats: dict[str, object] = {}
        self.thread = start_thread("hil-present", self._run)

    def _run(self) -> None:
        try:
            panel = self.open_panel()
        except Exception as exc:
            self.error = exc
            self.opened.set()
            return
        self.opened.set()
        try:
            present_frames(panel, self.clock, self.latency, self.rec, self.state)
        except PanelClosed as exc:
            self.state.fail(f"{exc}: no more latency frames")
        except Exception as exc:
            log.exception("presenting the HIL frames failed")
            self.state.fail(f"presenting frames failed: {type(exc).__name__}: {exc}")
        finally:
            try:
                stats = getattr(panel, "stats", None)  # a WindowPanel's presenter statistics
                self.stats = dict(stats()) if callable(stats) else {}
                panel.close()
            except Exception as exc:  # closing must not hide the run's own outcome
                log.warning("closing the panel: %s", exc)

    def wait_open(self, timeout_s: float) -> None:
        """Wait (up to ``timeout_s``: an event, not a sleep) for the panel; PanelFailed saying why."""
        if not self.opened.wait(timeout_s):
            raise PanelFailed(f"the presenter window did not open within {timeout_s:g} s")
        if self.error is not None:
            raise PanelFailed(f"the probe patch needs a window on the DK2's monitor: {self.error}")


def open_window_panel(
    display: str,
    placement: PatchPlacement,
    hmd_config: str | Path | None,
    listeners: list[Callable[[PresentedPatch], None]],
) -> HilPanel:
    """The window on the DK2's monitor (``--display``), its patch at ``placement``."""
    from riftd.hil.panel import WindowPanel

    panel = WindowPanel.open(display, placement, clock=time.monotonic, hmd_config=hmd_config)
    panel.listeners.extend(listeners)
    return panel


class _Flashes:
    """The latency trigger: the patch turns white for ``white_frames`` frames when the newest IMU
    sample's rate crosses ``threshold_dps`` (re-armed below half of it) or every ``period_s`` (timer),
    each flash after a dark gap of at least ``MIN_DARK_S`` so each is its own edge."""

    def __init__(self, latency: LatencyTrigger, t0: float):
        self.latency = latency
        self.white_left = 0
        self.armed = True
        self.dark_s = 0.0
        self.next_timer = t0 + latency.period_s

    def frame(self, now: float, rate_dps: float, period_s: float) -> tuple[bool, bool]:
        """(white, onset) of the next frame."""
        lat = self.latency
        onset = False
        self.dark_s += period_s
        if self.white_left == 0 and self.dark_s >= MIN_DARK_S:
            if lat.trigger == "motion":
                if self.armed and rate_dps >= lat.threshold_dps:
                    onset, self.armed = True, False
            elif now >= self.next_timer:
                onset = True
                self.next_timer = now + lat.period_s  # no catching up after a stall
            if onset:
                self.white_left = int(lat.white_frames)
        if lat.trigger == "motion" and rate_dps < lat.threshold_dps / 2:
            self.armed = True
        white = self.white_left > 0
        self.white_left = max(0, self.white_left - 1)
        if white:
            self.dark_s = 0.0
        return white, onset


def present_frames(
    panel: HilPanel, clock: Callable[[], float], latency: LatencyTrigger, rec: RunRecorder, state: RunState
) -> None:
    """Frames at the panel's rate until the run stops, each recorded with the sample it shows. A frame
    slot more than a period late is given up, not made up with a burst of frames."""
    period = panel.period_s
    k = 0
    flashes = _Flashes(latency, clock())
    t_next = clock()
    while not state.stop.is_set():
        t_next += period
        delay = t_next - clock()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            t_next = clock()
        with state.lock:
            latest = state.latest
        if latest is None:
            continue
        t_dev, t_host, w = latest
        white, onset = flashes.frame(clock(), w, period)
        t_p = panel.present(clock(), k & 0xFF, white)  # when it was presented (after the swap)
        rec.frame(
            {
                "index": k,
                "frame_id": k & 0xFF,
                "t_present": t_p,
                "t_sample_device": t_dev,
                "t_sample_host": t_host,
                "white": white,
                "onset": onset,
                "rate_dps": round(w, 2),
            }
        )
        k += 1
