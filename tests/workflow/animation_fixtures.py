"""Independent readers of the exported glTF and BVH files, for the export tests and the benchmark.

`glb_posed_vertices` reads a .glb with pygltflib (not the project's own reader), samples its animation at a
keyframe and skins the mesh itself (node TRS -> world matrices, inverse bind matrices, four weights per vertex,
morph targets), the way a glTF viewer does. `bvh_world_rotations` composes a BVH file's Euler channels down its
hierarchy. Neither uses workflow/release code, so they check the writers rather than repeat them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_NUMPY = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
#: OpenCV camera frame <-> y-up frame of the files: 180 degrees about x (its own inverse).
FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def accessor(gltf, binary: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = _WIDTH[acc.type]
    data = np.frombuffer(binary, dtype=_NUMPY[acc.componentType], count=acc.count * width,
                         offset=(view.byteOffset or 0) + (acc.byteOffset or 0))
    data = data.reshape(acc.count, width)
    if acc.type == "MAT4":
        return data.reshape(acc.count, 4, 4).transpose(0, 2, 1)  # stored column-major
    return data[:, 0] if width == 1 else data


def load_glb(path: Path):
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))
    return gltf, gltf.binary_blob()


def glb_node_trs(gltf, binary: bytes, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translations (N, 3), quaternions xyzw (N, 4), morph weights (E,)) of every node at keyframe `frame`."""
    n = len(gltf.nodes)
    translation = np.array([node.translation or [0.0, 0.0, 0.0] for node in gltf.nodes], np.float64)
    rotation = np.array([node.rotation or [0.0, 0.0, 0.0, 1.0] for node in gltf.nodes], np.float64)
    weights = np.zeros(0)
    for channel in gltf.animations[0].channels:
        out = accessor(gltf, binary, gltf.animations[0].samplers[channel.sampler].output)
        if channel.target.path == "translation":
            translation[channel.target.node] = out[frame]
        elif channel.target.path == "rotation":
            rotation[channel.target.node] = out[frame]
        elif channel.target.path == "weights":
            count = len(accessor(gltf, binary, gltf.animations[0].samplers[channel.sampler].input))
            weights = out.reshape(count, -1)[frame].astype(np.float64)
    assert translation.shape == (n, 3)
    return translation, rotation, weights


def glb_world_matrices(gltf, binary: bytes, frame: int) -> np.ndarray:
    """(N, 4, 4) world matrices of every node at keyframe `frame` (y-up file frame)."""
    translation, rotation, _ = glb_node_trs(gltf, binary, frame)
    local = np.tile(np.eye(4), (len(gltf.nodes), 1, 1))
    local[:, :3, :3] = Rotation.from_quat(rotation).as_matrix()
    local[:, :3, 3] = translation
    parent = {c: i for i, node in enumerate(gltf.nodes) for c in (node.children or [])}
    world = np.zeros_like(local)
    done: dict[int, np.ndarray] = {}

    def resolve(i: int) -> np.ndarray:
        if i not in done:
            done[i] = resolve(parent[i]) @ local[i] if i in parent else local[i]
        return done[i]

    for i in range(len(gltf.nodes)):
        world[i] = resolve(i)
    return world


def glb_posed_vertices(path: Path, frame: int) -> np.ndarray:
    """(V, 3) float64 metres, OpenCV camera frame: the skinned, morphed mesh of the .glb at keyframe `frame`."""
    gltf, binary = load_glb(path)
    primitive = gltf.meshes[0].primitives[0]
    positions = accessor(gltf, binary, primitive.attributes.POSITION).astype(np.float64)
    _, _, weights = glb_node_trs(gltf, binary, frame)
    for w, target in zip(weights, primitive.targets):
        positions = positions + w * accessor(gltf, binary, target["POSITION"])
    skin = gltf.skins[0]
    world = glb_world_matrices(gltf, binary, frame)
    skinning = world[skin.joints] @ accessor(gltf, binary, skin.inverseBindMatrices)
    joints = accessor(gltf, binary, primitive.attributes.JOINTS_0).astype(np.int64)
    vertex_weights = accessor(gltf, binary, primitive.attributes.WEIGHTS_0).astype(np.float64)
    homogeneous = np.concatenate([positions, np.ones((len(positions), 1))], 1)
    # posed[v] = sum_i weight[v, i] * (skinning[joint[v, i]] @ position[v])
    posed = np.einsum("vi,vikl,vl->vk", vertex_weights, skinning[joints], homogeneous)[:, :3]
    return posed @ FLIP_YZ.T


def bvh_world_rotations(names, parents, channels, motion_row: np.ndarray) -> np.ndarray:
    """(J, 3, 3) world rotations (y-up file frame) of every joint of one BVH frame, from its Euler channels in the
    order each joint's CHANNELS line names them (R = product of the axis rotations in that order)."""
    world = np.zeros((len(names), 3, 3))
    column = 0
    for j, joint_channels in enumerate(channels):
        local = np.eye(3)
        for name in joint_channels:
            value = motion_row[column]
            column += 1
            if name.endswith("rotation"):
                local = local @ Rotation.from_euler(name[0].lower(), value, degrees=True).as_matrix()
        world[j] = local if parents[j] < 0 else world[parents[j]] @ local
    return world
