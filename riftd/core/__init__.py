"""The bottom layer: what every other layer may import, ``riftd.drivers`` and ``riftd.render`` included.

It holds the seams and the few mechanisms that must exist once: the sensor interface (``sensor``), the
daemon's contracts (``contracts``), the error types (``errors``), the one quaternion module (``quat``),
the one plugin registry (``registry``), the one TOML checker (``tomlschema``), structured logging
(``logs``) and file locations (``paths``). It imports nothing of riftd but the data in ``riftd.configs``.
"""
