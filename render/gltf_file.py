"""glTF 2.0 containers in and out: read as a plain JSON object and the binary chunk; written (.glb)
through the one typed wrapper of pygltflib (which ships no type information).

Reading does not go through pygltflib: its JSON decoding (dataclasses_json) takes about 0.4 ms a node,
38 s for a file of 100,000 nodes, before riftd could refuse it. The container is simple enough to read
here, to the letter of the glTF 2.0 specification (section 4.4, "Binary glTF Layout": a 12-byte header,
then a JSON chunk and an optional BIN chunk, each 8 bytes of length and type before its data); the
stdlib's JSON decoder reads the document. Everything else (accessors, nodes, materials) is decoded by
render/gltf_reader.py from the JSON returned here, checking every field's type as it goes.
"""

from __future__ import annotations

import json
import struct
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


# glTF 2.0 spec 4.4.2 "Header" and 4.4.3 "Chunks".
GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A  # "JSON"
CHUNK_BIN = 0x004E4942  # "BIN\0"


def _no_constant(name: str) -> object:
    raise ValueError(f"{name} is not JSON")


def _json(text: bytes) -> JsonObject:
    try:
        doc = json.loads(text.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError as exc:
        raise GltfFileError(f"the JSON is not UTF-8 (byte {exc.start})") from None
    except RecursionError:
        raise GltfFileError("the JSON is nested too deeply") from None
    except ValueError as exc:
        raise GltfFileError(f"not a readable glTF 2.0 file (JSON: {exc})") from None
    if not isinstance(doc, dict):
        raise GltfFileError("not a readable glTF 2.0 file (the JSON is not an object)")
    return doc


def read_gltf(data: bytes, binary: bool) -> GltfFile:
    """The file's JSON document and binary chunk, or GltfFileError. ``binary``: a .glb container,
    else .gltf JSON text. The caller reads the bytes (under riftd's safe-file rule)."""
    if not binary:
        return GltfFile(_json(data), None)
    if len(data) < 12:
        raise GltfFileError(f"not a .glb file ({len(data)} bytes, shorter than its 12-byte header)")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise GltfFileError(f"not a .glb file (magic {magic:#010x}, expected 0x46546c67 'glTF')")
    if version != 2:
        raise GltfFileError(f"a .glb container of version {version}; glTF 2.0 has version 2")
    if length > len(data):
        raise GltfFileError(f"truncated: the header says {length} bytes, the file has {len(data)}")
    chunks: list[tuple[int, bytes]] = []
    at = 12
    while at < length:
        if at + 8 > length:
            raise GltfFileError(f"truncated chunk header at byte {at}")
        size, kind = struct.unpack_from("<II", data, at)
        if at + 8 + size > length:
            raise GltfFileError(f"chunk at byte {at} declares {size} bytes past the end ({length})")
        chunks.append((kind, data[at + 8 : at + 8 + size]))
        at += 8 + size + (-size % 4)  # chunks are 4-byte aligned (4.4.3.1)
    if not chunks or chunks[0][0] != CHUNK_JSON:
        raise GltfFileError("the first chunk is not the JSON chunk (glTF 2.0, 4.4.3.1)")
    blob = chunks[1][1] if len(chunks) > 1 and chunks[1][0] == CHUNK_BIN else None
    return GltfFile(_json(chunks[0][1]), blob)


def write_glb(path: Path, doc: JsonObject, blob: bytes) -> None:
    """Write ``doc`` (a glTF 2.0 JSON object whose buffer 0 is the binary chunk) and ``blob`` as .glb."""
    gltf = pygltflib.GLTF2.from_json(json.dumps(doc))
    gltf.set_binary_blob(blob)
    gltf.save_binary(str(path))
