"""Find USB/HID devices and what stands in the way of opening them: device-node permissions, the
udev rule riftd ships. Device families pick their own devices on top of this
(the DK2: ``riftd.drivers.dk2.discovery``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

from riftd.drivers.pyusb import UsbBackend, find_devices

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
class UsbDevice:
    bus: int
    address: int
    vendor_id: int
    product_id: int
    name: str
    node: str
    problem: str | None  # permission problem on the /dev/bus/usb node, None if fine


def list_usb_devices(
    vendor_id: int, names: Mapping[int, str], backend: UsbBackend | None = None
) -> list[UsbDevice]:
    """All USB devices with ``vendor_id`` (pyusb through libusb_package's bundled libusb), named from
    ``names`` (product id -> what it is). Raises ``riftd.drivers.pyusb.UsbUnavailable`` without a
    libusb backend."""
    out = []
    for d in find_devices(vendor_id, backend):
        node = f"/dev/bus/usb/{d.bus:03d}/{d.address:03d}"
        name = names.get(d.product_id, f"unknown device {vendor_id:04x}:{d.product_id:04x}")
        out.append(UsbDevice(d.bus, d.address, d.vendor_id, d.product_id, name, node, node_problem(node)))
    return sorted(out, key=lambda u: (u.bus, u.address))
