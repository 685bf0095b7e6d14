"""Linux usbmon captures (pcapng native; pcap, link types 189/220 and gzip read too).

``read_capture(path, device=None) -> Capture`` streams a capture and selects one DK2's IN reports and
feature transfers (memory follows what it keeps, not the file);
``CaptureWriter(path)`` records them in the same form as dumpcap, so Wireshark shows the HID data.
"""

from riftd.drivers.usbmon.container import DEFAULT_MAX_CAPTURE_BYTES, max_capture_bytes
from riftd.drivers.usbmon.header import LINKTYPE_USB_LINUX, LINKTYPE_USB_LINUX_MMAPPED
from riftd.drivers.usbmon.reader import Capture, CaptureCounts, CaptureError, UsbPacket, read_capture
from riftd.drivers.usbmon.writer import (
    BackgroundCaptureWriter,
    CaptureWriteError,
    CaptureWriter,
    device_descriptor,
)

__all__ = [
    "DEFAULT_MAX_CAPTURE_BYTES",
    "LINKTYPE_USB_LINUX",
    "LINKTYPE_USB_LINUX_MMAPPED",
    "BackgroundCaptureWriter",
    "Capture",
    "CaptureCounts",
    "CaptureError",
    "CaptureWriteError",
    "CaptureWriter",
    "UsbPacket",
    "device_descriptor",
    "max_capture_bytes",
    "read_capture",
]
