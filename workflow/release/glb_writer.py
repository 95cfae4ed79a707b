"""One binary glTF 2.0 file (.glb) per video (`export --format glb`): the SMPL-X avatar, skinned and animated, for
Blender, Unity, Unreal, three.js and <model-viewer>.

Content (the rig, frames and shape: workflow.release.rig):
- one mesh: the SMPL-X vertices of the video's shape in the T-pose (model frame, metres), its faces, vertex
  normals, and a skin: JOINTS_0 / WEIGHTS_0 = each vertex's four largest SMPL-X skinning weights, renormalised to
  sum to 1; the 10 expression directions as morph targets (`mesh.extras.targetNames` = expression_00 ..
  expression_09);
- 55 joint nodes named as SMPL-X names them (kinematics.skeleton.SMPLX_JOINT_NAMES), each translated by its rest
  offset from its parent; the skin's inverse bind matrices are the inverse rest transforms (translations);
- one animation on the video's own timestamps (seconds, `timestamp_s`, LINEAR): every joint's local rotation as a
  quaternion, the pelvis translation (root position, y-up frame) and the mesh's morph weights (the expression).
`asset.extras` holds the video id, frame indices, frame rate, body model and the exporter.

What glTF skinning cannot carry: SMPL-X's pose-corrective blend shapes (posedirs, a vertex offset driven by every
joint's rotation), skinning weights beyond four per vertex, a per-frame shape (betas) and the expression's small
effect on the rest joints. So the file's vertices differ a little from `smplx`'s for the same frame; docs and
`benchmarks/animation_export.py` give the figure.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from tamaththul3d.workflow.release.rig import NUM_EXPRESSION, VideoRig

GLB_DIR = "glb"
#: Skinning influences per vertex in a glTF skin (one JOINTS_0 / WEIGHTS_0 pair).
INFLUENCES = 4
MESH_NODE_NAME = "smplx_mesh"
TARGET_NAMES = tuple(f"expression_{i:02d}" for i in range(NUM_EXPRESSION))
_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_COMPONENT = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123,
              np.dtype(np.uint32): 5125}
_TYPE = {(): "SCALAR", (3,): "VEC3", (4,): "VEC4", (4, 4): "MAT4"}


class _Buffer:
    """The binary chunk being built: one buffer view and one accessor per array, 4-byte aligned."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, array: np.ndarray, *, target: int | None = None, bounds: bool = False,
            element_shape: tuple[int, ...] | None = None) -> int:
        """Append `array` ((N, *element_shape), a dtype of _COMPONENT); returns its accessor index. MAT4 arrays are
        written column-major, as glTF wants."""
        array = np.ascontiguousarray(array)
        shape = array.shape[1:] if element_shape is None else element_shape
        data = array.transpose(0, 2, 1) if shape == (4, 4) else array
        raw = np.ascontiguousarray(data).tobytes()
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self.parts.append(raw + b"\0" * (-len(raw) % 4))
        self.length += len(raw) + (-len(raw) % 4)
        accessor = {"bufferView": len(self.views) - 1, "componentType": _COMPONENT[array.dtype],
                    "count": int(array.shape[0]), "type": _TYPE[shape]}
        if bounds:
            flat = array.reshape(array.shape[0], -1)
            accessor["min"], accessor["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def top_influences(lbs_weights: np.ndarray, k: int = INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """The k largest skinning weights of every vertex, renormalised: (joints (V, k) uint8, weights (V, k) float32).

    lbs_weights: (V, J) float, rows summing to 1 (the model's `weights`). Ties keep the lower joint index; an
    influence of weight 0 names joint 0 (glTF validators flag a zero weight on another joint)."""
    order = np.argsort(-lbs_weights, axis=1, kind="stable")[:, :k]
    weights = np.take_along_axis(lbs_weights, order, axis=1)
    weights = weights / weights.sum(axis=1, keepdims=True)
    order[weights == 0] = 0
    return order.astype(np.uint8), weights.astype(np.float32)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit normals: the area-weighted sum of the normals of the faces around each vertex."""
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def rest_vertices(body_model: Any, betas: np.ndarray) -> np.ndarray:
    """(V, 3) float64 metres, model frame: v_template + shapedirs @ betas (the T-pose of the video's shape)."""
    n = len(betas)
    # shaped[v, c] = v_template[v, c] + sum_l shapedirs[v, c, l] * betas[l]
    return np.asarray(body_model.v_template) + np.einsum("vcl,l->vc", np.asarray(body_model.shapedirs[..., :n],
                                                                                  np.float64), betas)


def glb_document(rig: VideoRig, body_model: Any) -> tuple[dict[str, Any], bytes]:
    """The glTF JSON and binary chunk of one video (see the module docstring)."""
    buf = _Buffer()
    vertices = rest_vertices(body_model, rig.betas)
    faces = np.asarray(body_model.faces)
    joints, weights = top_influences(np.asarray(body_model.lbs_weights))
    exprdirs = np.asarray(body_model.exprdirs[..., :NUM_EXPRESSION], np.float32)
    attributes = {"POSITION": buf.add(vertices.astype(np.float32), target=34962, bounds=True),
                  "NORMAL": buf.add(vertex_normals(vertices, faces), target=34962),
                  "JOINTS_0": buf.add(joints, target=34962), "WEIGHTS_0": buf.add(weights, target=34962)}
    targets = [{"POSITION": buf.add(np.ascontiguousarray(exprdirs[..., i]), target=34962, bounds=True)}
               for i in range(exprdirs.shape[-1])]
    index_type = np.uint16 if len(vertices) <= 0xFFFF else np.uint32
    indices = buf.add(faces.reshape(-1).astype(index_type), target=34963)
    inverse_bind = np.tile(np.eye(4, dtype=np.float32), (len(rig.joint_names), 1, 1))
    inverse_bind[:, :3, 3] = -rig.rest_joints
    skin = {"joints": list(range(len(rig.joint_names))), "skeleton": 0,
            "inverseBindMatrices": buf.add(inverse_bind, element_shape=(4, 4))}

    offsets = rig.rest_offsets()
    nodes: list[dict[str, Any]] = [{"name": name, "translation": offsets[j].tolist()}
                                   for j, name in enumerate(rig.joint_names)]
    for j, parent in enumerate(rig.parents):
        if parent >= 0:
            nodes[parent].setdefault("children", []).append(j)
    mesh_node = len(nodes)
    nodes.append({"name": MESH_NODE_NAME, "mesh": 0, "skin": 0})

    times = buf.add(rig.timestamps_s.astype(np.float32), bounds=True)
    samplers = [{"input": times, "output": buf.add(rig.root_positions.astype(np.float32)), "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]
    quats = rig.local_quats().astype(np.float32)
    for j in range(len(rig.joint_names)):
        samplers.append({"input": times, "output": buf.add(np.ascontiguousarray(quats[:, j])),
                         "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})
    samplers.append({"input": times, "output": buf.add(rig.expression.astype(np.float32).reshape(-1)),
                     "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": mesh_node, "path": "weights"}})

    document = {
        "asset": {"version": "2.0", "generator": "tamaththul3d export --format glb", "extras": {
            "video_id": rig.video_id, "frame_index": rig.frame_index.tolist(), "frame_rate_fps": rig.frame_rate_fps,
            "body_model": str(getattr(body_model, "identity", "unknown")), "frame": "y-up; camera at the origin "
            "looking down -z (the video's OpenCV camera turned 180 degrees about x)"}},
        "scene": 0, "scenes": [{"name": rig.video_id, "nodes": [0, mesh_node]}], "nodes": nodes,
        "meshes": [{"name": MESH_NODE_NAME, "weights": [0.0] * len(targets), "extras": {"targetNames": list(
            TARGET_NAMES[:len(targets)])}, "primitives": [{"attributes": attributes, "indices": indices,
                                                          "targets": targets, "material": 0, "mode": 4}]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [0.78, 0.70, 0.64, 1.0],
                                                                 "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "skins": [skin],
        "animations": [{"name": rig.video_id, "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": buf.length}], "bufferViews": buf.views, "accessors": buf.accessors,
    }
    return document, b"".join(buf.parts)


def glb_bytes(document: dict[str, Any], binary: bytes) -> bytes:
    """A GLB container: the 12-byte header, the JSON chunk (space-padded) and the BIN chunk (zero-padded)."""
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<III", _MAGIC, 2, total) + struct.pack("<II", len(text), _JSON_CHUNK) + text
            + struct.pack("<II", len(binary), _BIN_CHUNK) + binary)


def read_glb(path: Path) -> tuple[dict[str, Any], bytes]:
    """(glTF JSON, BIN chunk) of a .glb file; ValueError with what is wrong when it is not one."""
    raw = Path(path).read_bytes()
    if len(raw) < 20:
        raise ValueError(f"{path}: {len(raw)} bytes, too short for a GLB file")
    magic, version, total = struct.unpack_from("<III", raw)
    if magic != _MAGIC or version != 2 or total != len(raw):
        raise ValueError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version}, length {total} of "
                         f"{len(raw)} bytes)")
    length, kind = struct.unpack_from("<II", raw, 12)
    if kind != _JSON_CHUNK:
        raise ValueError(f"{path}: the first GLB chunk is not JSON")
    document = json.loads(raw[20:20 + length])
    binary = b""
    if 20 + length + 8 <= len(raw):
        bin_length, bin_kind = struct.unpack_from("<II", raw, 20 + length)
        if bin_kind == _BIN_CHUNK:
            binary = raw[28 + length:28 + length + bin_length]
    return document, binary


def write_video_glb(path: Path, rig: VideoRig, body_model: Any) -> Path:
    """Write one video's .glb to `path` (folders made); returns `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(glb_bytes(*glb_document(rig, body_model)))
    return path
