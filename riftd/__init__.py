"""riftd: DK2 sensor link, head tracking and lens-matched raycasting, served on a local socket.

The daemon side lives here; the sensor links are ``riftd.drivers`` (source folder ``drivers/``) and the
raycaster is ``riftd.render`` (``render/``). Those two never import the daemon side.
"""

__version__ = "0.1.0"
PROTOCOL_VERSION = 1
