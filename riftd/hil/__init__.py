"""Hardware in the loop: a motion rig and a light probe give physical ground truth for tracking and for
motion-to-photon latency (``riftd hil``). See docs/hil.md."""
