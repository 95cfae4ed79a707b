"""ONNX hand/body backends and the python plugin backends, on tiny exported networks with the real I/O.

The networks (tests/models.py) output constants and image statistics, so every check below compares the
backend's crop / flip / normalisation / rotation / camera maths with values derived here from the formulas in
../shared/notes/method.md, not with the backend's own code.
"""
from __future__ import annotations

import sys
import textwrap

import numpy as np
import pyarrow as pa
import pytest
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.operators.backends.onnx_common import (IMAGENET_MEAN, IMAGENET_STD, MissingModelError, ModelIOError,
                                            affine_for_boxes, patch_to_image)
from tamaththul3d.operators.backends.python_plugin import PluginError
from tamaththul3d.operators.backends.onnx_body import OnnxBodyBackend
from tamaththul3d.operators.backends.python_plugin import PythonBodyBackend
from tamaththul3d.operators.base import FrameBatch, OperatorContext, OperatorStats
from tamaththul3d.operators.body import BodyConfig
from tamaththul3d.operators.body import BodyOperator
from tamaththul3d.operators.hand import HandOperator
from tamaththul3d.workflow.config import Config

try:
    from tests.models import build_vit_body, build_vit_hand, export_onnx, export_tiny_body, export_tiny_hand
except ImportError:  # tests/ itself on sys.path (pytest's rootdir conftest)
    from models import build_vit_body, build_vit_hand, export_onnx, export_tiny_body, export_tiny_hand

W, H = 320, 240
RNG = np.random.default_rng(7)
GLOBAL_ORIENT = np.array([0.3, -0.8, 1.1])
HAND_POSE = RNG.normal(0, 0.4, (15, 3))
SCALE = 4.0
PRED_CAM = (SCALE, 0.1, -0.05)
#: keypoint 0 at the origin, keypoint 1 at x = 1/s (the right edge of the normalised crop), the rest random.
KEYPOINTS = np.concatenate([[[0, 0, 0], [1 / SCALE, 0, 0]], RNG.normal(0, 0.03, (19, 3))]).astype(np.float32)


@pytest.fixture(scope="module")
def standin_path(tmp_path_factory):
    from tamaththul3d.kinematics.standin import write_standin_model
    return str(write_standin_model(tmp_path_factory.mktemp("standin")))


@pytest.fixture(scope="module")
def hand_onnx(tmp_path_factory):
    d = tmp_path_factory.mktemp("hand_onnx")
    return {
        "dynamic": str(export_tiny_hand(d / "hand.onnx", global_orient=GLOBAL_ORIENT, hand_pose=HAND_POSE,
                                        pred_cam=PRED_CAM, keypoints_3d=KEYPOINTS)),
        "fixed": str(export_tiny_hand(d / "hand_b1.onnx", global_orient=GLOBAL_ORIENT, hand_pose=HAND_POSE,
                                      pred_cam=PRED_CAM, keypoints_3d=KEYPOINTS, dynamic_batch=False)),
        "no_keypoints": str(export_tiny_hand(d / "hand_nokp.onnx", global_orient=GLOBAL_ORIENT,
                                             hand_pose=HAND_POSE, pred_cam=PRED_CAM)),
    }


BODY_PARAMS = {"smplx_root_pose": np.array([np.pi, 0.0, 0.0]), "smplx_body_pose": RNG.normal(0, 0.2, 63),
               "smplx_lhand_pose": RNG.normal(0, 0.2, 45), "smplx_rhand_pose": RNG.normal(0, 0.2, 45),
               "smplx_jaw_pose": np.array([0.1, 0, 0]), "smplx_shape": RNG.normal(0, 1, 10),
               "cam_trans": np.array([0.05, 0.2, 6.0])}


@pytest.fixture(scope="module")
def body_onnx(tmp_path_factory):
    return str(export_tiny_body(tmp_path_factory.mktemp("body_onnx") / "body.onnx", BODY_PARAMS))


def frames_of(images: np.ndarray, video_id: str = "v", scale: float = 1.0) -> FrameBatch:
    n = len(images)
    return FrameBatch(video_id, np.arange(n, dtype=np.int32), np.arange(n) / 25.0, images,
                      original_width=round(images.shape[2] / scale), original_height=round(images.shape[1] / scale),
                      scale=scale)


def tables(frames: FrameBatch, left: np.ndarray, right: np.ndarray, person: np.ndarray | None = None):
    """keypoints + detections tables for `frames` with the given (N, 4) boxes (NaN rows = not found)."""
    n = len(frames)
    keys = {"video_id": [frames.video_id] * n, "frame_index": frames.frame_indices,
            "timestamp_s": frames.timestamps_s, "image_width": np.full(n, frames.original_width, np.int32),
            "image_height": np.full(n, frames.original_height, np.int32)}
    keypoints = schemas.build_table("keypoints", {
        **keys, "pose_detected": np.zeros(n, bool), "keypoints_2d": np.full((n, 33, 2), np.nan),
        "keypoints_conf": np.zeros((n, 33)), "world_landmarks": np.full((n, 33, 3), np.nan)})
    person = np.full((n, 4), np.nan) if person is None else person

    def score(boxes):
        return np.where(np.isfinite(boxes).all(1), 0.9, 0.0)
    detections = schemas.build_table("detections", {
        **keys, "person_box": person, "person_score": score(person),
        "track_id": np.where(np.isfinite(person).all(1), 0, -1).astype(np.int32),
        "left_hand_box": left, "left_hand_score": score(left), "right_hand_box": right,
        "right_hand_score": score(right)})
    return {"keypoints": keypoints, "detections": detections}


def hand_operator(model_path: str, standin: str, **hand) -> HandOperator:
    cfg = Config().replace(hand={"backend": "onnx", "model_path": model_path, **hand},
                           body_model={"path": standin})
    return HandOperator.from_run_config(cfg)


def split_image(split_x: float) -> np.ndarray:
    """A frame bright (255) left of x = split_x and dark (0) right of it."""
    image = np.zeros((H, W, 3), np.uint8)
    image[:, : int(round(split_x))] = 255
    return image


# ---- crops ------------------------------------------------------------------------------------------------------

def test_affine_maps_round_trip_and_flip():
    centers = np.array([[100.0, 50.0], [10.0, 200.0]])
    sizes = np.array([[64.0, 64.0], [30.0, 40.0]])
    maps = affine_for_boxes(centers, sizes, (256, 192), flip=np.array([False, True]))
    # The box centre lands on the patch centre; a flipped crop maps the box's left edge to the patch's right edge.
    centre_px = np.einsum("nij,nj->ni", maps, np.c_[centers, np.ones(2)])
    np.testing.assert_allclose(centre_px, [[96, 128], [96, 128]])
    left_edge = np.einsum("nij,nj->ni", maps, np.c_[centers[:, 0] - sizes[:, 0] / 2, centers[:, 1], np.ones(2)])
    np.testing.assert_allclose(left_edge[:, 0], [0, 192])
    pts = RNG.uniform(0, 200, (2, 5, 2))
    patch_pts = np.einsum("nij,nkj->nki", maps[:, :, :2], pts) + maps[:, None, :, 2]
    np.testing.assert_allclose(patch_to_image(patch_pts, maps), pts, atol=1e-9)


# ---- hand -------------------------------------------------------------------------------------------------------

def _hand_run(op: HandOperator, images: np.ndarray, left: np.ndarray, right: np.ndarray) -> pa.Table:
    frames = frames_of(images)
    return op(tables(frames, left, right), frames)


def test_hand_flip_rotations_camera_and_conventions(hand_onnx, standin_path):
    cx, cy, side = 160.0, 120.0, 30.0
    box = np.array([[cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2]])
    # Frame 0: left hand only; frame 1: right hand only; frame 2: no hand; same split image everywhere.
    nan = np.full((1, 4), np.nan)
    images = np.stack([split_image(cx)] * 3)
    table = _hand_run(hand_operator(hand_onnx["dynamic"], standin_path), images,
                      np.concatenate([box, nan, nan]), np.concatenate([nan, box, nan]))
    meta = table.schema.metadata
    assert meta[b"hand_pose_convention"] == b"flat" and meta[b"left_hand_mirrored"] == b"true"
    left_present = table.column("left_present").to_numpy(zero_copy_only=False)
    right_present = table.column("right_present").to_numpy(zero_copy_only=False)
    assert left_present.tolist() == [True, False, False] and right_present.tolist() == [False, True, False]

    # Flip: the network sees the bright half on the LEFT for a right hand, on the right for a (flipped) left one.
    left_betas = schemas.column_to_numpy(table, "left_betas")[0]
    right_betas = schemas.column_to_numpy(table, "right_betas")[1]
    bright_minus_dark = (1 - 0) / IMAGENET_STD[0]
    assert right_betas[0] == pytest.approx(bright_minus_dark, rel=0.02)
    assert left_betas[0] == pytest.approx(-bright_minus_dark, rel=0.02)

    # Rotation matrices -> axis-angle, raw for both sides (left declared mirrored).
    for side_name, row in (("left", 0), ("right", 1)):
        go = schemas.column_to_numpy(table, f"{side_name}_global_orient")[row]
        hp = schemas.column_to_numpy(table, f"{side_name}_hand_pose")[row]
        np.testing.assert_allclose(Rotation.from_rotvec(go).as_matrix(),
                                   Rotation.from_rotvec(GLOBAL_ORIENT).as_matrix(), atol=1e-5)
        np.testing.assert_allclose(Rotation.from_rotvec(hp).as_matrix(),
                                   Rotation.from_rotvec(HAND_POSE).as_matrix(), atol=1e-5)
        np.testing.assert_allclose(schemas.column_to_numpy(table, f"{side_name}_keypoints_3d")[row], KEYPOINTS,
                                   atol=1e-6)  # keypoint 0 is the origin: wrist-relative == raw
    assert np.isnan(schemas.column_to_numpy(table, "left_keypoints_3d")[1:]).all()
    np.testing.assert_allclose(schemas.column_to_numpy(table, "left_score"), [0.9, 0, 0], rtol=1e-6)

    # Camera: crop side b = crop_scale * max(4/3 w, h); u = cx + (b s / 2)(x + tx) for the un-mirrored hand,
    # so keypoint 0 (origin) lands at cx + b s tx / 2 and keypoint 1 (x = 1/s) b/2 further; the left hand is
    # mirrored back: x -> -x, tx -> -tx. ty and y likewise without mirroring.
    b = 2.0 * 4 / 3 * side
    s, tx, ty = PRED_CAM
    for side_name, row, sign in (("left", 0, -1.0), ("right", 1, 1.0)):
        kp2d = schemas.column_to_numpy(table, f"{side_name}_keypoints_2d")[row]
        np.testing.assert_allclose(kp2d[0], [cx + sign * b * s * tx / 2, cy + b * s * ty / 2], atol=1e-3)
        np.testing.assert_allclose(kp2d[1], [cx + sign * (b / 2 + b * s * tx / 2), cy + b * s * ty / 2], atol=1e-3)
        np.testing.assert_allclose(schemas.column_to_numpy(table, f"{side_name}_box")[row],
                                   [cx - b / 2, cy - b / 2, cx + b / 2, cy + b / 2], atol=1e-4)


def test_hand_normalisation_batching_and_fixed_batch(hand_onnx, standin_path):
    n = 5
    images = np.full((n, H, W, 3), 128, np.uint8)
    boxes = np.tile([[100.0, 80.0, 140.0, 120.0]], (n, 1))
    boxes[3] = np.nan
    results = [
        _hand_run(hand_operator(hand_onnx["dynamic"], standin_path, batch_size=16), images, boxes, boxes),
        _hand_run(hand_operator(hand_onnx["dynamic"], standin_path, batch_size=3), images, boxes, boxes),
        _hand_run(hand_operator(hand_onnx["fixed"], standin_path), images, boxes, boxes),
    ]
    expected_mean = ((128 / 255 - IMAGENET_MEAN) / IMAGENET_STD).mean()
    ref = schemas.column_to_numpy(results[0], "right_betas")
    np.testing.assert_allclose(ref[[0, 1, 2, 4], 1], expected_mean, atol=1e-4)
    for other in results[1:]:
        for col in ("left_betas", "right_keypoints_2d", "left_hand_pose"):
            np.testing.assert_allclose(schemas.column_to_numpy(other, col), schemas.column_to_numpy(results[0], col),
                                       atol=1e-5, equal_nan=True)


def test_hand_without_keypoint_output_uses_fk(hand_onnx, standin_path):
    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.operators.backends.hand_ik import hand_keypoints_fk, hand_skeleton

    box = np.array([[100.0, 80.0, 140.0, 120.0]])
    table = _hand_run(hand_operator(hand_onnx["no_keypoints"], standin_path), np.full((1, H, W, 3), 90, np.uint8),
                      box, box)
    skeleton = hand_skeleton(load_body_model(standin_path), "right")
    expected = hand_keypoints_fk(torch.tensor(GLOBAL_ORIENT), torch.tensor(HAND_POSE), skeleton).numpy()
    for side in ("left", "right"):
        np.testing.assert_allclose(schemas.column_to_numpy(table, f"{side}_keypoints_3d")[0], expected, atol=1e-4)
        assert np.isfinite(schemas.column_to_numpy(table, f"{side}_keypoints_2d")).all()


def test_missing_and_mismatched_models_say_what_is_needed(tmp_path, body_onnx, standin_path):
    op = hand_operator(str(tmp_path / "nope.onnx"), standin_path)
    with pytest.raises(MissingModelError) as err:
        op.ensure_setup()
    message = str(err.value)
    for needed in ("[hand] model_path", "img (N, 3, 256, 256)", "global_orient (N, 1, 3, 3)", "pred_cam (N, 3)",
                   "README", str(tmp_path / "nope.onnx")):
        assert needed in message
    with pytest.raises(ModelIOError, match="no input 'img'|no output 'global_orient'"):
        hand_operator(body_onnx, standin_path).ensure_setup()
    with pytest.raises(MissingModelError, match=r"\[body\] model_path is not set.*smplx_root_pose \(N, 3\)"):
        OnnxBodyBackend(BodyConfig(backend="onnx"), OperatorContext()).setup()


def test_vit_architectures_export_and_run_tiny(tmp_path, standin_path):
    hand = build_vit_hand(embed_dim=32, depth=1, num_heads=2)
    body = build_vit_body(embed_dim=32, depth=1, num_heads=2)
    hand_path = export_onnx(hand, tmp_path / "vit_hand.onnx", (1, 3, 256, 256),
                            ("global_orient", "hand_pose", "betas", "pred_cam", "keypoints_3d"))
    body_path = export_onnx(body, tmp_path / "vit_body.onnx", (1, 3, 512, 384),
                            ("smplx_root_pose", "smplx_body_pose", "smplx_lhand_pose", "smplx_rhand_pose",
                             "smplx_jaw_pose", "smplx_shape", "smplx_expr", "cam_trans"))
    images = RNG.integers(0, 255, (2, H, W, 3), dtype=np.uint8)
    box = np.array([[100.0, 80.0, 140.0, 120.0]] * 2)
    table = _hand_run(hand_operator(str(hand_path), standin_path), images, box, box)
    assert table.column("right_present").to_pylist() == [True, True]
    with torch.no_grad():  # the exported network's rotations are proper rotations
        rot = hand(torch.rand(2, 3, 256, 256))[1]
    np.testing.assert_allclose(torch.det(rot).numpy(), 1.0, atol=1e-5)
    frames = frames_of(images)
    cfg = Config().replace(body={"backend": "onnx", "model_path": str(body_path)}, body_model={"path": standin_path})
    out = BodyOperator.from_run_config(cfg)(tables(frames, box, box, person=np.array([[40.0, 20.0, 280.0, 230.0]] * 2)), frames)
    assert out.column("body_valid").to_pylist() == [True, True]
    assert np.isfinite(schemas.column_to_numpy(out, "camera_weak_perspective")).all()


# ---- body -------------------------------------------------------------------------------------------------------

def run_body(cfg: Config, frames: FrameBatch, inputs: dict[str, pa.Table]) -> pa.Table:
    """The body backend on its own (the body operator's other backends are tested with it)."""
    from tamaththul3d.operators.body import UNDECLARED_BETAS_STD

    backend = OnnxBodyBackend(cfg.body, OperatorContext.of(cfg))
    backend.setup()
    columns = backend.predict(frames, inputs, OperatorStats())
    # A SMPLer-X export says nothing of its shape's error: the body operator writes the undeclared width.
    assert "betas_std" not in columns and not hasattr(backend, "betas_std")
    return schemas.build_table("body", {**columns, "betas_std": np.full(len(frames), UNDECLARED_BETAS_STD)})


def test_body_crop_camera_and_mapping(body_onnx, standin_path):
    from tamaththul3d.kinematics.body_model import load_body_model

    # A person box of aspect exactly 384:512, so the processed box is the same box x1.25 about its centre.
    cx, cy, bw, bh = 150.0, 118.0, 90.0, 120.0
    person = np.array([[cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]])
    pw, ph = 1.25 * bw, 1.25 * bh
    # Frame 0: white exactly over the processed box, its left half brighter; frame 1: no person.
    image = np.zeros((H, W, 3), np.uint8)
    x0, y0 = int(round(cx - pw / 2)), int(round(cy - ph / 2))
    image[y0:y0 + int(round(ph)), x0:x0 + int(round(pw))] = 200
    image[y0:y0 + int(round(ph)), x0:int(round(cx))] = 255
    frames = frames_of(np.stack([image, image]))
    cfg = Config().replace(body={"backend": "onnx", "model_path": body_onnx}, body_model={"path": standin_path})
    nan = np.full((1, 4), np.nan)
    table = run_body(cfg, frames, tables(frames, np.r_[nan, nan], np.r_[nan, nan], np.r_[person, nan]))

    assert table.column("body_valid").to_pylist() == [True, False]
    expr = schemas.column_to_numpy(table, "expression")[0]
    assert expr[0] == pytest.approx((200 + 255) / 2 / 255, abs=0.02)   # ToTensor, no mean/std, crop == box
    assert expr[1] == pytest.approx((255 - 200) / 255, abs=0.02)       # not mirrored
    assert abs(expr[2]) < 0.02
    for ours, theirs in (("global_orient", "smplx_root_pose"), ("body_pose", "smplx_body_pose"),
                         ("left_hand_pose", "smplx_lhand_pose"), ("right_hand_pose", "smplx_rhand_pose"),
                         ("jaw_pose", "smplx_jaw_pose"), ("betas", "smplx_shape"), ("transl", "cam_trans")):
        np.testing.assert_allclose(schemas.column_to_numpy(table, ours)[0].reshape(-1), BODY_PARAMS[theirs],
                                   atol=1e-5)
        assert not schemas.column_to_numpy(table, ours)[1].any()
    focal = schemas.column_to_numpy(table, "camera_focal_px")
    principal = schemas.column_to_numpy(table, "camera_principal_px")
    np.testing.assert_allclose(focal[0], [5000 / 192 * pw, 5000 / 256 * ph], rtol=1e-5)
    np.testing.assert_allclose(principal[0], [cx, cy], atol=1e-3)   # (96/192, 128/256) of the box = its centre
    assert np.isnan(focal[1]).all() and table.column("camera_focal_px").null_count == 1
    pelvis = load_body_model(standin_path).rest_joints(torch.tensor(BODY_PARAMS["smplx_shape"])[None])[0, 0]
    z0 = float(pelvis[2]) + BODY_PARAMS["cam_trans"][2]
    np.testing.assert_allclose(schemas.column_to_numpy(table, "camera_weak_perspective")[0],
                               [5000 / 192 * pw / z0, cx, cy], rtol=1e-4)


# ---- python plugins ---------------------------------------------------------------------------------------------

PLUGIN_SOURCE = textwrap.dedent('''
    import numpy as np

    class GoodHand:
        hand_pose_convention = "mean_relative"
        left_hand_mirrored = "false"

        def __init__(self, config, context):
            self.config = config

        def identity(self):
            return {"model": "good-hand"}

        def predict(self, frames, inputs, stats):
            n = len(frames)
            out = {}
            for side in ("left", "right"):
                out.update({f"{side}_present": np.ones(n, bool), f"{side}_score": np.full(n, 0.5, np.float32),
                            f"{side}_global_orient": np.zeros((n, 3)), f"{side}_hand_pose": np.zeros((n, 15, 3)),
                            f"{side}_betas": np.zeros((n, 10)), f"{side}_keypoints_3d": np.zeros((n, 21, 3)),
                            f"{side}_keypoints_2d": np.zeros((n, 21, 2)), f"{side}_box": np.zeros((n, 4))})
            return out

    class Undeclared(GoodHand):
        hand_pose_convention = None

    class NoPredict:
        def __init__(self, config, context):
            pass
''')


@pytest.fixture
def plugin_module(tmp_path, monkeypatch):
    (tmp_path / "my_hand_plugin.py").write_text(PLUGIN_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_hand_plugin"
    sys.modules.pop("my_hand_plugin", None)


def test_python_hand_plugin_runs_and_declares(plugin_module):
    op = HandOperator.from_run_config(Config().replace(hand={"backend": "python", "plugin": f"{plugin_module}:GoodHand"}))
    frames = frames_of(np.zeros((2, H, W, 3), np.uint8))
    nan = np.full((2, 4), np.nan)
    table = op(tables(frames, nan, nan), frames)
    assert table.schema.metadata[b"hand_pose_convention"] == b"mean_relative"
    assert table.schema.metadata[b"left_hand_mirrored"] == b"false"
    assert schemas.provenance(table)["hand"]["model"] == "good-hand"


@pytest.mark.parametrize("plugin, message", [
    (None, r"needs \[hand\] plugin"),
    ("no_colon_here", "not of the form"),
    ("no_such_package_xyz.mod:Cls", "cannot import module 'no_such_package_xyz.mod'"),
    ("{mod}:Missing", "has no class 'Missing'.*GoodHand"),
    ("{mod}:NoPredict", "has no predict"),
    ("{mod}:Undeclared", "must declare hand_pose_convention"),
])
def test_python_plugin_errors(plugin_module, plugin, message):
    spec = None if plugin is None else plugin.format(mod=plugin_module)
    with pytest.raises(PluginError, match=message):
        HandOperator.from_run_config(Config().replace(hand={"backend": "python", "plugin": spec}))


def test_python_body_plugin_bad_path():
    with pytest.raises(PluginError, match=r"\[body\] plugin = 'nope_pkg:Body'"):
        PythonBodyBackend(BodyConfig(backend="python", plugin="nope_pkg:Body"), OperatorContext())


BODY_PLUGIN_SOURCE = '''
class SureBody:
    betas_std = 0.2

    def __init__(self, config, context):
        pass

    def predict(self, frames, inputs, stats):
        raise AssertionError("not called")


class BadBody(SureBody):
    betas_std = -1.0


class QuietBody:
    def __init__(self, config, context):
        pass

    def predict(self, frames, inputs, stats):
        raise AssertionError("not called")
'''


def test_python_body_plugin_declares_its_shape_uncertainty(tmp_path, monkeypatch):
    """A body plugin's `betas_std` goes to the body operator (its table's column); a negative one is an error; none
    declared leaves the operator's undeclared width."""
    (tmp_path / "my_body_plugin.py").write_text(BODY_PLUGIN_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        make = lambda name: PythonBodyBackend(BodyConfig(backend="python", plugin=f"my_body_plugin:{name}"),  # noqa
                                              OperatorContext())
        assert make("SureBody").betas_std == 0.2
        assert not hasattr(make("QuietBody"), "betas_std")
        with pytest.raises(PluginError, match="betas_std = -1.0 must be a number > 0"):
            make("BadBody")
    finally:
        sys.modules.pop("my_body_plugin", None)
