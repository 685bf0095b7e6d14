"""The daemon's one door to device-specific driver code.

The rest of riftd/ speaks only the device-neutral interface (``riftd.drivers.base``) and opens sources
with ``riftd.drivers.open_source(spec)``. What it needs of one device family beyond that (the DK2's
feature-report codec, finding the headset, its ReadPixel latency-tester switch, the replay of DK2 captures, the synthetic
capture generator, the fake headset the latency simulation drives) is imported from here and from
nowhere else, so a layout test can hold the line and a new device family adds its names here.
Names resolve on first use: importing this module imports no driver.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    pass

#: name -> (module, attribute); attribute None means the module itself.
_NAMES: dict[str, tuple[str, str | None]] = {
    "dk2_codec": ("riftd.drivers.dk2.codec", None),
    "dk2_discovery": ("riftd.drivers.dk2.discovery", None),
    "dk2_synth": ("riftd.drivers.dk2.synth", None),
    "FEATURE_SIZES": ("riftd.drivers.dk2.codec", "FEATURE_SIZES"),
    "REPORT_NAMES": ("riftd.drivers.dk2.codec", "REPORT_NAMES"),
    "HOST_EPOCH_NS": ("riftd.drivers.dk2.synth", "HOST_EPOCH_NS"),
    "pack_tracker_reports": ("riftd.drivers.dk2.synth", "pack_tracker_reports"),
    "synth_capture": ("riftd.drivers.dk2.synth", "synth_capture"),
    "ReadPixelSwitch": ("riftd.drivers.dk2.latency_tester", "ReadPixelSwitch"),
    "FakeHidDevice": ("riftd.drivers.dk2.fake", "FakeHidDevice"),
    "FakeHidModule": ("riftd.drivers.dk2.fake", "FakeHidModule"),
    "Dk2Link": ("riftd.drivers.dk2.link", "Dk2Link"),
    "ReplaySource": ("riftd.drivers.dk2.replay", "ReplaySource"),
    "SampleStream": ("riftd.drivers.dk2.stream", "SampleStream"),
}

__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    try:
        module, attr = _NAMES[name]
    except KeyError:
        raise AttributeError(f"module 'riftd.devices' has no attribute {name!r}") from None
    mod = importlib.import_module(module)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value  # resolved once
    return value
