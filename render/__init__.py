"""The lens-matched raycaster (installed as ``riftd.render``): DK2 optics, scenes, GLSL compute.

This package never imports the daemon side of riftd.
"""
