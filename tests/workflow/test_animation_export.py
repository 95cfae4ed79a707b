"""glTF and BVH export: file structure, the skin against smplx, joint rotations against the release, verify, CLI.

The checks read the files with independent code (tests/workflow/animation_fixtures.py: pygltflib plus a skinning
of its own, and a BVH Euler composition), so they test the writers rather than repeat them.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch

from animation_fixtures import FLIP_YZ, bvh_world_rotations, glb_posed_vertices, glb_world_matrices, load_glb
from bundle_fixtures import FPS, make_run_dir
from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from tamaththul3d.workflow.cli import build_parser
from tamaththul3d.workflow.release.bvh_writer import read_bvh
from tamaththul3d.workflow.release.export import export_bundle, smplx_parameters, write_checksums
from tamaththul3d.workflow.release.formats import FORMATS
from tamaththul3d.workflow.release.glb_writer import top_influences
from tamaththul3d.workflow.release.verify import verify_bundle

#: Largest vertex distance to smplx allowed for the stand-in: glTF cannot carry the pose-corrective blend shapes,
#: and the stand-in's reach a few mm (benchmarks/animation_export.py prints the figure; docs/animation_export.md).
STANDIN_MESH_BOUND_M = 0.010
#: The skin itself (smplx with its pose correctives switched off): float32 rounding only.
SKIN_BOUND_M = 1e-4
ROTATION_BOUND_RAD = 1e-3


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, body_model):
    run = make_run_dir(tmp_path_factory.mktemp("run"), videos=2, shard_size=2, frames=[12, 9], failed=())
    out = tmp_path_factory.mktemp("bundle") / "b"
    export_bundle(run.base, out, split_by="split", formats=("parquet", "glb", "bvh"), body_model=body_model)
    return out


def _video(bundle, video_id="vid000"):
    table = pq.read_table(bundle / "manifest.parquet")
    row = table.filter(pc.equal(table.column("video_id"), video_id)).to_pylist()[0]
    data = pq.read_table(bundle / row["data_file"])
    return row, data.filter(pc.equal(data.column("video_id"), video_id))


def _expected_world_rotmats(body_model, rows):
    """(T, 55, 3, 3) world rotations of the release rows, turned into the files' y-up frame."""
    p = {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in smplx_parameters(rows).items()}
    rel = body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                       p["right_hand_pose"], p["leye_pose"], p["reye_pose"])
    glob, _ = body_model.joints_forward(rel, body_model.rest_joints(p["betas"]))
    return FLIP_YZ @ glob.numpy()


def _angle(a, b):
    cos = (np.trace(np.swapaxes(a, -1, -2) @ b, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(cos, -1, 1))


VALIDATOR = Path(__file__).resolve().parents[2] / ".vendor" / "node_modules" / "gltf-validator"
_VALIDATE_JS = ("const v = require(process.argv[1]); const fs = require('fs');"
                "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])))"
                ".then(r => console.log(JSON.stringify(r.issues)));")


@pytest.mark.skipif(shutil.which("node") is None or not VALIDATOR.is_dir(),
                    reason="node or the npm package gltf-validator is missing: scripts/setup-animation.sh installs it")
def test_khronos_validator_finds_nothing(bundle):
    row, _ = _video(bundle)
    done = subprocess.run(["node", "-e", _VALIDATE_JS, str(VALIDATOR), str(bundle / row["glb_file"])],
                          capture_output=True, text=True, timeout=120, check=True)
    issues = json.loads(done.stdout)
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:5]


def test_glb_structure(bundle):
    row, rows = _video(bundle)
    gltf, binary = load_glb(bundle / row["glb_file"])
    skin = gltf.skins[0]
    assert [gltf.nodes[j].name for j in skin.joints] == list(SMPLX_JOINT_NAMES)
    animation = gltf.animations[0]
    times = {s.input for s in animation.samplers}
    assert len(times) == 1
    from animation_fixtures import accessor
    np.testing.assert_allclose(accessor(gltf, binary, times.pop()), rows.column("timestamp_s").to_numpy(),
                               atol=1e-6)
    assert len(gltf.meshes[0].primitives[0].targets) == 10
    weights = accessor(gltf, binary, gltf.meshes[0].primitives[0].attributes.WEIGHTS_0)
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-6)
    assert gltf.asset.extras["frame_index"] == rows.column("frame_index").to_pylist()


@pytest.mark.parametrize("frame", [0, 5, 11])
def test_glb_mesh_matches_smplx(bundle, body_model, standin_model_dir, frame):
    import smplx

    row, rows = _video(bundle)
    params = {k: torch.from_numpy(np.array(v[frame:frame + 1])) for k, v in smplx_parameters(rows).items()
              if k != "camera_weak_perspective"}
    layer = smplx.SMPLX(str(body_model.path), use_pca=False, flat_hand_mean=False, num_betas=10,
                        num_expression_coeffs=10)
    expected = layer(**params).vertices[0].detach().numpy().astype(np.float64)
    got = glb_posed_vertices(bundle / row["glb_file"], frame)
    assert np.linalg.norm(got - expected, axis=1).max() < STANDIN_MESH_BOUND_M
    layer.posedirs.zero_()   # what glTF skinning carries: linear blend skinning without correctives
    without_correctives = layer(**params).vertices[0].detach().numpy()
    assert np.linalg.norm(got - without_correctives, axis=1).max() < SKIN_BOUND_M


def test_glb_joint_world_rotations(bundle, body_model):
    row, rows = _video(bundle, "vid001")
    gltf, binary = load_glb(bundle / row["glb_file"])
    expected = _expected_world_rotmats(body_model, rows)
    for frame in (0, 4, rows.num_rows - 1):
        world = glb_world_matrices(gltf, binary, frame)[gltf.skins[0].joints, :3, :3]
        assert _angle(world, expected[frame]).max() < ROTATION_BOUND_RAD


def test_bvh_skeleton_and_motion(bundle, body_model):
    row, rows = _video(bundle)
    bvh = read_bvh(bundle / row["bvh_file"])
    assert sorted(bvh.names) == sorted(SMPLX_JOINT_NAMES) and len(bvh.motion) == rows.num_rows
    assert bvh.frame_time_s == pytest.approx(1.0 / FPS, rel=1e-6)
    order = [SMPLX_JOINT_NAMES.index(n) for n in bvh.names]
    assert [order[p] if p >= 0 else -1 for p in bvh.parents] == [SMPLX_PARENTS[j] for j in order]
    betas = torch.as_tensor(np.median(smplx_parameters(rows)["betas"], 0), dtype=torch.float64)
    rest = body_model.rest_joints(betas).numpy()
    positions = np.zeros((len(order), 3))
    for i, parent in enumerate(bvh.parents):   # offsets chained down the hierarchy give the rest joints
        positions[i] = bvh.offsets[i] + (positions[parent] if parent >= 0 else rest[0])
    np.testing.assert_allclose(positions, rest[order], atol=2e-6)
    expected = _expected_world_rotmats(body_model, rows)
    transl = smplx_parameters(rows)["transl"]
    for frame in (0, 7, rows.num_rows - 1):
        world = bvh_world_rotations(bvh.names, bvh.parents, bvh.channels, bvh.motion[frame])
        assert _angle(world, expected[frame][order]).max() < ROTATION_BOUND_RAD
        np.testing.assert_allclose(bvh.motion[frame, :3], FLIP_YZ @ (transl[frame] + rest[0]), atol=2e-6)


def test_verify_knows_the_animation_formats(bundle, tmp_path):
    assert verify_bundle(bundle) == []
    import shutil
    copy = tmp_path / "b"
    shutil.copytree(bundle, copy)
    row, _ = _video(copy)
    bvh = (copy / row["bvh_file"]).read_text().splitlines()
    (copy / row["bvh_file"]).write_text("\n".join(bvh[:-1]).replace(f"Frames: {len(bvh) - bvh.index('MOTION') - 3}",
                                                                    f"Frames: {len(bvh) - bvh.index('MOTION') - 4}"))
    (copy / row["glb_file"]).write_bytes((copy / row["glb_file"]).read_bytes()[:1000])
    (copy / "SHA256SUMS").unlink()
    write_checksums(copy)   # the files are consistent with their checksums: only the format checks can see it
    problems = verify_bundle(copy)
    assert any(row["glb_file"] in p and "glTF" in p for p in problems), problems
    assert any(row["bvh_file"] in p and "motion frames" in p for p in problems), problems


def test_cli_export_writes_verified_animation_files(tmp_path, standin_model_dir, capsys):
    from tamaththul3d.workflow.cli import main

    run = make_run_dir(tmp_path / "run", videos=1, shard_size=1, frames=[6], failed=())
    assert main(["export", str(run.base), "--out", str(tmp_path / "b"), "--format", "glb", "bvh",
                 "--set", f"body_model.path={standin_model_dir}"]) == 0
    assert main(["verify", str(tmp_path / "b")]) == 0 and "glb, bvh" in capsys.readouterr().out
    assert sorted(p.suffix for p in (tmp_path / "b").rglob("vid000.*")) == [".bvh", ".glb"]


def test_fbx_without_blender_is_refused_before_writing(tmp_path, body_model, monkeypatch):
    from tamaththul3d.workflow.release.fbx_writer import ENV_BLENDER_PYTHON, FbxUnavailableError

    run = make_run_dir(tmp_path / "run", videos=1, shard_size=1, frames=[4], failed=())
    monkeypatch.setenv(ENV_BLENDER_PYTHON, str(tmp_path / "no-python"))
    with pytest.raises(FbxUnavailableError, match="pip install bpy"):
        export_bundle(run.base, tmp_path / "b", formats=("parquet", "fbx"), body_model=body_model)
    assert not (tmp_path / "b").exists()


def test_top_influences_keeps_the_largest_weights_renormalised():
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.full(55, 0.3), size=200)
    weights[:10, 3:] = 0.0                                  # vertices with fewer than four influences
    weights /= weights.sum(1, keepdims=True)
    joints, kept = top_influences(weights)
    assert (joints[:10, 3] == 0).all() and (kept[:10, 3] == 0).all()
    for v in range(200):   # the slow, obvious twin: sort each row
        order = sorted(range(55), key=lambda j: -weights[v, j])[:4]
        nonzero = [j for j in order if weights[v, j] > 0]
        assert set(joints[v][kept[v] > 0].tolist()) == set(nonzero)
        np.testing.assert_allclose(kept[v], np.where(kept[v] > 0, weights[v, joints[v]], 0) / weights[v, order].sum(),
                                   rtol=1e-5)


@pytest.mark.parametrize("argv, expected", [
    (["--format", "npz", "pose"], ("npz", "pose")),
    (["--format", "npz", "--format", "pose"], ("npz", "pose")),
    (["--format", "glb", "bvh", "--format", "npz"], ("glb", "bvh", "npz")),
    ([], None),
])
def test_export_format_forms(argv, expected):
    args = build_parser().parse_args(["export", "run", "--out", "b", *argv])
    assert (tuple(args.format) if args.format else None) == expected


def test_export_format_refuses_an_unknown_name(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "run", "--out", "b", "--format", "fbx2"])
    assert "invalid choice: 'fbx2'" in capsys.readouterr().err
    assert set(FORMATS) >= {"glb", "bvh", "fbx"}
