"""Fill a DeviceInfo from the feature reports a DK2 answered (live at open, or from a capture)."""

from __future__ import annotations

import logging
from collections.abc import Iterable

from riftd.drivers.dk2 import codec

from riftd.core.sensor import DeviceInfo

log = logging.getLogger("riftd.drivers")

_FIELDS = {
    2: "config",
    4: "range",
    3: "calibrate",
    9: "display_info",
    22: "lens_distortion",
    21: "gyro_offset",
}


def device_info_from_features(answers: Iterable[bytes], info: DeviceInfo | None = None) -> DeviceInfo:
    """Decode each GET answer into its DeviceInfo field; undecodable answers are logged and skipped.

    The USB serial string of a DK2 is its 20-character UUID (docs/dk2-protocol.md 3.19), so ``serial`` is the
    UUID when known, else the 12-character Serial report.
    """
    info = info or DeviceInfo()
    serial12 = None
    for data in answers:
        if not data:
            continue
        try:
            rep = codec.decode_report(bytes(data))
        except codec.MalformedReport as exc:
            log.warning("ignoring undecodable feature report %d: %s", data[0], exc.detail)
            continue
        rid = data[0]
        if rid in _FIELDS:
            setattr(info, _FIELDS[rid], rep)
        elif rid == 20:
            info.temperature.append(rep)
        elif rid == 19:
            info.uuid = rep
            if rep.text:
                info.serial = rep.text
        elif rid == 10:
            serial12 = rep.text or None
    if info.serial is None and serial12:
        info.serial = serial12
    return info
