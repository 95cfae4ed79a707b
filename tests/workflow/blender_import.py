"""Import a .glb and a .bvh into Blender (the `bpy` module) and report what Blender sees, as JSON.

Run with the Python that has bpy (scripts/setup.sh makes .venv-blender), not the project's: bpy pins numpy < 2.

    .venv-blender/bin/python tests/workflow/blender_import.py FILE.glb FILE.bvh OUT.json FRAME [FRAME ...] \
        [--fbx FILE.fbx]

FRAME: keyframe (row) indices to sample. For each file: the scene frame rate, the number of keyframes, the bone
names, and per sampled row the world rotation of every bone relative to its rest (Blender world frame, z up); for
the glTF (and the FBX, when given) also the evaluated (skinned, shape-keyed) mesh vertices in Blender's world
frame. The BVH is imported
first with update_scene_fps, so the scene runs at the BVH's frame rate and the glTF keyframes land on its frames.
"""
from __future__ import annotations

import json
import sys

import bpy
import numpy as np


def _fcurves(action):
    """Every F-curve of an action (Blender 5 keeps them in layered actions' channel bags)."""
    if hasattr(action, "fcurves"):
        return list(action.fcurves)
    curves = []
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                curves.extend(bag.fcurves)
    return curves


def _armature(objects):
    return next(o for o in objects if o.type == "ARMATURE")


def _bone_deltas(arm, scene, frames):
    """{frame: {bone: 3x3 world rotation relative to rest}} at scene frames `frames`."""
    out = {}
    world = np.array(arm.matrix_world)
    for frame in frames:
        scene.frame_set(frame)
        deltas = {}
        for pose_bone in arm.pose.bones:
            posed = (world @ np.array(pose_bone.matrix))[:3, :3]
            rest = (world @ np.array(pose_bone.bone.matrix_local))[:3, :3]
            posed /= np.linalg.norm(posed, axis=0, keepdims=True)
            rest /= np.linalg.norm(rest, axis=0, keepdims=True)
            deltas[pose_bone.name] = (posed @ rest.T).tolist()
        out[frame] = deltas
    return out


def _key_frames(objects):
    """The sorted frames keyed on the armature's action."""
    arm = _armature(objects)
    keys = set()
    for curve in _fcurves(arm.animation_data.action):
        keys.update(round(k.co[0], 4) for k in curve.keyframe_points)
    return sorted(keys)


def _import_skinned(scene, load, rows):
    """Import a file holding an armature and its skinned mesh; report its keyframes, bones, bone rotations and
    evaluated mesh at the keyframes of `rows`."""
    before = set(bpy.data.objects)
    load()
    objects = [o for o in bpy.data.objects if o not in before]
    arm = _armature(objects)
    keys = _key_frames(objects)
    # the skinned mesh (the glTF importer also adds an icosphere to display the bones)
    mesh = next(o for o in objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers))
    frames = [int(round(keys[r])) for r in rows]
    found = {"keyframes": keys, "bones": [b.name for b in arm.data.bones], "deltas": _bone_deltas(arm, scene, frames),
             "vertices": {}}
    for row, frame in zip(rows, frames):
        scene.frame_set(frame)
        evaluated = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get())
        data = evaluated.to_mesh()
        local = np.array([v.co for v in data.vertices])
        world = np.array(evaluated.matrix_world)
        found["vertices"][row] = (local @ world[:3, :3].T + world[:3, 3]).tolist()
        evaluated.to_mesh_clear()
    for o in objects:   # the next file starts from an empty scene again (names stay as the file has them)
        bpy.data.objects.remove(o, do_unlink=True)
    return found


def main(glb, bvh, out, rows, fbx=None):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    before = set(bpy.data.objects)
    bpy.ops.import_anim.bvh(filepath=bvh, update_scene_fps=True, update_scene_duration=True, global_scale=1.0,
                            rotate_mode="NATIVE", use_fps_scale=False, frame_start=1)
    bvh_objects = [o for o in bpy.data.objects if o not in before]
    report = {"fps": scene.render.fps / scene.render.fps_base}
    bvh_keys = _key_frames(bvh_objects)
    bvh_arm = _armature(bvh_objects)
    report["bvh"] = {"keyframes": len(bvh_keys), "bones": [b.name for b in bvh_arm.data.bones],
                     "deltas": _bone_deltas(bvh_arm, scene, [int(bvh_keys[r]) for r in rows])}
    report["gltf"] = _import_skinned(scene, lambda: bpy.ops.import_scene.gltf(filepath=glb), rows)
    if fbx:
        report["fbx"] = _import_skinned(scene, lambda: bpy.ops.import_scene.fbx(filepath=fbx), rows)
    with open(out, "w") as f:
        json.dump(report, f)


if __name__ == "__main__":
    args = sys.argv[1:]
    fbx = None
    if "--fbx" in args:
        fbx = args.pop(args.index("--fbx") + 1)
        args.remove("--fbx")
    main(args[0], args[1], args[2], [int(r) for r in args[3:]], fbx)
