"""Find the DK2: its HID interface (hidapi) for the link, and every Oculus USB device (pyusb) for
`riftd doctor`, marking look-alikes.

A DK2 is accepted only as VID:PID 2833:0021 with manufacturer "Oculus VR, Inc." on interface 0:
other vendors reuse Oculus IDs (docs/dk2-protocol.md 1.1; OpenHMD and Monado check the string too).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from riftd.drivers.discovery import UsbDevice, hidraw_node, list_usb_devices
from riftd.drivers.hidapi import HidModule, load_hid
from riftd.drivers.pyusb import UsbBackend

OCULUS_VID = 0x2833
DK2_PID = 0x0021
DK2_MANUFACTURER = "Oculus VR, Inc."
KNOWN_PIDS = {
    0x0021: "Rift DK2 headset (HMD, HID sensor)",
    0x2021: "Rift DK2 internal USB hub",
    0x0201: "DK2 positional tracker (camera)",
    0x0001: "Rift DK1 tracker",
    0x0031: "Rift CV1 headset",
    0x0211: "CV1 sensor",
    0x1001: "sensor bootloader",
}


@dataclass
class HidCandidate:
    """One Oculus HID interface hidapi enumerated, and whether the link would use it."""

    path: bytes
    node: str | None
    vendor_id: int
    product_id: int
    manufacturer: str | None
    product: str | None
    serial: str | None
    interface: int
    accepted: bool
    reason: str  # why accepted/rejected, in words


def _int(entry: Mapping[str, object], key: str, default: int) -> int:
    v = entry.get(key, default)
    return v if isinstance(v, int) else default


def _text(entry: Mapping[str, object], key: str) -> str | None:
    v = entry.get(key)
    return v if isinstance(v, str) and v else None


def enumerate_hid(hid_module: HidModule | None = None) -> list[HidCandidate]:
    """Every HID interface with the Oculus vendor id, each marked accepted or not (with the reason)."""
    hid = load_hid(hid_module)
    out = []
    for d in hid.enumerate(OCULUS_VID, 0):
        pid = _int(d, "product_id", 0)
        manu = _text(d, "manufacturer_string")
        iface = _int(d, "interface_number", -1)
        if pid != DK2_PID:
            ok, why = False, f"not a DK2 HMD ({KNOWN_PIDS.get(pid, 'unknown product')})"
        elif manu != DK2_MANUFACTURER:
            ok, why = (
                False,
                f"manufacturer {manu!r} is not {DK2_MANUFACTURER!r} (a look-alike reusing Oculus IDs?)",
            )
        elif iface not in (0, -1):
            ok, why = False, f"interface {iface}, the DK2 sensor is interface 0"
        else:
            ok, why = True, "Rift DK2 sensor interface"
        raw = d.get("path") or b""
        path = raw if isinstance(raw, bytes) else str(raw).encode()
        out.append(
            HidCandidate(
                path=path,
                node=hidraw_node(path),
                vendor_id=_int(d, "vendor_id", OCULUS_VID),
                product_id=pid,
                manufacturer=manu,
                product=_text(d, "product_string"),
                serial=_text(d, "serial_number"),
                interface=iface,
                accepted=ok,
                reason=why,
            )
        )
    return out


def find_headsets(hid_module: HidModule | None = None) -> list[HidCandidate]:
    """The DK2 sensor interfaces present (usually zero or one), sorted by path for a stable choice."""
    return sorted((c for c in enumerate_hid(hid_module) if c.accepted), key=lambda c: c.path)


def list_oculus_usb_devices(backend: UsbBackend | None = None) -> list[UsbDevice]:
    """All USB devices with the Oculus vendor id, named (HMD, hub, camera, ...)."""
    return list_usb_devices(OCULUS_VID, KNOWN_PIDS, backend)
