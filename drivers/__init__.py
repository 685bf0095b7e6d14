"""Sensor links (installed as ``riftd.drivers``): the DK2 HID link, usbmon captures and their replay.

Everything here speaks the small interface in :mod:`riftd.core.sensor`; ``open_source(spec)`` is the
one way in (``dk2:``, ``dk2:serial=...``, ``replay:PATH?speed=1&loop=1``, a bare capture path; more
schemes with :func:`riftd.drivers.registry.register_scheme`). This package never imports the daemon
side of riftd.
"""

from riftd.drivers.registry import open_source, register_scheme

__all__ = ["open_source", "register_scheme"]
