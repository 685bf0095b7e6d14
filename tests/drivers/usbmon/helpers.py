"""What the usbmon tests write into their captures."""

from __future__ import annotations

import numpy as np
from riftd.drivers.usbmon import CaptureWriter
from riftd.drivers.usbmon import header as h

T0 = 1_767_225_600_000_000_000  # 2026-01-01 00:00:00 UTC, in ns


def report(i: int) -> bytes:
    """A 64-byte DK2 tracker report (id 11) with seeded random contents."""
    return bytes([11]) + np.random.default_rng(i).integers(0, 256, 63, dtype=np.uint8).tobytes()


def write_mouse_poll(w: CaptureWriter, t: int, lead_ns: int) -> None:
    """Another device's interrupt poll on the same endpoint number (1:5, EP 0x81, 8 bytes): its
    submit ``lead_ns`` before its completion at ``t``, which a reader must not take for the DK2's."""
    uid = w.write_urb(t - lead_ns, urb_type=h.URB_SUBMIT, xfer=h.XFER_INTERRUPT, ep=0x81, length=8, devnum=5)
    w.write_urb(
        t, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=0x81, data=bytes(8), devnum=5, urb_id=uid
    )
