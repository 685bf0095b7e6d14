"""What one scene's meshes may cost, from the config: ``[render] mesh_max_triangles`` and
``mesh_max_mib`` as the renderer's ``MeshLimits``, for every place riftd loads a scene (the render
process, the ``config.set`` check of ``render.scene``, ``riftd render``, ``riftd scene``).

The keys are set at start only (config file), so every load of one daemon run has the same bounds;
each bound's key goes into ``MeshLimits`` and so into the error of a scene past it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final

from riftd.daemon.config import Config

if TYPE_CHECKING:
    from riftd.render.mesh_data import MeshLimits

TRIANGLES_KEY: Final = "render.mesh_max_triangles"
MIB_KEY: Final = "render.mesh_max_mib"


def mesh_limits(config: Config) -> MeshLimits:
    """The scene bounds ``config`` sets (the node-graph bounds stay MeshLimits' own)."""
    from riftd.render.mesh_data import MeshLimits

    return MeshLimits(
        max_triangles=config[TRIANGLES_KEY],
        max_bytes=config[MIB_KEY] << 20,
        triangles_setting=TRIANGLES_KEY,
        bytes_setting=MIB_KEY,
    )
