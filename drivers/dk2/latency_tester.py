"""The DK2's latency tester: ReadPixel in the Display feature report (13).

With ReadPixel on, every IN report carries the FrameID (green value of the top-left pixel) of the last
frame scanned out (docs/dk2-protocol.md), which is what riftd's latency measurement matches. This is
device I/O, so it lives with the driver; the daemon reaches it through
``SensorSource.latency_tester()`` when ``source.capabilities.latency_tester`` is set.
"""

from __future__ import annotations

import logging
from typing import Protocol

log = logging.getLogger("riftd.drivers.dk2.latency_tester")


class FeatureReports(Protocol):
    """What the switch needs of a source: feature report GET and SET."""

    def get_feature(self, report_id: int) -> bytes: ...
    def set_feature(self, data: bytes) -> None: ...


DISPLAY_REPORT_ID = 13


class ReadPixelSwitch:
    """Turns on ReadPixel (Display report 13, flags bit 10) at open and puts the previous report back.

    Read-modify-write (GET, change one bit, SET), as ouvrt does, so brightness, persistence and the
    other panel settings stay as the user had them. ``restore`` SETs the exact bytes read at ``enable``
    and only when ``enable`` changed something. Works on any SensorSource (replay records and ignores
    the SET). Failures are logged and reported, never raised: without ReadPixel riftd still runs, it
    only cannot measure latency.
    """

    def __init__(self, source: FeatureReports):
        self.source = source
        self.previous: bytes | None = None
        self.changed = False
        self.error: str | None = None

    def enable(self) -> bool:
        from riftd.drivers.dk2.codec import Display, MalformedReport, decode_as, encode_report

        try:
            raw = bytes(self.source.get_feature(DISPLAY_REPORT_ID))
            display = decode_as(Display, raw)
            if self.previous is None:  # what the user had: kept from the first enable (reconnects re-enable)
                self.previous = raw[: len(encode_report(display))]
            if display.read_pixel:
                log.info("ReadPixel already on: FrameID latency measurement active")
                return True
            self.source.set_feature(encode_report(display.with_flags(read_pixel=True)))
            self.changed = True
            log.info("ReadPixel enabled in the Display report: FrameID latency measurement active")
            return True
        except (NotImplementedError, OSError, ValueError, MalformedReport) as exc:
            self.error = f"could not enable ReadPixel (Display report 13): {exc}"
        except Exception as exc:  # SensorError and hidapi's plain exceptions
            self.error = f"could not enable ReadPixel (Display report 13): {exc}"
        log.warning("%s: latency will not be measured", self.error)
        return False

    def restore(self) -> None:
        if not self.changed or self.previous is None:
            return
        try:
            self.source.set_feature(self.previous)
            self.changed = False
            log.info("Display report restored (ReadPixel back off)")
        except Exception as exc:  # the headset may be gone already: say so, do not mask the exit
            log.warning("could not restore the Display report 13: %s", exc)

    def __enter__(self) -> ReadPixelSwitch:
        self.enable()
        return self

    def __exit__(self, *exc: object) -> None:
        self.restore()
