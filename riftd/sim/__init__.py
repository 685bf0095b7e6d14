"""Every simulator and fake riftd ships, one of each thing: the DK2 as hidapi shows it (``dk2``), synthetic
DK2 captures (``dk2_capture``) from known motion (``motion``), the headset that follows a rig
(``headset``), the latency headset (``latency_headset``), the panel (``panel``), the Grbl and servo rigs
(``grbl``, ``servo``), the photodiode probe (``probe``) and the pseudo-terminal they are served on
(``pty_device``). Each names the real behaviour it copies.

It may import ``riftd.core``, ``riftd.drivers``, ``riftd.tracking``, ``riftd.latency`` and ``riftd.hil``
(to stand in for real devices there); nothing but the command line and the tests import it.
"""
