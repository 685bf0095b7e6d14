"""Open Sound Control: one message ``/riftd/pose`` per pose with the arguments t, qw, qx, qy, qz.

``t`` is the device time of the newest sample fused (seconds, as in the socket API's pose and
``riftd replay --trace``), sent as an OSC 64-bit double so that hours of run time keep microseconds;
the quaternion (w, x, y, z; head -> world, README "Frames and conventions") as 32-bit floats, the
type every OSC receiver reads. Type tags: ``,dffff``.
"""

from __future__ import annotations

from pythonosc.osc_message_builder import OscMessageBuilder

from riftd.core.contracts import PoseSnapshot
from riftd.outputs.base import PoseOutput

DEFAULT_PORT = 9000  # a common OSC listening port; give the receiver's port explicitly
ADDRESS = "/riftd/pose"


def encode(pose: PoseSnapshot) -> bytes:
    msg = OscMessageBuilder(address=ADDRESS)
    msg.add_arg(float(pose.t_device_s), OscMessageBuilder.ARG_TYPE_DOUBLE)
    for v in pose.q:
        msg.add_arg(float(v), OscMessageBuilder.ARG_TYPE_FLOAT)
    return bytes(msg.build().dgram)


OUTPUT = PoseOutput(DEFAULT_PORT, encode)
