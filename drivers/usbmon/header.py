"""The Linux usbmon per-URB header (binary API, ``struct usbmon_packet``) and pcap link types.

Two link types carry it: 189 ``LINKTYPE_USB_LINUX`` (the first 48 bytes) and 220
``LINKTYPE_USB_LINUX_MMAPPED`` (64 bytes: adds interval, start_frame, xfer_flags, ndesc). Fields are
in the capturing host's byte order, which pcap/pcapng files record in their section/file header.
Source: Linux Documentation/usb/usbmon.rst and the tcpdump.org link-type registry.
"""

from __future__ import annotations

import struct

import numpy as np

LINKTYPE_USB_LINUX = 189
LINKTYPE_USB_LINUX_MMAPPED = 220
HEADER_LEN = {LINKTYPE_USB_LINUX: 48, LINKTYPE_USB_LINUX_MMAPPED: 64}

# URB event types (``type``) and transfer types (``xfer_type``).
URB_SUBMIT = ord("S")
URB_COMPLETE = ord("C")
URB_ERROR = ord("E")
XFER_ISO, XFER_INTERRUPT, XFER_CONTROL, XFER_BULK = 0, 1, 2, 3

# flag_setup: 0 = the setup bytes are valid, '-' = not a setup stage.
SETUP_PRESENT = 0
SETUP_ABSENT = ord("-")
# flag_data: 0 = data captured; '<' = IN URB at submit (no data yet); '>' = OUT URB at completion.
DATA_PRESENT = 0
DATA_IN_PENDING = ord("<")
DATA_OUT_DONE = ord(">")

# USB HID class requests (HID 1.11 section 7.2) and the standard GET_DESCRIPTOR.
HID_GET_REPORT = 0x01
HID_SET_REPORT = 0x09
REQTYPE_CLASS_IFACE_IN = 0xA1
REQTYPE_CLASS_IFACE_OUT = 0x21
REQTYPE_STD_DEVICE_IN = 0x80
GET_DESCRIPTOR = 0x06
REPORT_TYPE_FEATURE = 0x03
DESCRIPTOR_DEVICE = 0x01

_STRUCT = {"<": struct.Struct("<QBBBBHBBqiiII8siiII"), ">": struct.Struct(">QBBBBHBBqiiII8siiII")}
assert _STRUCT["<"].size == 64


def header_dtype(byteorder: str = "<", linktype: int = LINKTYPE_USB_LINUX_MMAPPED) -> np.dtype:
    """numpy view of the header, for decoding thousands of packets at once."""
    e = byteorder
    fields = [
        ("urb_id", e + "u8"),
        ("urb_type", "u1"),
        ("xfer", "u1"),
        ("ep", "u1"),
        ("dev", "u1"),
        ("bus", e + "u2"),
        ("flag_setup", "u1"),
        ("flag_data", "u1"),
        ("ts_sec", e + "i8"),
        ("ts_usec", e + "i4"),
        ("status", e + "i4"),
        ("length", e + "u4"),
        ("len_cap", e + "u4"),
        ("setup", "u1", (8,)),
    ]
    if linktype == LINKTYPE_USB_LINUX_MMAPPED:
        fields += [
            ("interval", e + "i4"),
            ("start_frame", e + "i4"),
            ("xfer_flags", e + "u4"),
            ("ndesc", e + "u4"),
        ]
    dt = np.dtype(fields)
    assert dt.itemsize == HEADER_LEN[linktype]
    return dt


def pack_header(
    *,
    urb_id: int,
    urb_type: int,
    xfer: int,
    ep: int,
    dev: int,
    bus: int,
    t_ns: int,
    status: int = 0,
    length: int = 0,
    len_cap: int = 0,
    setup: bytes | None = None,
    flag_data: int = DATA_PRESENT,
    interval: int = 0,
    linktype: int = LINKTYPE_USB_LINUX_MMAPPED,
    byteorder: str = "<",
) -> bytes:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    raw = _STRUCT[byteorder].pack(
        urb_id & 0xFFFFFFFFFFFFFFFF,
        urb_type,
        xfer,
        ep,
        dev,
        bus,
        SETUP_PRESENT if setup is not None else SETUP_ABSENT,
        flag_data,
        sec,
        nsec // 1000,
        status,
        length,
        len_cap,
        setup if setup is not None else bytes(8),
        interval,
        -1 if xfer != XFER_ISO else 0,
        0,
        0,
    )
    return raw[: HEADER_LEN[linktype]]


def setup_packet(bm_request_type: int, b_request: int, w_value: int, w_index: int, w_length: int) -> bytes:
    """The 8-byte control setup packet (USB 2.0 section 9.3; little-endian words)."""
    return struct.pack("<BBHHH", bm_request_type, b_request, w_value, w_index, w_length)
