"""The daemon's core: the pipeline (a reader loop, a frame loop, and the read-only view the API uses),
frame slots, sample accounting, snapshots, the runtime config, CPU priorities, the render process and
its supervisor, presentation and the latency stage.

It composes ``riftd.core``, ``riftd.render``, ``riftd.tracking`` and ``riftd.latency``, and speaks to
sources only through the device-neutral interface (``riftd.core.sensor``): it never names a device family,
never imports the API that serves it, the command line, the simulators or the bench.
"""
