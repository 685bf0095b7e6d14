"""Simulated bench hardware: rigs on a pty (Grbl 1.1, the servo protocol), a DK2 whose IMU follows a rig,
a panel and a photodiode probe. They let ``riftd hil`` run the whole loop with no hardware, and the
tests check that the report recovers what was injected."""
