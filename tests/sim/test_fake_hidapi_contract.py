"""The fake hidapi's contract: per method of the handle ``FakeHidModule.device()`` returns, the behaviour of
cython-hidapi it copies (``hid.pyx`` 0.14-0.16 over hidapi's ``linux/hid.c``), checked on the fake; what
needs no device (an unopened or closed handle, a missing path) is checked on the real ``hidraw`` and
``hid`` modules too, so the fake cannot drift from them unseen."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Protocol

import pytest
from riftd.drivers.dk2 import codec

from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidHandle, FakeHidModule

PATH = b"/dev/hidraw7"
KEEPALIVE = codec.encode_report(codec.KeepAliveMux(in_report=11, interval_ms=10_000))


class _Handle(Protocol):
    """What the fake's handle and hid.pyx's ``device`` both have (the calls checked here)."""

    def read(self, max_length: int, timeout_ms: int = 0) -> Sequence[int]: ...
    def get_feature_report(self, report_id: int, max_length: int) -> Sequence[int]: ...
    def send_feature_report(self, data: bytes) -> int: ...
    def set_nonblocking(self, v: int) -> int: ...
    def get_manufacturer_string(self) -> str | None: ...
    def get_product_string(self) -> str | None: ...
    def get_serial_number_string(self) -> str | None: ...
    def write(self, data: bytes) -> int: ...
    def error(self) -> str: ...
    def open_path(self, path: bytes) -> None: ...
    def close(self) -> None: ...


def _opened() -> tuple[FakeHidDevice, FakeHidHandle]:
    clk = FakeClock()
    dev = FakeHidDevice([codec.encode_report(codec.TrackerReport(num_samples=1))] * 3, clock=clk)
    h = FakeHidModule(dev).device()
    h.open_path(PATH)
    return dev, h


def _open_path() -> None:
    dev, h = _opened()
    with pytest.raises(RuntimeError, match="already open"):
        h.open_path(PATH)

    def deny() -> None:
        dev.permission_denied = True

    for setup in (deny, dev.unplug):
        setup()
        h2 = FakeHidModule(dev).device()
        with pytest.raises(OSError, match="open failed") as e:
            h2.open_path(PATH)
        assert e.value.errno is None and not isinstance(e.value, PermissionError)  # no errno reaches Python
    with pytest.raises(OSError, match="open failed"):
        FakeHidModule(dev).device().open_path(b"/dev/hidraw99")


def _read() -> None:
    dev, h = _opened()
    assert len(h.read(64, 10)) == 64
    assert len(h.read(16)) == 16  # hidraw copies at most the buffer
    h.read(64)
    assert h.read(64, 10) == []  # a timeout is 0 bytes, not an error
    dev.unplug()
    with pytest.raises(OSError, match="read error"):
        h.read(64, 10)


def _get_feature_report() -> None:
    dev, h = _opened()
    got = h.get_feature_report(2, 8)
    assert len(got) == codec.FEATURE_SIZES[2] == 7 and got[0] == 2  # the id byte is counted and returned
    assert len(h.get_feature_report(9, 8)) == 8  # at most max_length
    with pytest.raises(OSError, match="read error"):
        h.get_feature_report(99, 8)  # the device stalls it: -1
    dev.unplug()
    with pytest.raises(OSError, match="read error"):
        h.get_feature_report(2, 8)


def _send_feature_report() -> None:
    dev, h = _opened()
    assert h.send_feature_report(KEEPALIVE) == len(KEEPALIVE) == 6
    assert h.send_feature_report(bytes([99, 0, 0])) == -1  # stalled, no raise
    dev.fail_set_ids = {17}
    assert h.send_feature_report(KEEPALIVE) == -1
    dev.fail_set_ids = set()
    dev.unplug()
    assert h.send_feature_report(KEEPALIVE) == -1  # ENODEV: -1, no raise
    assert dev.sets == [KEEPALIVE] and dev.failed_sets == 2


def _strings() -> None:
    dev, h = _opened()
    assert h.get_manufacturer_string() == "Oculus VR, Inc."
    assert h.get_product_string() == "Rift DK2"
    assert isinstance(h.get_serial_number_string(), str)
    dev.unplug()
    strings: list[tuple[Callable[[], str], str]] = [
        (h.get_manufacturer_string, "manufacturer"),
        (h.get_product_string, "product"),
        (h.get_serial_number_string, "serial number"),
    ]
    for call, what in strings:
        with pytest.raises(OSError, match=f"get {what} string error"):
            call()


def _set_nonblocking() -> None:
    _dev, h = _opened()
    assert h.set_nonblocking(1) == 0  # linux/hid.c only stores the flag


def _close() -> None:
    _dev, h = _opened()
    h.close()
    h.close()  # idempotent
    for call in _calls(h):
        with pytest.raises(ValueError, match="not open"):
            call()


def _error() -> None:
    dev = FakeHidDevice()
    dev.permission_denied = True
    h = FakeHidModule(dev).device()
    assert h.error() == "Success"
    with pytest.raises(OSError):
        h.open_path(PATH)
    assert h.error() == "Failed to open a device with path '/dev/hidraw7': Permission denied"
    h.close()
    assert "Permission denied" in h.error()


def _calls(h: _Handle) -> list[Callable[[], object]]:
    """Every call on a handle that needs it open (hid.pyx's check on _c_hid)."""
    return [
        lambda: h.read(64, 10),
        lambda: h.get_feature_report(2, 8),
        lambda: h.send_feature_report(KEEPALIVE),
        lambda: h.set_nonblocking(1),
        lambda: h.get_manufacturer_string(),
        lambda: h.get_product_string(),
        lambda: h.get_serial_number_string(),
        lambda: h.write(b"\x00"),
    ]


#: method -> (the hidapi behaviour it copies, where it comes from, the check on the fake)
CONTRACT: dict[str, tuple[str, Callable[[], None]]] = {
    "open_path": (
        "OSError('open failed') without errno when hid_open_path returns NULL (missing node, EACCES); "
        "RuntimeError('already open') on an open handle - hid.pyx open_path",
        _open_path,
    ),
    "open": ("as open_path, by vendor and product id - hid.pyx open", _open_path),
    "read": (
        "[] when hid_read/hid_read_timeout return 0 (timeout); OSError('read error') on -1 (POLLHUP: "
        "unplugged); at most max_length bytes - hid.pyx read, linux/hid.c hid_read_timeout",
        _read,
    ),
    "get_feature_report": (
        "the report with its id byte (HIDIOCGFEATURE's count includes it), at most max_length; "
        "OSError('read error') on -1 - hid.pyx get_feature_report, linux/hid.c",
        _get_feature_report,
    ),
    "send_feature_report": (
        "the count hid_send_feature_report returns (bytes with the id byte) or -1, never an exception for "
        "a failed transfer - hid.pyx send_feature_report, linux/hid.c (HIDIOCSFEATURE)",
        _send_feature_report,
    ),
    "get_manufacturer_string": ("OSError('get manufacturer string error') on -1 - hid.pyx", _strings),
    "get_product_string": ("OSError('get product string error') on -1 - hid.pyx", _strings),
    "get_serial_number_string": ("OSError('get serial number string error') on -1 - hid.pyx", _strings),
    "set_nonblocking": ("returns hid_set_nonblocking's 0 - hid.pyx, linux/hid.c", _set_nonblocking),
    "close": (
        "idempotent; afterwards every call raises ValueError('not open') - hid.pyx close",
        _close,
    ),
    "write": ("ValueError('not open') when closed - hid.pyx write (the DK2 has no OUT endpoint)", _close),
    "error": (
        "hidapi's global error when not open ('Success' before any failure, then why the last open "
        "failed: the path and the errno's text), never an exception - hid.pyx 0.15+ error, linux/hid.c",
        _error,
    ),
}


@pytest.mark.parametrize("method", sorted(CONTRACT))
def test_each_fake_method_copies_the_named_hidapi_behaviour(method: str) -> None:
    _what, check = CONTRACT[method]
    check()


def test_every_method_of_the_fake_handle_names_its_hidapi_behaviour() -> None:
    handle = FakeHidModule().device()
    public = {n for n in dir(handle) if not n.startswith("_") and callable(getattr(handle, n))}
    assert public == set(CONTRACT)


def _real_modules() -> list[ModuleType]:
    out = []
    for name in ("hidraw", "hid"):
        try:
            out.append(importlib.import_module(name))
        except ImportError:
            continue
    return out


@pytest.mark.parametrize("backend", ["fake", "hidraw", "hid"])
def test_without_a_device_the_fake_and_the_real_library_agree(backend: str) -> None:
    h: _Handle
    if backend == "fake":
        h = FakeHidModule().device()
    else:
        found = [m for m in _real_modules() if m.__name__ == backend]
        if not found:
            pytest.skip(f"cython-hidapi's {backend} module is not installed (pip install hidapi)")
        h = found[0].device()
    for call in _calls(h):  # unopened: hid.pyx checks _c_hid first
        with pytest.raises(ValueError, match="not open"):
            call()
    assert isinstance(h.error(), str)
    with pytest.raises(OSError, match="open failed") as e:
        h.open_path(b"/dev/riftd-no-such-hidraw")
    assert e.value.errno is None
    if backend != "hid":  # the libusb backend words it its own way ("hid_open_path: device not found")
        assert h.error() == (
            "Failed to open a device with path '/dev/riftd-no-such-hidraw': No such file or directory"
        )
    h.close()
    h.close()
