"""The process: the ``riftd`` entry point, its commands (``commands/``), what ``run`` and ``replay`` share
(``service``), the demo, and the benchmarks (``bench/``).

This is the composition root: the one layer that may import every other one.
"""
