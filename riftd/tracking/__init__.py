"""Head tracking: VQF orientation fusion behind input guards, pose history, prediction, neck model.

See docs/tracking.md for the frames (head = DK2 IMU frame +X right, +Y up, +Z toward the wearer; world
right-handed, +Y up, -Z forward at recenter; q = (w, x, y, z) rotating head vectors into the world).
"""

from riftd.tracking.history import PoseOutOfWindow
from riftd.tracking.neck import NeckModel
from riftd.tracking.params import COUNTER_NAMES, MODES, TrackerParams
from riftd.tracking.tracker import PoseSample, Tracker

DEFAULT_MODE = "6d"

__all__ = [
    "COUNTER_NAMES",
    "DEFAULT_MODE",
    "MODES",
    "NeckModel",
    "PoseOutOfWindow",
    "PoseSample",
    "Tracker",
    "TrackerParams",
]
