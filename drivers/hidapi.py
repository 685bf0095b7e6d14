"""The one typed entry to hidapi: the PyPI ``hidapi`` wheel's extension modules (``hid``, ``hidraw``) ship
no type information, so the rest of riftd reaches them only through the Protocols here.

``HidDevice`` is what ``hid.device()`` returns (the calls riftd makes on a handle), ``HidModule`` the
module itself (``enumerate`` and ``device``); a stand-in such as ``riftd.sim.dk2.FakeHidModule``
satisfies them structurally. Signatures follow hidapi's ``hid.pyx`` (trezor/cython-hidapi): reads and
feature GETs return lists of ints, ``enumerate`` a list of dicts with the keys ``path``,
``vendor_id``, ``product_id``, ``serial_number``, ``release_number``, ``manufacturer_string``,
``product_string``, ``usage_page``, ``usage`` and ``interface_number``.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from typing import Protocol

__all__ = ["HidDevice", "HidModule", "load_hid"]


class HidDevice(Protocol):
    """A hidapi handle (``hid.device()``), with hid.pyx's conventions (cython-hidapi 0.14-0.16 over
    hidapi's ``linux/hid.c``): every call on an unopened or closed handle raises ValueError("not open");
    ``open_path`` raises OSError("open failed") (no errno: a permission problem is found on the node,
    ``riftd.drivers.discovery.node_problem``) and RuntimeError("already open"); ``read`` and
    ``get_feature_report`` raise OSError("read error") when hidapi returns -1; ``send_feature_report``
    returns hidapi's count (the bytes sent, report-id byte included) or -1, and never raises for a
    failed transfer. Buffer sizes include the report-id byte."""

    def open_path(self, path: bytes) -> None: ...
    def set_nonblocking(self, v: int) -> int: ...
    def get_manufacturer_string(self) -> str | None: ...
    def get_product_string(self) -> str | None: ...
    def get_serial_number_string(self) -> str | None: ...
    def read(self, max_length: int, timeout_ms: int = 0) -> Sequence[int]:
        """One IN report, or an empty sequence when none came within ``timeout_ms``."""
        ...

    def get_feature_report(self, report_id: int, max_length: int) -> Sequence[int]: ...
    def send_feature_report(self, data: bytes) -> int:
        """The number of bytes sent, or -1 when the transfer failed (no exception)."""
        ...

    def close(self) -> None: ...
    def error(self) -> str:
        """hidapi's last error for this handle, or the global one (why the last open failed) when it is
        not open (hid.pyx 0.15+)."""
        ...


class HidModule(Protocol):
    """The ``hid`` (or ``hidraw``) module: enumeration and handles."""

    def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> Sequence[Mapping[str, object]]: ...
    def device(self) -> HidDevice: ...


def load_hid(hid_module: HidModule | None = None) -> HidModule:
    """The hidapi module. On Linux the PyPI ``hidapi`` wheel has two: ``hidraw`` (kernel hidraw nodes:
    the usbhid driver stays bound, permissions are on /dev/hidrawN) and ``hid`` (libusb: detaches the
    kernel driver). riftd uses ``hidraw`` when present, as the udev rule and messages assume."""
    if hid_module is not None:
        return hid_module
    module: HidModule  # the untyped extension module, typed from here on
    if sys.platform.startswith("linux"):
        try:
            import hidraw

            module = hidraw
            return module
        except ImportError:
            pass
    import hid  # the hidapi package; ships its own libhidapi

    module = hid
    return module
