"""The one typed entry to pyusb (``usb``, no type information) and its libusb backend
(``libusb_package``): USB-level enumeration for ``riftd doctor``.

``find_devices`` is ``usb.core.find(find_all=True, idVendor=...)`` with the bundled libusb as backend;
the attributes riftd reads of each device (``bus``, ``address``, ``idVendor``, ``idProduct``) are
copied into a plain ``UsbId``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

__all__ = ["UsbBackend", "UsbId", "UsbUnavailable", "default_backend", "find_devices"]


class UsbUnavailable(RuntimeError):
    """pyusb has no libusb backend (the message says what to install)."""


class UsbBackend(Protocol):
    """A pyusb backend object (``usb.backend.IBackend``): only passed through to pyusb."""


@dataclass(frozen=True)
class UsbId:
    """Where a USB device sits and what it says it is."""

    bus: int
    address: int
    vendor_id: int
    product_id: int


def default_backend() -> UsbBackend:
    """libusb_package's bundled libusb-1.0 (these machines have no system libusb)."""
    try:
        import libusb_package

        backend: UsbBackend | None = libusb_package.get_libusb1_backend()
    except ImportError:
        backend = None
    if backend is None:
        raise UsbUnavailable(
            "no libusb backend for pyusb: pip install libusb-package (or install libusb-1.0)"
        )
    return backend


def find_devices(vendor_id: int, backend: UsbBackend | None = None) -> list[UsbId]:
    """Every USB device with ``vendor_id``; ``backend`` None: :func:`default_backend`."""
    try:
        import usb.core
    except ImportError as exc:  # pragma: no cover - pyusb is a runtime dependency
        raise UsbUnavailable(f"pyusb is not installed ({exc}); pip install pyusb libusb-package") from exc
    if backend is None:
        backend = default_backend()
    try:
        found = list(usb.core.find(find_all=True, idVendor=vendor_id, backend=backend))
    except usb.core.NoBackendError as exc:
        raise UsbUnavailable(f"pyusb found no libusb backend: {exc}") from exc
    return [UsbId(int(d.bus), int(d.address), int(d.idVendor), int(d.idProduct)) for d in found]
