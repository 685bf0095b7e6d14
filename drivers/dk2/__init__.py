"""Oculus Rift DK2 sensor protocol: ``codec`` (bytes <-> report dataclasses), ``vectorized`` (numpy
decoding of many IN reports), ``stream`` (IN reports -> unwrapped per-sample records). Submodules are
imported on demand so that importing this package stays cheap."""
