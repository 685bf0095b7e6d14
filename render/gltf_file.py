"""The one typed wrapper of pygltflib (which ships no type information): glTF 2.0 files in and out as
plain JSON objects and the binary chunk.

pygltflib reads the container (.gltf JSON or .glb with its chunks) and writes .glb files; everything
else (accessors, nodes, materials) is decoded by render/gltf_reader.py from the JSON returned here,
checking every field's type as it goes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pygltflib

from riftd.core.contracts import JsonObject


class GltfFileError(ValueError):
    """The file is not a readable glTF 2.0 container (the message says what pygltflib hit)."""


@dataclass(frozen=True)
class GltfFile:
    """A loaded file: its JSON document and the .glb binary chunk (None: a .gltf, or a .glb without one)."""

    doc: JsonObject
    blob: bytes | None


def read_gltf(path: Path) -> GltfFile:
    """The file's JSON (with the glTF defaults pygltflib fills in) and binary chunk, or GltfFileError."""
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as exc:  # pygltflib raises whatever its JSON/struct decoding hits
        raise GltfFileError(f"not a readable glTF 2.0 file ({type(exc).__name__}: {exc})") from None
    if gltf is None:
        raise GltfFileError("not a readable glTF 2.0 file")
    try:
        doc = json.loads(gltf.to_json())
        blob = gltf.binary_blob()
    except Exception as exc:  # values its encoder cannot write back as JSON
        raise GltfFileError(f"not a readable glTF 2.0 file ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise GltfFileError("not a readable glTF 2.0 file (the JSON is not an object)")
    return GltfFile(doc, bytes(blob) if blob is not None else None)


def write_glb(path: Path, doc: JsonObject, blob: bytes) -> None:
    """Write ``doc`` (a glTF 2.0 JSON object whose buffer 0 is the binary chunk) and ``blob`` as .glb."""
    gltf = pygltflib.GLTF2.from_json(json.dumps(doc))
    gltf.set_binary_blob(blob)
    gltf.save_binary(str(path))
