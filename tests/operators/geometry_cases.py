"""Small, exactly known inputs for the geometry operator tests (align, refine, smooth).

The body estimator sees the arm without the forearm's pronation (its elbow has no twist) and, optionally, with
perturbed shoulders; the hand estimator sees the true wrist rotation; the 2D keypoints are the true arm joints
projected with the weak-perspective camera. So every operator's effect can be checked against the truth.
"""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators import align as al
from tamaththul3d.workflow.config import Config

SIDES = ("left", "right")
#: Frame width and height (px) of the cases' tables: the projected arms stay inside it (keypoints outside the frame
#: count as unobserved, operators/keypoints.py).
IMAGE_SIZE = 1024
CAMERA = (500.0, 420.0, 640.0)  # s px/m, tx, ty: the signer (and its arms, however posed) inside the IMAGE_SIZE frame


def fill_table(name: str, n: int, columns: dict, metadata: dict | None = None) -> pa.Table:
    """A valid table of schema `name` with `columns` given and every other field at a neutral value."""
    cols = {}
    for f in schemas.get(name):
        if f.name in columns:
            cols[f.name] = columns[f.name]
        elif f.name == "video_id":
            cols[f.name] = ["v0"] * n
        elif f.name == "frame_index":
            cols[f.name] = np.arange(n, dtype=np.int32)
        elif f.name == "timestamp_s":
            cols[f.name] = np.arange(n) / 30.0
        elif pa.types.is_fixed_size_list(f.type):
            cols[f.name] = (pa.nulls(n, f.type) if f.nullable else np.zeros((n, f.type.list_size), np.float32))
        elif pa.types.is_boolean(f.type):
            cols[f.name] = np.ones(n, bool)
        elif pa.types.is_string(f.type):
            cols[f.name] = ["hand_estimator"] * n
        elif pa.types.is_integer(f.type):
            cols[f.name] = np.full(n, IMAGE_SIZE if "image" in f.name else 0, np.int32)
        else:
            cols[f.name] = (pa.nulls(n, f.type) if f.nullable else np.ones(n, np.float32))
    return schemas.build_table(name, cols, metadata)


def set_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.schema.get_field_index(name)
    field = table.schema.field(i)
    if pa.types.is_fixed_size_list(field.type):
        arr = schemas.numpy_to_column(np.asarray(values), field)
    else:
        arr = pa.array(values, type=field.type)
    return table.set_column(i, field, arr)


def make_case(body_model, n: int = 40, seed: int = 0, mirrored: bool = True, convention: str = "flat",
              max_twist: float = 1.4, shoulder_noise: float = 0.0):
    """Body and hands tables of n frames plus the ground truth they were made from."""
    rng = np.random.default_rng(seed)
    global_orient = np.array([math.pi, 0, 0]) + rng.normal(0, 0.1, (n, 3))
    body_pose = rng.normal(0, 0.15, (n, 21, 3))
    body_pose[:, [15, 16]] += rng.normal(0, 0.5, (n, 2, 3))     # shoulders
    body_pose[:, [17, 18]] += rng.normal(0, 0.4, (n, 2, 3))     # elbows
    betas = rng.normal(0, 0.5, (n, 10))
    transl = np.array([0.0, 0.2, 3.0]) + rng.normal(0, 0.02, (n, 3))
    rest = torch.from_numpy(al.rest_joints_of(body_model, betas))
    axes = ac.arm_rest_bones(rest)["forearm_axes"].numpy()     # (n, 2, 3)
    # Ground truth: the elbow additionally carries a pronation twist the body estimator does not see.
    twist = rng.uniform(-max_twist, max_twist, (n, 2))
    gt_pose = body_pose.copy()
    for k, elbow in enumerate((18, 19)):
        tw = Rotation.from_rotvec(axes[:, k] * twist[:, k, None])
        gt_pose[:, elbow - 1] = (Rotation.from_rotvec(body_pose[:, elbow - 1]) * tw).as_rotvec()
    wrist_glob = ac.wrist_glob_rotmats(torch.from_numpy(global_orient), torch.from_numpy(gt_pose)).numpy()
    target_rotvecs = Rotation.from_matrix(wrist_glob.reshape(-1, 3, 3)).as_rotvec().reshape(n, 2, 3)
    gt_hands = {s: rng.normal(0, 0.3, (n, 15, 3)) for s in SIDES}   # stored (mean-relative) finger poses
    means = {"left": body_model.hands_mean_left.reshape(15, 3), "right": body_model.hands_mean_right.reshape(15, 3)}
    hands_cols = {}
    for k, s in enumerate(SIDES):
        pose = gt_hands[s] + (means[s] if convention == "flat" else 0.0)
        orient = target_rotvecs[:, k]
        if s == "left" and mirrored:
            pose = pose * np.array([1, -1, -1])
            orient = orient * np.array([1, -1, -1])
        hands_cols[f"{s}_global_orient"] = orient.astype(np.float32)
        hands_cols[f"{s}_hand_pose"] = pose.reshape(n, 45).astype(np.float32)
        hands_cols[f"{s}_score"] = np.full(n, 0.9, np.float32)
        hands_cols[f"{s}_present"] = np.ones(n, bool)
    observed_pose = body_pose.copy()
    observed_pose[:, [15, 16]] += rng.normal(0, shoulder_noise, (n, 2, 3))
    body_cols = {"global_orient": global_orient.astype(np.float32),
                 "body_pose": observed_pose.reshape(n, 63).astype(np.float32),
                 "betas": betas.astype(np.float32), "transl": transl.astype(np.float32),
                 "body_score": np.full(n, 0.8, np.float32),
                 "left_hand_pose": rng.normal(0, 0.1, (n, 45)).astype(np.float32),
                 "right_hand_pose": rng.normal(0, 0.1, (n, 45)).astype(np.float32),
                 "camera_weak_perspective": np.tile(CAMERA, (n, 1)).astype(np.float32)}
    body = fill_table("body", n, body_cols)
    hands = fill_table("hands", n, hands_cols, {"hand_pose_convention": convention,
                                                  "left_hand_mirrored": "true" if mirrored else "false"})
    truth = {"target": wrist_glob, "twist": twist, "gt_hands": gt_hands, "axes": axes, "rest": rest.numpy(),
             "global_orient": global_orient, "body_pose": gt_pose, "transl": transl, "betas": betas}
    return body, hands, truth


def true_arm_points(truth) -> np.ndarray:
    """(N, 6, 3) camera-frame shoulders, elbows, wrists of the ground truth (operators.refine order)."""
    from tamaththul3d.operators.refine import arm_points
    return arm_points(torch.from_numpy(truth["global_orient"]), torch.from_numpy(truth["body_pose"]),
                      torch.from_numpy(truth["rest"]), torch.from_numpy(truth["transl"])).numpy()


def table_arm_points(table: pa.Table, truth) -> np.ndarray:
    from tamaththul3d.operators.refine import arm_points
    p = {c: torch.from_numpy(schemas.column_to_numpy(table, c, np.float64)) for c in ("global_orient", "body_pose",
                                                                                       "transl")}
    return arm_points(p["global_orient"], p["body_pose"], torch.from_numpy(truth["rest"]), p["transl"]).numpy()


def make_keypoints(truth, noise_px: float = 0.0, seed: int = 0, conf: float = 0.9) -> pa.Table:
    """MediaPipe Pose table whose arm landmarks are the truth projected (+ noise); other landmarks NaN."""
    from tamaththul3d.operators.refine import SUPERVISED_MEDIAPIPE
    pts = true_arm_points(truth)
    n = len(pts)
    uv = CAMERA[0] * pts[..., :2] + np.array(CAMERA[1:])
    uv = uv + np.random.default_rng(seed).normal(0, noise_px, uv.shape)
    kp = np.full((n, 33, 2), np.nan)
    cf = np.zeros((n, 33))
    kp[:, list(SUPERVISED_MEDIAPIPE)] = uv
    cf[:, list(SUPERVISED_MEDIAPIPE)] = conf
    return fill_table("keypoints", n, {"keypoints_2d": kp.reshape(n, 66).astype(np.float32),
                                       "keypoints_conf": cf.astype(np.float32),
                                       "world_landmarks": np.full((n, 99), np.nan, np.float32)},
                      {"keypoint_layout": "mediapipe_pose_33"})


def make_detections(n: int, boxes: np.ndarray | None = None, video_ids=None) -> pa.Table:
    boxes = np.tile([300.0, 440.0, 540.0, 870.0], (n, 1)) if boxes is None else boxes
    cols = {"person_box": boxes.astype(np.float32), "person_score": np.full(n, 0.9, np.float32),
            "track_id": np.zeros(n, np.int32)}
    if video_ids is not None:
        cols["video_id"] = list(video_ids)
    return fill_table("detections", n, cols)


def run_operator(cls, body_model, inputs: dict, **sections) -> pa.Table:
    """Run a geometry operator with the test body model and config overrides {section: {key: value}}.

    The cases here are observed through the weak-perspective CAMERA, so that is the run's camera unless a test
    names another (`body={"camera": ...}`)."""
    sections = {"body": {"camera": "weak_perspective"}, **sections}
    op = cls.from_run_config(Config().replace(**sections))
    op._heavy_body_model = body_model
    op._heavy_vposer = None  # read by refine only
    op._identity = op.identity()
    op._ready = True
    return op(inputs)


def aligned_wrist_glob(table: pa.Table) -> np.ndarray:
    go = torch.from_numpy(schemas.column_to_numpy(table, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(table, "body_pose", np.float64))
    return ac.wrist_glob_rotmats(go, bp).numpy()
