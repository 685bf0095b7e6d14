"""Hardware in the loop: a motion rig and a light probe give physical ground truth for tracking and for
motion-to-photon latency (``riftd hil``). See docs/hil.md.

It imports ``riftd.core``, ``riftd.drivers``, ``riftd.render`` (the probe window), ``riftd.tracking`` and
``riftd.latency``. It never imports ``riftd.sim``: the command injects a simulated bench when asked for one.
"""
