"""What a source knows about the device behind it (``SensorSource.device``).

The identity fields are common to every USB device; the feature-report fields hold the decoded
reports of the device family (for a DK2 the codec dataclasses, filled by
``riftd.drivers.dk2.features.device_info_from_features``). ``as_dict`` is the JSON view the socket
API serves.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np


@dataclass
class DeviceInfo:
    """What the source knows about the headset; the feature-report fields hold codec dataclasses."""

    vendor_id: int = 0x2833
    product_id: int = 0x0021
    manufacturer: str | None = None
    product: str | None = None
    serial: str | None = None
    path: str | None = None
    uuid: Any = None
    config: Any = None
    range: Any = None
    calibrate: Any = None
    display_info: Any = None
    lens_distortion: Any = None
    temperature: list[Any] = field(default_factory=list)
    gyro_offset: Any = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly view (dataclasses become dicts, bytes become hex)."""

        def conv(v: Any) -> Any:
            if is_dataclass(v) and not isinstance(v, type):
                return {f.name: conv(getattr(v, f.name)) for f in fields(v)}
            if isinstance(v, bytes | bytearray):
                return v.hex()
            if isinstance(v, list | tuple):
                return [conv(x) for x in v]
            if isinstance(v, np.generic):
                return v.item()
            return v

        return {f.name: conv(getattr(self, f.name)) for f in fields(self)}
