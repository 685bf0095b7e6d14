"""Find Oculus devices: the DK2's HID interface (hidapi) for the link, all 2833:* USB devices (pyusb)
for `riftd doctor`, and what stands in the way (node permissions, look-alike devices).

A DK2 is accepted only as VID:PID 2833:0021 with manufacturer "Oculus VR, Inc." on interface 0:
other vendors reuse Oculus IDs (docs/dk2-protocol.md 1.1; OpenHMD and Monado check the string too).
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from importlib import resources
from typing import Any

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
UDEV_RULE_NAME = "70-riftd.rules"


def udev_rules_source() -> str:
    """Where the shipped udev rule file is (installed with riftd), for messages."""
    try:
        return str(resources.files("riftd.configs").joinpath("udev", UDEV_RULE_NAME))
    except (ModuleNotFoundError, TypeError):
        return f"configs/udev/{UDEV_RULE_NAME}"


def permission_fix() -> str:
    src = udev_rules_source()
    return (
        f"install the udev rule that gives the logged-in user access: sudo cp {src} /etc/udev/rules.d/ && "
        "sudo udevadm control --reload-rules && sudo udevadm trigger, then unplug and replug the headset "
        "(see docs/drivers.md)"
    )


_LIBUSB_PATH = re.compile(r"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4}):([0-9a-fA-F]{2})$")


def hidraw_node(path: bytes | str | None) -> str | None:
    """The device node behind a hidapi path: /dev/hidrawN (hidraw backend), or /dev/bus/usb/BBB/DDD for
    the libusb backend's "bus:address:interface" paths; None when unknown."""
    if path is None:
        return None
    p = path.decode(errors="replace") if isinstance(path, bytes) else path
    if p.startswith("/dev/"):
        return p
    m = _LIBUSB_PATH.match(p)
    if m:
        return f"/dev/bus/usb/{int(m.group(1), 16):03d}/{int(m.group(2), 16):03d}"
    return None


def node_problem(node: str | None) -> str | None:
    """Why this process cannot open a device node read/write, or None if it can (or is unknown)."""
    if not node:
        return None
    if not os.path.exists(node):
        return f"{node} does not exist"
    if not os.access(node, os.R_OK | os.W_OK):
        st = os.stat(node)
        return f"no read/write permission on {node} (mode {st.st_mode & 0o777:o}, owner uid {st.st_uid} gid {st.st_gid})"
    return None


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


def _load_hid(hid_module: Any = None) -> Any:
    """The hidapi module. On Linux the PyPI ``hidapi`` wheel has two: ``hidraw`` (kernel hidraw nodes:
    the usbhid driver stays bound, permissions are on /dev/hidrawN) and ``hid`` (libusb: detaches the
    kernel driver). riftd uses ``hidraw`` when present, as the udev rule and messages assume."""
    if hid_module is not None:
        return hid_module
    if sys.platform.startswith("linux"):
        try:
            import hidraw

            return hidraw
        except ImportError:
            pass
    import hid  # the hidapi package; ships its own libhidapi

    return hid


def enumerate_hid(hid_module: Any = None) -> list[HidCandidate]:
    """Every HID interface with the Oculus vendor id, each marked accepted or not (with the reason)."""
    hid = _load_hid(hid_module)
    out = []
    for d in hid.enumerate(OCULUS_VID, 0):
        pid = int(d.get("product_id", 0))
        manu = d.get("manufacturer_string") or None
        iface = int(d.get("interface_number", -1))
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
        path = d.get("path") or b""
        out.append(
            HidCandidate(
                path=path if isinstance(path, bytes) else str(path).encode(),
                node=hidraw_node(path),
                vendor_id=int(d.get("vendor_id", OCULUS_VID)),
                product_id=pid,
                manufacturer=manu,
                product=d.get("product_string") or None,
                serial=d.get("serial_number") or None,
                interface=iface,
                accepted=ok,
                reason=why,
            )
        )
    return out


def find_headsets(hid_module: Any = None) -> list[HidCandidate]:
    """The DK2 sensor interfaces present (usually zero or one), sorted by path for a stable choice."""
    return sorted((c for c in enumerate_hid(hid_module) if c.accepted), key=lambda c: c.path)


@dataclass
class UsbDevice:
    bus: int
    address: int
    vendor_id: int
    product_id: int
    name: str
    node: str
    problem: str | None  # permission problem on the /dev/bus/usb node, None if fine


class UsbUnavailable(RuntimeError):
    """pyusb has no libusb backend (the message says what to install)."""


def list_usb_devices(backend: Any = None) -> list[UsbDevice]:
    """All USB devices with the Oculus vendor id (pyusb through libusb_package's bundled libusb)."""
    try:
        import usb.core
    except ImportError as exc:  # pragma: no cover - pyusb is a runtime dependency
        raise UsbUnavailable(f"pyusb is not installed ({exc}); pip install pyusb libusb-package") from exc
    if backend is None:
        try:
            import libusb_package

            backend = libusb_package.get_libusb1_backend()
        except ImportError:
            backend = None
        if backend is None:
            raise UsbUnavailable(
                "no libusb backend for pyusb: pip install libusb-package (or install libusb-1.0)"
            )
    try:
        devs = list(usb.core.find(find_all=True, idVendor=OCULUS_VID, backend=backend))
    except usb.core.NoBackendError as exc:
        raise UsbUnavailable(f"pyusb found no libusb backend: {exc}") from exc
    out = []
    for d in devs:
        node = f"/dev/bus/usb/{int(d.bus):03d}/{int(d.address):03d}"
        name = KNOWN_PIDS.get(int(d.idProduct), "unknown Oculus device")
        out.append(
            UsbDevice(
                int(d.bus), int(d.address), int(d.idVendor), int(d.idProduct), name, node, node_problem(node)
            )
        )
    return sorted(out, key=lambda u: (u.bus, u.address))
