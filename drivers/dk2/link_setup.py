"""The settings the live link writes at every open, each read back: Config (flags as one whole value,
PacketInterval 0) and, when asked, the accelerometer Range (docs/dk2-protocol.md 3.2, 3.4).

Both take the link's ``set_feature`` (raises ``SensorError``, ``SetFailed`` when hidapi returns -1) and
``get`` (the answer, or None when the GET failed).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import Dk2Reports

from riftd.core.sensor import SensorError

log = logging.getLogger("riftd.drivers.link")

CONFIG_WANTED_FLAGS = 0x2C  # UseCalibration | AutoCalibration | CommandKeepAlive (FW power-on default)
#: Config bits riftd keeps as the headset has them: OverridePower (bit 7) is a hardware setting the
#: firmware stores in EEPROM (docs/dk2-protocol.md 3.2). Every other bit is written as CONFIG_WANTED_FLAGS
#: has it: UseRaw (bit 0) would stream raw ADC counts, not 1e-4 SI units.
CONFIG_KEPT_FLAGS = 0x80
CONFIG_USE_RAW = 0x01

SetFeature = Callable[[bytes], None]
GetFeature = Callable[[int], "bytes | None"]


def _read_back(cls: type[codec.Config] | type[codec.Range], get: GetFeature) -> object | None:
    back = get(cls.REPORT_ID)
    try:
        return codec.decode_as(cls, back) if back else None
    except codec.MalformedReport:
        return None


def ensure_config(reports: Dk2Reports, set_feature: SetFeature, get: GetFeature) -> None:
    """Write the Config flags as one whole value (OR-ing in bits would keep a UseRaw another program
    left set) and PacketInterval 0, then read them back: a headset that stays in raw mode is refused."""
    cfg = reports.config
    if cfg is None:
        return
    flags = CONFIG_WANTED_FLAGS | (cfg.flags & CONFIG_KEPT_FLAGS)
    if cfg.flags == flags and cfg.packet_interval == 0:
        return
    new = dataclasses.replace(cfg, flags=flags, packet_interval=0)
    log.info(
        "setting DK2 Config flags %#x -> %#x, packet interval %d -> 0", cfg.flags, flags, cfg.packet_interval
    )
    set_feature(codec.encode_report(new))
    got = _read_back(codec.Config, get)
    if not isinstance(got, codec.Config):
        log.warning("DK2 Config: set flags %#x, but the read-back is unreadable; assuming them", flags)
        got = new
    elif got.flags & CONFIG_USE_RAW:
        raise SensorError(
            f"the DK2 stays in raw mode (Config flags {got.flags:#04x} after writing {flags:#04x}): it "
            "would stream raw ADC counts instead of SI units. Power-cycle the headset."
        )
    elif (got.flags, got.packet_interval) != (flags, 0):
        log.warning(
            "DK2 Config: wrote flags %#x, packet interval 0; the headset reports %#x, %d",
            flags,
            got.flags,
            got.packet_interval,
        )
    reports.config = got


def ensure_range(reports: Dk2Reports, want: int, set_feature: SetFeature, get: GetFeature) -> None:
    """SET the accelerometer full scale ``want`` (g) and read it back into ``reports``."""
    rng = reports.range
    if rng is None or rng.accel_range_g == want:
        return
    set_feature(codec.encode_report(dataclasses.replace(rng, accel_range_g=want)))
    got = _read_back(codec.Range, get)
    if not isinstance(got, codec.Range) or got.accel_range_g != want:
        log.warning(
            "DK2 Range: asked for +-%d g, the headset reports %s",
            want,
            f"+-{got.accel_range_g} g" if isinstance(got, codec.Range) else "nothing readable",
        )
    else:
        log.info("DK2 accelerometer range +-%d g -> +-%d g", rng.accel_range_g, want)
    if isinstance(got, codec.Range):
        reports.range = got  # what the headset says it uses (the tracker's clip level comes from it)
