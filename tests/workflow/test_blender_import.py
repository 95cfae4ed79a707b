"""The exported .glb, .bvh and .fbx (Blender's own FBX exporter) opened in real Blender (the bpy module, 5.0): frame count and rate, joint names,
joint world rotations against the release, and the evaluated mesh against smplx.

bpy pins numpy < 2, so it lives in its own venv (.venv-blender, made by scripts/setup.sh) and runs
tests/workflow/blender_import.py as a subprocess; set TAMATHTHUL3D_BLENDER_PYTHON to use another Python with bpy.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch

from animation_fixtures import FLIP_YZ
from bundle_fixtures import FPS, make_run_dir
from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES
from tamaththul3d.workflow.release.export import export_bundle, smplx_parameters
from test_animation_export import ROTATION_BOUND_RAD, STANDIN_MESH_BOUND_M

ROOT = Path(__file__).resolve().parents[2]
BLENDER_PYTHON = Path(os.environ.get("TAMATHTHUL3D_BLENDER_PYTHON", ROOT / ".venv-blender" / "bin" / "python"))
#: Blender's world (z up, -y forward) <- the files' y-up frame: what its glTF and BVH importers apply by default.
BLENDER_FROM_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
ROWS = (0, 5, 11)


def _blender_available() -> bool:
    if not BLENDER_PYTHON.is_file():
        return False
    return subprocess.run([str(BLENDER_PYTHON), "-c", "import bpy"], capture_output=True).returncode == 0


pytestmark = pytest.mark.skipif(not _blender_available(), reason=f"no Python with bpy at {BLENDER_PYTHON}: run "
                                "scripts/setup.sh (it makes .venv-blender) or set TAMATHTHUL3D_BLENDER_PYTHON")


@pytest.fixture(scope="module")
def blender(tmp_path_factory, body_model):
    run = make_run_dir(tmp_path_factory.mktemp("run"), videos=1, shard_size=1, frames=[12], failed=())
    out = tmp_path_factory.mktemp("bundle") / "b"
    export_bundle(run.base, out, formats=("parquet", "glb", "bvh", "fbx"), body_model=body_model)
    manifest = pq.read_table(out / "manifest.parquet").to_pylist()[0]
    rows = pq.read_table(out / manifest["data_file"])
    rows = rows.filter(pc.equal(rows.column("video_id"), manifest["video_id"]))
    report = tmp_path_factory.mktemp("blender") / "report.json"
    done = subprocess.run([str(BLENDER_PYTHON), str(ROOT / "tests" / "workflow" / "blender_import.py"),
                           str(out / manifest["glb_file"]), str(out / manifest["bvh_file"]), str(report),
                           *map(str, ROWS), "--fbx", str(out / manifest["fbx_file"])], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(report.read_text()), rows


def _expected_deltas(body_model, rows) -> np.ndarray:
    """(T, 55, 3, 3): each joint's world rotation relative to the rest pose, in Blender's world frame."""
    p = {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in smplx_parameters(rows).items()}
    rel = body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                       p["right_hand_pose"], p["leye_pose"], p["reye_pose"])
    glob, _ = body_model.joints_forward(rel, body_model.rest_joints(p["betas"]))
    return BLENDER_FROM_Y_UP @ FLIP_YZ @ glob.numpy() @ BLENDER_FROM_Y_UP.T


def _angle(a, b):
    cos = (np.trace(np.swapaxes(a, -1, -2) @ b, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(cos, -1, 1))


def test_frames_rate_and_joint_names(blender):
    report, rows = blender
    assert report["fps"] == pytest.approx(FPS)              # the BVH's Frame Time, as Blender sets the scene
    assert report["bvh"]["keyframes"] == rows.num_rows
    # glTF keyframes are the video's timestamps: at the scene's rate they fall on the video's frame numbers
    np.testing.assert_allclose(report["gltf"]["keyframes"], rows.column("timestamp_s").to_numpy() * FPS, atol=1e-3)
    assert len(report["fbx"]["keyframes"]) == rows.num_rows
    assert set(report["gltf"]["bones"]) == set(SMPLX_JOINT_NAMES) == set(report["bvh"]["bones"]) == \
        set(report["fbx"]["bones"])


@pytest.mark.parametrize("kind", ["gltf", "bvh", "fbx"])
def test_joint_world_rotations_equal_the_release(blender, body_model, kind):
    report, rows = blender
    expected = _expected_deltas(body_model, rows)
    for row, frame in zip(ROWS, report[kind]["deltas"]):
        deltas = report[kind]["deltas"][frame]
        got = np.array([deltas[name] for name in SMPLX_JOINT_NAMES])
        assert _angle(got, expected[row]).max() < ROTATION_BOUND_RAD, (kind, row)


@pytest.mark.parametrize("kind", ["gltf", "fbx"])
def test_evaluated_mesh_within_the_documented_bound(blender, body_model, kind):
    report, rows = blender
    params = {k: v for k, v in smplx_parameters(rows).items() if k != "camera_weak_perspective"}
    expected = body_model.mesh_forward(params)[0].numpy().astype(np.float64)
    for row in ROWS:
        blender_world = np.array(report[kind]["vertices"][str(row)])
        camera = blender_world @ BLENDER_FROM_Y_UP @ FLIP_YZ   # Blender -> y-up -> OpenCV camera (row vectors)
        assert camera.shape == expected[row].shape
        assert np.linalg.norm(camera - expected[row], axis=1).max() < STANDIN_MESH_BOUND_M
