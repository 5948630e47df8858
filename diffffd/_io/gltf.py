"""glTF 2.0 binary (``.glb``) films: the textured finest mesh of a surface with its frames
baked as morph targets and a ``weights`` animation, so three.js, Blender and game engines
play the film a scene plays (``diffffd export``, the editor's Export to a ``.glb``).

The file holds (glTF 2.0, https://registry.khronos.org/glTF/specs/2.0/glTF-2.0.html):

- one mesh, one primitive per layer (its finest triangles; a vertex on the seam of two layers
  appears in both), with ``POSITION`` the rest positions and ``TEXCOORD_0`` their texture
  coordinates ``((x + 0.5) / W, (y + 0.5) / H)``; image pixel ``(x, y)`` (y down) is the glTF
  point ``(x, -y, layer)`` (y up, higher layers nearer the camera, one unit a pixel);
- one morph target per frame: frame ``i``'s finest positions minus the rest positions;
- an animation whose ``weights`` channel (``LINEAR``) is 1 for target ``i`` and 0 for the
  others at frame ``i``'s time (seconds from the first frame), so at each frame time an
  engine shows exactly that frame and between two frames their linear blend; the mesh's
  default weights show the first frame;
- the picture as an embedded PNG texture (linear filtering, clamped), an unlit
  (``KHR_materials_unlit``), double-sided material, blended where the picture has alpha;
- an orthographic camera that frames the picture, pixel for pixel.
"""

from __future__ import annotations

import io
import json
import os
import struct
from pathlib import Path

import numpy as np

from diffffd._atomic import write_bytes_atomic
from diffffd._errors import OutputError

__all__ = ["gltf_bytes", "write_gltf", "GLTF_CAMERA"]

_FLOAT, _UINT = 5126, 5125
_ARRAY, _ELEMENTS = 34962, 34963
_LINEAR, _CLAMP = 9729, 33071
#: The name of the camera node that frames the picture.
GLTF_CAMERA = "picture camera"


class _Bin:
    """The binary chunk: buffer views (4-byte aligned) and their accessors."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        v = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.parts.append(data)
        self.size += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, *, target=None, bounds=False) -> int:
        a = np.ascontiguousarray(array)
        comp = _UINT if a.dtype.kind == "u" else _FLOAT
        a = a.astype("<u4" if comp == _UINT else "<f4")
        acc = {
            "bufferView": self.view(a.tobytes(), target),
            "componentType": comp,
            "count": int(a.shape[0]),
            "type": kind,
        }
        if bounds:
            flat = a.reshape(a.shape[0], -1)
            acc["min"] = [float(v) for v in flat.min(axis=0)]
            acc["max"] = [float(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.parts)
        return data + b"\0" * ((-len(data)) % 4)


def _png(image: np.ndarray) -> tuple[bytes, bool]:
    """``(PNG bytes, has alpha)`` of a float picture in [0, 1] (grey becomes RGB)."""
    from PIL import Image

    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 2:
        a = a[:, :, None]
    c = a.shape[2]
    if c in (1, 2):  # grey (+ alpha): the texture is RGB(A)
        a = np.concatenate([np.repeat(a[:, :, :1], 3, axis=2), a[:, :, 1:]], axis=2)
    u8 = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(u8, mode="RGBA" if u8.shape[2] == 4 else "RGB").save(buf, format="PNG")
    return buf.getvalue(), u8.shape[2] == 4


def _xyz(xy: np.ndarray, z: float) -> np.ndarray:
    """Image pixels ``(..., 2)`` (y down) as glTF points ``(..., 3)`` (y up) at depth ``z``."""
    out = np.empty(xy.shape[:-1] + (3,), dtype=np.float64)
    out[..., 0] = xy[..., 0]
    out[..., 1] = -xy[..., 1]
    out[..., 2] = z
    return out


def _primitives(b: _Bin, rest, triangles, layers, frames, shape) -> list[dict]:
    """One primitive per layer: its vertices' rest positions, texture coordinates, triangles
    and one morph target (position offsets) per frame."""
    h, w = shape
    prims = []
    for z, layer in enumerate(np.unique(layers)):
        tri = triangles[layers == layer]
        used, local = np.unique(tri, return_inverse=True)
        base = _xyz(rest[used], float(z))
        uv = (rest[used] + 0.5) / np.array([w, h], dtype=np.float64)
        prim = {
            "attributes": {
                "POSITION": b.accessor(base, "VEC3", target=_ARRAY, bounds=True),
                "TEXCOORD_0": b.accessor(uv, "VEC2", target=_ARRAY),
            },
            "indices": b.accessor(local.reshape(-1).astype(np.uint32), "SCALAR", target=_ELEMENTS),
            "material": 0,
            "mode": 4,
        }
        if len(frames) > 1:
            prim["targets"] = [
                {
                    "POSITION": b.accessor(
                        _xyz(f[used], float(z)) - base, "VEC3", target=_ARRAY, bounds=True
                    )
                }
                for f in frames
            ]
        prims.append(prim)
    return prims


def gltf_bytes(rest, triangles, layers, frames, times, image) -> bytes:
    """The ``.glb`` bytes of a film of a finest mesh (see the module docstring).

    Args:
        rest: ``(N, 2)`` rest positions of the finest vertices (texture coordinates, pixels).
        triangles: ``(M, 3)`` finest triangles.
        layers: ``(M,)`` each triangle's layer (higher is drawn on top).
        frames: ``(T, N, 2)`` finest positions of each frame (pixels, y down).
        times: ``(T,)`` frame times in seconds (increasing; stored from 0).
        image: ``(H, W[, C])`` the picture in [0, 1].

    Examples:
        >>> import numpy as np
        >>> rest = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 7.0]])
        >>> frames = np.stack([rest, rest + 1.0])
        >>> glb = gltf_bytes(rest, [[0, 1, 2]], [0], frames, [0.0, 0.5], np.ones((8, 8)))
        >>> glb[:4], int.from_bytes(glb[8:12], "little") == len(glb)
        (b'glTF', True)
    """
    rest = np.asarray(rest, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    layers = np.asarray(layers, dtype=np.int64).reshape(-1)
    frames = np.asarray(frames, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    image = np.asarray(image)
    h, w = image.shape[:2]
    n_frames = len(frames)
    b = _Bin()
    prims = _primitives(b, rest, triangles, layers, frames, (h, w))
    png, alpha = _png(image)
    mesh: dict = {"name": "picture", "primitives": prims}
    doc: dict = {
        "asset": {"version": "2.0", "generator": "diffffd"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [
            {"name": "picture", "mesh": 0},
            {
                "name": GLTF_CAMERA,
                "camera": 0,
                "translation": [(w - 1) / 2, -(h - 1) / 2, float(len(np.unique(layers))) + 10],
            },
        ],
        "cameras": [
            {
                "type": "orthographic",
                "orthographic": {
                    "xmag": w / 2,
                    "ymag": h / 2,
                    "znear": 0.5,
                    "zfar": float(len(np.unique(layers))) + 20,
                },
            }
        ],
        "meshes": [mesh],
        "materials": [
            {
                "name": "picture",
                "pbrMetallicRoughness": {
                    "baseColorTexture": {"index": 0},
                    "metallicFactor": 0.0,
                    "roughnessFactor": 1.0,
                },
                "doubleSided": True,
                "alphaMode": "BLEND" if alpha else "OPAQUE",
                "extensions": {"KHR_materials_unlit": {}},
            }
        ],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [
            {"magFilter": _LINEAR, "minFilter": _LINEAR, "wrapS": _CLAMP, "wrapT": _CLAMP}
        ],  # fmt: skip
        "images": [{"bufferView": b.view(png), "mimeType": "image/png"}],
    }
    if n_frames > 1:
        mesh["weights"] = [1.0] + [0.0] * (n_frames - 1)
        t = (times - times[0]).astype(np.float32)
        weights = np.eye(n_frames, dtype=np.float32).reshape(-1)
        doc["animations"] = [
            {
                "name": "film",
                "samplers": [
                    {
                        "input": b.accessor(t, "SCALAR", bounds=True),
                        "output": b.accessor(weights, "SCALAR"),
                        "interpolation": "LINEAR",
                    }
                ],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ]
    blob = b.blob()
    doc["buffers"] = [{"byteLength": len(blob)}]
    doc["bufferViews"] = b.views
    doc["accessors"] = b.accessors
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(text), b"JSON"),
            text,
            struct.pack("<I4s", len(blob), b"BIN\0"),
            blob,
        ]
    )


def write_gltf(path: str | os.PathLike, surface, image, frames, times) -> Path:
    """Write a film of ``surface`` as a ``.glb`` file, atomically (see :func:`gltf_bytes`).

    Args:
        path: the ``.glb`` file.
        surface: the :class:`~diffffd.Surface` (its finest rest positions, triangles, layers).
        image: ``(H, W[, C])`` the picture in [0, 1].
        frames: ``(T, N, 2)`` finest positions of each frame.
        times: ``(T,)`` frame times (seconds).

    Raises:
        OutputError: ``path`` does not end in ``.glb``, or frames that do not match.
    """
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise OutputError(f"{path}: a glTF film is written as a .glb file; end the path in .glb.")
    frames = np.asarray(frames, dtype=np.float64)
    n = len(np.asarray(surface.rest))
    if frames.ndim != 3 or frames.shape[1:] != (n, 2) or len(frames) != len(np.ravel(times)):
        raise OutputError(
            f"frames must have shape (T, {n}, 2) with one time each; got {frames.shape} for "
            f"{len(np.ravel(times))} times."
        )
    data = gltf_bytes(surface.rest, surface.triangles, surface.layers, frames, times, image)
    return write_bytes_atomic(path, data, error=OutputError)
