"""Every simulator and fake riftd ships, one of each thing, each naming the real behaviour it copies:

* the DK2 as hidapi shows it (``dk2``: the one fake device; what its IN reports hold is pluggable:
  a capture, or live reports from an IMU model, ``imu_reports``, on the headset's own clock,
  ``device_clock``), still for the FrameID loop (``latency_headset``, run in-process by
  ``latency_loop``) or following a rig (``headset``);
* the panel (``panel``: the one model, on the HIL bench's 75 Hz grid or scanning out a chosen delay
  after each present) and the photodiode probe watching it (``probe``; ``window_patch`` for a real
  window);
* synthetic DK2 captures from known motion (``dk2_capture``, with ``head_motion``, ``dk2_reports``,
  ``usbmon_events``) and synthetic IMU streams for the tracker (``motion``);
* the Grbl and servo rigs (``grbl``, ``servo``) and the pseudo-terminal they are served on
  (``pty_device``);
* the simulated HIL bench (``bench``), which the command line injects into ``riftd.hil``.

It may import ``riftd.core``, ``riftd.drivers``, ``riftd.tracking``, ``riftd.latency`` and ``riftd.hil``
(to stand in for real devices there); nothing but the command line and the tests import it.
"""
