"""FBX per video (`export --format fbx`), written by Blender's own FBX exporter from the video's glTF file.

FBX is closed; the one writer trusted by Unity, Unreal, Maya and MotionBuilder alike is Autodesk's SDK, and
Blender's exporter is the open one they all read. So this format needs Blender as a Python module (the `bpy`
wheel, 5.0.1 for Python 3.11), which pins numpy < 2 and therefore lives in a Python of its own (scripts/setup.sh
makes .venv-blender; $TAMATHTHUL3D_BLENDER_PYTHON names another). The export writes the video's .glb
(workflow.release.glb_writer), then that Python imports it with Blender's glTF importer, with the scene at the
video's frame rate so the keyframes fall on its frames, and exports the armature, the skinned mesh, its shape keys
and the baked animation to FBX (binary, units metres, y up as FBX expects).
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

FBX_DIR = "fbx"
ENV_BLENDER_PYTHON = "TAMATHTHUL3D_BLENDER_PYTHON"
INSTALL_HINT = ("python3.11 -m venv .venv-blender && .venv-blender/bin/pip install bpy==5.0.1 (or set "
                f"${ENV_BLENDER_PYTHON} to a Python that has bpy)")
#: Run by the Blender Python: argv = glb, fbx, frames per second.
_BLENDER_SCRIPT = """
import sys
import bpy
glb, fbx, fps = sys.argv[1], sys.argv[2], float(sys.argv[3])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = max(1, round(fps)), max(1, round(fps)) / fps
bpy.ops.import_scene.gltf(filepath=glb)
actions = [o.animation_data.action for o in bpy.data.objects if o.animation_data and o.animation_data.action]
if actions:
    start, end = actions[0].frame_range
    scene.frame_start, scene.frame_end = int(start), int(round(end))
bpy.ops.export_scene.fbx(filepath=fbx, use_selection=False, object_types={"ARMATURE", "MESH"},
                         add_leaf_bones=False, bake_anim=True, bake_anim_use_all_actions=False,
                         bake_anim_use_nla_strips=False, bake_anim_simplify_factor=0.0, use_armature_deform_only=True,
                         axis_forward="-Z", axis_up="Y")
"""


class FbxUnavailableError(FileNotFoundError):
    """No Python with bpy where this export looks for one; the message says how to install it."""


def blender_python() -> Path:
    """The Python that has bpy: $TAMATHTHUL3D_BLENDER_PYTHON, else .venv-blender/bin/python of the source tree.
    Raises FbxUnavailableError (with the install command) when it is missing or cannot import bpy."""
    env = os.environ.get(ENV_BLENDER_PYTHON)
    python = Path(env) if env else Path(__file__).resolve().parents[2] / ".venv-blender" / "bin" / "python"
    if not python.is_file():
        raise FbxUnavailableError(f"--format fbx needs Blender as a Python module; no Python at {python}. Install "
                                  f"it with: {INSTALL_HINT}")
    probe = subprocess.run([str(python), "-c", "import bpy"], capture_output=True, text=True)
    if probe.returncode != 0:
        raise FbxUnavailableError(f"--format fbx: {python} cannot import bpy ({probe.stderr.strip()[-200:]}); "
                                  f"install it with: {INSTALL_HINT}")
    return python


def write_video_fbx(path: Path, glb_path: Path, frame_rate_fps: float, python: Path) -> Path:
    """Convert one video's .glb into `path` (.fbx) with Blender; returns `path`. frame_rate_fps: the video's
    rate (the scene's, so keyframes stay on frames); python: `blender_python()`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    done = subprocess.run([str(python), "-c", _BLENDER_SCRIPT, str(glb_path), str(path),
                           str(frame_rate_fps or 30.0)], capture_output=True, text=True, timeout=600)
    if done.returncode != 0 or not path.is_file():
        raise RuntimeError(f"Blender's FBX export of {glb_path.name} failed: {done.stderr.strip()[-500:]}")
    return path
