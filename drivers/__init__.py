"""Sensor links (installed as ``riftd.drivers``): the DK2 HID link, usbmon captures and their replay.

Everything here speaks the small interface in :mod:`riftd.drivers.base`; the daemon sees nothing else.
This package never imports the daemon side of riftd.
"""
