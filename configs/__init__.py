"""Bundled configuration files (HMD optics, scenes, daemon defaults, udev, systemd); data only."""
