"""preview: the mp4 has one frame per row, the source frames under the overlay, joints where they project; the shaded
mesh covers its silhouette; frame ranges, PNGs, the hand-source legend and the CLI."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from bundle_fixtures import IMAGE_H, IMAGE_W, make_run_dir
from tamaththul3d.kinematics.rotations import project_weak_perspective as project_torch
from tamaththul3d.workflow.release.export import export_bundle, forward_joints, smplx_parameters
from tamaththul3d.workflow.tools.preview import (SOURCE_BGR, PreviewError, load_video_rows, preview,
                                                 project_weak_perspective, render_frame, render_video_frames,
                                                 source_color, view_points)


@pytest.fixture(scope="module")
def run_and_bundle(tmp_path_factory, body_model):
    run = make_run_dir(tmp_path_factory.mktemp("run"), videos=2, shard_size=2, frames=8, failed=())
    out = tmp_path_factory.mktemp("bundle") / "b"
    export_bundle(run.base, out, formats=("parquet",), body_model=body_model)
    return run, out


def _read_all(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def test_projection_matches_kinematics_convention():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(4, 7, 3))
    cams = np.abs(rng.normal(size=(4, 3))) * [500, 100, 100]
    ours = project_weak_perspective(points, cams)
    theirs = project_torch(torch.tensor(points), torch.tensor(cams)).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_bundle_preview_on_blank_canvas(run_and_bundle, tmp_path, body_model):
    _, bundle = run_and_bundle
    out = preview(bundle, "vid000", tmp_path / "p.mp4", body_model=body_model, side_by_side=True)
    frames = _read_all(out)
    assert len(frames) == 8
    assert frames[0].shape == (IMAGE_H, IMAGE_W + IMAGE_H, 3)  # overlay + square 3D panel
    alone = _read_all(preview(bundle, "vid000", tmp_path / "q.mp4", body_model=body_model))
    assert alone[0].shape == (IMAGE_H, IMAGE_W, 3)  # the overlay only


def test_run_preview_over_source_video(run_and_bundle, tmp_path, body_model):
    run, _ = run_and_bundle
    table, manifest_path = load_video_rows(run.base, "vid001")
    assert manifest_path.endswith("vid001.mp4") and table.num_rows == 8
    source = tmp_path / "source.mp4"  # a flat green video with more frames than annotated rows
    writer = cv2.VideoWriter(str(source), cv2.VideoWriter_fourcc(*"mp4v"), 25, (IMAGE_W, IMAGE_H))
    for _ in range(12):
        writer.write(np.full((IMAGE_H, IMAGE_W, 3), (0, 200, 0), np.uint8))
    writer.release()
    frames = _read_all(preview(run.base, "vid001", tmp_path / "p.mp4", video_path=str(source), body_model=body_model))
    assert len(frames) == table.num_rows
    left = frames[3][:, :IMAGE_W].reshape(-1, 3).astype(float)
    assert np.median(left, axis=0) == pytest.approx([0, 200, 0], abs=12)  # the source shows through


def test_joints_drawn_where_they_project(run_and_bundle, body_model):
    run, _ = run_and_bundle
    table, _ = load_video_rows(run.base, "vid000")
    params = smplx_parameters(table)
    joints, _ = forward_joints(body_model, params)
    pixels = project_weak_perspective(joints, params["camera_weak_perspective"])
    view = view_points(joints, IMAGE_H)
    image = render_frame(None, IMAGE_W, IMAGE_H, pixels[0], view[0], "x")
    background = image[0, 0].copy()
    inside = [(int(round(u)), int(round(v))) for u, v in pixels[0] if 0 <= u < IMAGE_W and 0 <= v < IMAGE_H]
    assert len(inside) > 40  # the signer is in view
    assert all((image[v, u] != background).any() for u, v in inside)
    # the 3D panel keeps the whole video inside it
    assert (view >= 0).all() and (view < IMAGE_H).all()


def test_unknown_video(run_and_bundle, tmp_path, body_model):
    run, bundle = run_and_bundle
    for source in (run.base, bundle):
        with pytest.raises(PreviewError, match="not in"):
            preview(source, "nope", tmp_path / "x.mp4", body_model=body_model)


def _green_video(path, frames=12):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25, (IMAGE_W, IMAGE_H))
    for _ in range(frames):
        writer.write(np.full((IMAGE_H, IMAGE_W, 3), (0, 200, 0), np.uint8))
    writer.release()
    return path


def test_shaded_mesh_covers_its_silhouette(run_and_bundle, tmp_path, body_model):
    """With --mesh the overlay shows the shaded mesh exactly where the mesh projects: the pixels that differ from
    the (flat green) source frame against OpenCV's fill of every projected triangle, away from the legend."""
    from tamaththul3d.workflow.release.export import mesh_vertices
    from tamaththul3d.workflow.release.projection import project_rows

    run, _ = run_and_bundle
    table, _ = load_video_rows(run.base, "vid001")
    images = dict(render_video_frames(table, body_model, video_path=str(_green_video(tmp_path / "g.mp4")),
                                      mesh=True, side_by_side=True))
    params = smplx_parameters(table)
    uv, _ = project_rows(mesh_vertices(body_model, params), params)
    faces = np.asarray(body_model.faces)
    legend = np.zeros((IMAGE_H, IMAGE_W), bool)
    legend[:50, :170] = True        # frame label and this frame's hand sources
    legend[-50:, :170] = True       # the key of source values
    frame_indices = table.column("frame_index").to_numpy()
    for i in (0, 5):
        image = images[int(frame_indices[i])]
        assert image.shape == (IMAGE_H, IMAGE_W + IMAGE_H, 3)
        drawn = np.abs(image[:, :IMAGE_W].astype(int) - (0, 200, 0)).max(-1) > 40
        truth = np.zeros((IMAGE_H, IMAGE_W), np.uint8)
        cv2.fillPoly(truth, list(np.round(uv[i][faces] * 16).astype(np.int32)), 1, lineType=cv2.LINE_4, shift=4)
        keep = ~legend
        inter = (drawn & truth.astype(bool) & keep).sum()
        union = ((drawn | truth.astype(bool)) & keep).sum()
        assert truth[keep].sum() > 2000 and inter / union > 0.85
        panel = image[:, IMAGE_W:]
        assert (panel.max(-1) > 60).sum() > 1500  # the 3D view shows the mesh too


def test_hands_tinted_and_legend_per_source_value(run_and_bundle, body_model):
    """Each hand takes its frame's source colour, for any value (an `interpolated` one included), and the key
    lists every distinct value of the video."""
    import pyarrow as pa

    run, _ = run_and_bundle
    table, _ = load_video_rows(run.base, "vid000")
    n = table.num_rows
    values = ["interpolated"] * n
    table = table.set_column(table.schema.get_field_index("left_hand_source"), "left_hand_source",
                             pa.array(values, pa.string()))
    image = dict(render_video_frames(table.slice(0, 1), body_model, mesh=True))
    frame = next(iter(image.values()))
    yellow = np.array(SOURCE_BGR["interpolated"], int)
    close = np.abs(frame.astype(int) - yellow).max(-1) < 60
    assert close[60:190].sum() > 20   # the left hand on the mesh (the legend is outside rows 60..190)
    assert close[:50, :20].any()      # this frame's swatch
    assert source_color("some_new_value") == source_color("some_new_value")  # a stable colour for any value


def test_frame_range_and_png(run_and_bundle, tmp_path, body_model):
    run, bundle = run_and_bundle
    frames = _read_all(preview(bundle, "vid000", tmp_path / "r.mp4", body_model=body_model, frames="2:5"))
    assert len(frames) == 3
    folder = preview(bundle, "vid000", tmp_path / "pngs", body_model=body_model, frames="3:5", png=True, mesh=True)
    assert sorted(p.name for p in folder.iterdir()) == ["vid000_000003.png", "vid000_000004.png"]
    one = preview(bundle, "vid000", tmp_path / "one.png", body_model=body_model, frames="4", png=True)
    assert cv2.imread(str(one)).shape == (IMAGE_H, IMAGE_W, 3)
    with pytest.raises(PreviewError, match="no rows with frame_index"):
        preview(bundle, "vid000", tmp_path / "x.mp4", body_model=body_model, frames="100:200")
    with pytest.raises(PreviewError, match="expected A:B"):
        preview(bundle, "vid000", tmp_path / "x.mp4", body_model=body_model, frames="a-b")
    with pytest.raises(PreviewError, match="add --png"):
        preview(bundle, "vid000", tmp_path / "x.png", body_model=body_model)


def test_cli_preview_mesh_side_by_side(run_and_bundle, tmp_path, standin_model_dir, capsys):
    from tamaththul3d.workflow.cli import main

    _, bundle = run_and_bundle
    out = tmp_path / "cli.mp4"
    rc = main(["preview", str(bundle), "--video", "vid000", "--out", str(out), "--mesh", "--side-by-side",
               "--frames", "0:4", "--set", f"body_model.path={standin_model_dir}"])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    frames = _read_all(out)
    assert len(frames) == 4 and frames[0].shape == (IMAGE_H, IMAGE_W + IMAGE_H, 3)


def test_one_projection_for_every_viewer(run_and_bundle):
    """camera_arrays reads the rows' own camera; project_rows gives pixels (u = s x + tx, v = s y + ty) and the
    camera-frame depth, and says what is wrong with bad input."""
    from tamaththul3d.workflow.release.projection import camera_arrays, project_rows

    run, _ = run_and_bundle
    table, _ = load_video_rows(run.base, "vid000")
    cams = camera_arrays(table)
    np.testing.assert_array_equal(cams["camera_weak_perspective"],
                                  smplx_parameters(table, np.float64)["camera_weak_perspective"])
    pts = np.random.default_rng(1).normal(size=(table.num_rows, 5, 3)) + [0, 0, 3]
    uv, depth = project_rows(pts, cams)
    s, tx, ty = cams["camera_weak_perspective"].T
    np.testing.assert_allclose(uv[..., 0], s[:, None] * pts[..., 0] + tx[:, None])
    np.testing.assert_allclose(uv[..., 1], s[:, None] * pts[..., 1] + ty[:, None])
    np.testing.assert_array_equal(depth, pts[..., 2])
    with pytest.raises(ValueError, match="one camera row per frame"):
        project_rows(pts[:2], cams)
    with pytest.raises(KeyError, match="camera_arrays"):
        project_rows(pts, {})


def test_perspective_rows_project_through_their_pinhole():
    """With body.camera = perspective, camera_arrays / project_rows use the rows' focal length and principal
    point (u = fx x / z + cx), and rows without them the weak camera's pinhole at the pelvis depth."""
    import pyarrow as pa

    from tamaththul3d.workflow.release.projection import camera_arrays, project_rows
    n = 2
    table = pa.table({
        "camera_weak_perspective": pa.FixedSizeListArray.from_arrays(pa.array([500.0, 160, 120] * n, pa.float32()), 3),
        "camera_focal_px": pa.FixedSizeListArray.from_arrays(pa.array([600.0, 600.0, 0.0, 0.0], pa.float32()), 2,
                                                             mask=pa.array([False, True])),
        "camera_principal_px": pa.FixedSizeListArray.from_arrays(pa.array([150.0, 110.0, 0.0, 0.0], pa.float32()), 2,
                                                                 mask=pa.array([False, True])),
        "transl": pa.FixedSizeListArray.from_arrays(pa.array([0.0, 0.0, 2.0] * n, pa.float32()), 3),
    })
    pts = np.array([[[0.1, -0.2, 2.0], [0.3, 0.1, 4.0]]] * n)
    uv, depth = project_rows(pts, camera_arrays(table, "perspective"))
    np.testing.assert_allclose(uv[0], [[600 * 0.05 + 150, 600 * -0.1 + 110], [600 * 0.075 + 150, 600 * 0.025 + 110]])
    # row 1 has no perspective camera: the weak camera's pinhole, f = s z = 1000 px at the pelvis depth 2 m
    np.testing.assert_allclose(uv[1], [[1000 * 0.05 + 160, 1000 * -0.1 + 120], [1000 * 0.075 + 160, 1000 * 0.025 + 120]])
    np.testing.assert_allclose(depth, pts[..., 2])
    weak, _ = project_rows(pts, camera_arrays(table))
    np.testing.assert_allclose(weak[0], [[500 * 0.1 + 160, 500 * -0.2 + 120], [500 * 0.3 + 160, 500 * 0.1 + 120]])
    with pytest.raises(ValueError, match="unknown camera model"):
        camera_arrays(table, "fisheye")
