"""align: coordinate conversion, left-hand mirroring and geometric forearm alignment (paper steps 1-3 and 6).

For every frame of a shard at once (no frame loop), in float64:
1. the hand table is converted once, by the conventions it declares in its schema metadata: a mirrored left hand
   (WiLoR/HaMeR flip left crops) is mirrored back, M R M with M = diag(-1, 1, 1), i.e. (x, y, z) -> (x, -y, -z)
   in axis-angle, for the wrist and all 15 finger rotations; a `flat` hand pose becomes SMPL-X mean-relative,
   stored = axis_angle_flat - hands_mean (left: hands_meanl, after mirroring);
2. the forearm is re-solved in closed form so that the SMPL-X wrist's global rotation equals the hand estimator's
   global wrist rotation R_target exactly (`solve_forearm`);
3. where a hand is missing, not finite, or below `align.min_hand_score`, the body estimator's own hand pose and
   wrist are kept (`*_hand_source = body_fallback`).
Each video is split at its cuts (a new shot or signer; `signer_segments`, the smoother's rule and [smooth]
thresholds) into `signer_segment`s, and every frame of a segment takes one body shape: the median of the body
estimator's betas over the segment's valid frames (`[align] shape = "segment"`). One signer has one shape; a body
estimator's per-frame betas move with its noise and, for the embedded one, firm up as a video streams in, and the
animation exports, which bake one shape per video, would put the hands away from the release's joints on such
frames (docs/decisions.md has the figures). `frame` keeps the estimator's per-frame betas; the face fit and the
depth operator take one shape per segment either way.

Two forearm methods (config `align.forearm`; both in `solve_forearm`, which writes out the steps):
- both: Eq. 4 solves the elbow that gives the wrist the hand estimator's rotation R_target; from it the wrist's
  relative rotation with respect to the body estimator's forearm, R_rel = (G_shoulder R_elbow)^T R_target; a
  twist R_twist about the forearm axis f is taken out of R_rel, the forearm turns by it, R_elbow <- R_elbow R_twist,
  and the remainder stays at the wrist, R_wrist <- R_twist^T R_rel (Eq. 6). Because R_twist f = f the elbow and
  wrist positions never move (refine's fitted wrist survives the re-solve), and G_sh R_elbow R_wrist == R_target.
- `paper` (Eq. 5 as written): the twist angle is the AXIS-ANGLE PROJECTION log(R_rel) . f;
- `swing_twist`: the twist is the QUATERNION swing-twist split, R_rel = swing @ twist, so the wrist keeps a pure
  swing (zero twist).
They agree for a pure twist and drift apart with the swing: for 60 deg swing + 90 deg twist the projection moves
80.9 deg into the forearm and leaves 9.1 deg of twist at the wrist; swing-twist moves the full 90 deg.
`align.forearm_twist_limit_deg` bounds the forearm's own twist for both (excess dropped; see `solve_forearm`).
The default is chosen by benchmarks/integration.py (key `align_methods`) on the synthetic ground truth of
synthetic/motion.py, whose wrists carry flexion, deviation and a per-signer share (0.1-0.4) of the forearm twist,
seen by the error models of synthetic/observations.py (20 x 150 frames, stand-in model). Measured there, the two
methods tie: arm-joint error after align 45.96 mm for both (neither moves a joint), broken wrists 0 for both,
elbow-twist error against the truth's split 10.58 deg (swing_twist) vs 10.49 deg (paper), wrist-twist error 5.74
vs 5.64 deg, the paper's wrist twist p99 1.2 deg after align (the wrist swings there are small: p99 32 deg), and
after refine and smooth (each re-solves the forearm, re-projecting the paper's remainder) every figure agrees to
0.01 mm / 0.01 deg (hand error in the camera frame 26.56 / 28.84 mm left / right for both). `swing_twist` stays the
default on that tie: its wrist twist is zero by construction, so no frame can have a broken wrist whatever the
swing, and a second re-solve (refine, smooth) changes nothing, while the paper's split depends on how many times
it is applied.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pyarrow as pa
import torch
from tamaththul3d.kinematics.fk import local_to_global
from tamaththul3d.kinematics.rotations import (
    geodesic_interpolate,
    is_rotation_matrix,
    mirror_rotvec,
    projection_twist_angle,
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    twist_angle,
)
from tamaththul3d import schemas
from tamaththul3d.settings import opt

from .base import GeometryOperator, OperatorContext
from .fit.arm_chain import arm_rest_bones, local_arm_rotmats, wrist_glob_rotmats
from .fit.camera import table_camera
from .fit.indices import ARM_SLOTS, ARM_TREE_PARENTS, SIDE_JOINTS, SIDES
from .fit.temporal import BETAS_CUT_THRESHOLD, CUT_THRESHOLD, segment_groups, segment_ids
from .tables import TableKeyError, check_same_keys  # noqa: F401  (refine, smooth and tests import them here)

if TYPE_CHECKING:
    from .face import FaceConfig

#: The [align] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class AlignConfig:
    forearm: Literal["swing_twist", "paper"] = opt(
        "swing_twist",
        "forearm alignment (operators/align.py `solve_forearm`): both solve the elbow (the paper's Eq. 4), take the "
        "twist about the forearm axis of the wrist's relative rotation, turn the forearm by it and put the rest at "
        "the wrist (Eq. 6); `paper` takes that twist by axis-angle projection (Eq. 5), `swing_twist` by the "
        "quaternion swing-twist split (zero wrist twist left). Replaces the old key `method`")
    forearm_twist_limit_deg: float = opt(
        90.0, "range of the forearm's twist (elbow's local twist about the forearm axis, from the rest pose) that "
              "the alignment may produce, both methods; a larger turn asked by the hand estimator is cut here (the "
              "excess is dropped). 90 deg: published pronation/supination ranges (about 80-90 deg each way from "
              "neutral; SMPL-X's palm-down rest is neutral); 180 turns the limit off", min=0, max=180)
    min_hand_score: float = opt(0.3, "hands below this confidence fall back to the body estimator's hand", min=0, max=1)
    broken_wrist_deg: float = opt(45.0, "a wrist twist beyond this counts as a broken wrist", min=0, max=180)
    unseen_legs: Literal["keep", "rest"] = opt(
        "keep", "legs of frames whose hips, knees and ankles were not all seen (lower_body_observed false): `keep` "
                "the body estimator's (the embedded one already leaves unseen leg joints at rest) or `rest`")
    shape: Literal["segment", "frame"] = opt(
        "segment", "the body shape the avatar takes: `segment`, one per signer segment (the median of the body "
                   "estimator's betas over the segment's valid frames: one signer has one shape, and the animation "
                   "exports, which bake one shape per video, then reproduce the release's joints), or `frame`, the "
                   "body estimator's own per frame")


ForearmMethod = Literal["swing_twist", "paper"]
FOREARM_METHODS: tuple[str, ...] = ("swing_twist", "paper")
DEFAULT_FOREARM: ForearmMethod = "swing_twist"
#: [align] shape: one body shape per signer segment, or the body estimator's per frame.
SHAPE_MODES: tuple[str, ...] = ("segment", "frame")


#: The body table's columns aligned carries as they are: keys, image size, the camera's intrinsics and the body
#: estimator's shape uncertainty.
_BODY_COLUMNS_KEPT = ("video_id", "frame_index", "timestamp_s", "image_width", "image_height", "camera_focal_px",
                      "camera_principal_px", "betas_std")
_PARAM_COLUMNS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "betas",
                  "expression", "transl")


# ---------------------------------------------------------------------------------------------------------------
# Shared helpers (refine and smooth use them too)
# ---------------------------------------------------------------------------------------------------------------

def rest_joints_of(body_model: Any, betas: np.ndarray) -> np.ndarray:
    """Rest-pose joints (N, 55, 3) float64 metres for betas (N, 10)."""
    rest = body_model.rest_joints(torch.as_tensor(np.asarray(betas, dtype=np.float64)))
    return np.asarray(rest.detach().cpu().numpy() if isinstance(rest, torch.Tensor) else rest, dtype=np.float64)


def finite_rows(*arrays: np.ndarray) -> np.ndarray:
    """(N,) bool: rows where every value of every (N, ...) array is finite."""
    ok = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        ok &= np.isfinite(a.reshape(len(a), -1)).all(axis=1)
    return ok


def read_params(table: pa.Table) -> dict[str, np.ndarray]:
    """SMPL-X parameter columns as float64 arrays: global_orient (N,3), body_pose (N,21,3), hands (N,15,3), ..."""
    return {name: schemas.column_to_numpy(table, name, np.float64) for name in _PARAM_COLUMNS}


def check_rotations(name: str, rotmats: torch.Tensor, tol: float = 1e-4) -> None:
    """Raise ValueError naming `name` if any matrix is not a proper rotation (or is not finite)."""
    ok = is_rotation_matrix(rotmats, tol=tol)
    if not bool(ok.all()):
        bad = int((~ok).sum())
        raise ValueError(f"'{name}' holds {bad} matrices that are not proper rotations (|R R^T - I| > {tol}, "
                         "det <= 0 or non-finite); convert estimator output with rotvec_to_rotmat or re-orthonormalise "
                         "it (roma.special_procrustes) before aligning")


def forearm_twist_angle(rel_rotmats: torch.Tensor, forearm_axes: torch.Tensor, method: ForearmMethod,
                        ) -> torch.Tensor:
    """The twist about the forearm axis that a forearm method extracts from a relative rotation, radians (...).

    rel_rotmats: (..., 3, 3) the wrist's relative rotation (see `solve_forearm`); forearm_axes: (..., 3) unit f.
    `swing_twist`: the quaternion swing-twist angle (`kinematics.rotations.twist_angle`), rel == swing @ twist.
    `paper`: the axis-angle projection log(rel) . f (Eq. 5, `kinematics.rotations.projection_twist_angle`).
    """
    if method == "paper":
        return projection_twist_angle(rel_rotmats, forearm_axes)
    return twist_angle(rel_rotmats, forearm_axes)


def solve_forearm(shoulder_glob_rotmats: torch.Tensor, elbow_rel_rotmats: torch.Tensor,
                  wrist_rel_rotmats: torch.Tensor, target_wrist_glob_rotmats: torch.Tensor,
                  forearm_axes: torch.Tensor, method: ForearmMethod = DEFAULT_FOREARM,
                  twist_limit_rad: float = math.pi, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form elbow and wrist local rotations that give the wrist the hand estimator's global rotation.

    shoulder_glob_rotmats: (..., 3, 3) the elbow's parent (shoulder) global rotation, camera frame.
    elbow_rel_rotmats, wrist_rel_rotmats: (..., 3, 3) the body estimator's local rotations (parent frames).
    target_wrist_glob_rotmats: (..., 3, 3) the hand estimator's global wrist rotation, camera frame.
    forearm_axes: (..., 3) unit rest-pose elbow->wrist direction (elbow frame); see `arm_rest_bones`.
    method: "swing_twist" or "paper" (module docstring). twist_limit_rad: range of the elbow's own twist about f
        (the forearm's pronation/supination from the rest pose) that the alignment may produce (module docstring).
    All inputs broadcast; float32 or float64. Returns (elbow_rel_rotmats, wrist_rel_rotmats).
    G_shoulder @ elbow @ wrist == target to rounding wherever the limit is not reached.

    Both methods, step by step (the paper's Eq. 4-6; they differ only in step 3):
    1. Eq. 4, the elbow solve: E4 = G_sh^T R_target R_wrist^T is the elbow that would give the wrist the target with
       the body estimator's wrist kept;
    2. the wrist's relative rotation with respect to the body estimator's forearm:
       R_rel = R_elbow^T E4 R_wrist = (G_sh R_elbow)^T R_target;
    3. Eq. 5, its twist about f: the angle phi = log(R_rel) . f (paper: axis-angle projection) or the quaternion
       swing-twist angle (swing_twist); R_twist = exp(phi f);
    4. Eq. 6, composition: R_elbow <- R_elbow R_twist (the forearm turns; R_twist f = f, so the elbow and wrist
       positions do not move) and R_wrist <- R_twist^T R_rel (the remainder at the wrist).
    With swing_twist the remainder is a pure swing (zero wrist twist). With paper the remainder keeps the twist the
    projection missed (9.1 deg for a 60 deg swing + 90 deg twist: projection 80.9 deg vs quaternion 90 deg).
    Twist limit: the elbow's quaternion twist after step 4, theta_body + phi, is clamped to
    [-limit, limit] (never further out than the body estimator's own theta_body); the excess is dropped, not
    put at the wrist, so an impossible forearm turn (e.g. a palm flipped by 180 deg by the hand estimator) reaches
    neither the forearm nor the wrist, and the hand then differs from the target by exactly the excess.
    """
    if method not in FOREARM_METHODS:
        raise ValueError(f"unknown forearm method {method!r}; choose one of {FOREARM_METHODS}")
    if check:
        for name, r in (("shoulder_glob_rotmats", shoulder_glob_rotmats), ("elbow_rel_rotmats", elbow_rel_rotmats),
                        ("wrist_rel_rotmats", wrist_rel_rotmats),
                        ("target_wrist_glob_rotmats", target_wrist_glob_rotmats)):
            check_rotations(name, r)
    elbow_eq4 = (shoulder_glob_rotmats.transpose(-1, -2) @ target_wrist_glob_rotmats
                 @ wrist_rel_rotmats.transpose(-1, -2))
    rel = elbow_rel_rotmats.transpose(-1, -2) @ elbow_eq4 @ wrist_rel_rotmats
    phi = forearm_twist_angle(rel, forearm_axes, method)
    unit = forearm_axes / torch.linalg.vector_norm(forearm_axes, dim=-1, keepdim=True)
    full_twist = rotvec_to_rotmat(phi[..., None] * unit)
    wrist = full_twist.transpose(-1, -2) @ rel
    if twist_limit_rad < math.pi:
        theta_body = twist_angle(elbow_rel_rotmats, forearm_axes)
        lo = torch.minimum(theta_body, torch.full_like(theta_body, -twist_limit_rad))
        hi = torch.maximum(theta_body, torch.full_like(theta_body, twist_limit_rad))
        phi = torch.clamp(theta_body + phi, lo, hi) - theta_body
    elbow = elbow_rel_rotmats @ rotvec_to_rotmat(phi[..., None] * unit)
    return elbow, wrist


def substitute_wrist(shoulder_glob_rotmats: torch.Tensor, elbow_rel_rotmats: torch.Tensor,
                     target_wrist_glob_rotmats: torch.Tensor) -> torch.Tensor:
    """The naive baseline: plain substitution of the hand's wrist rotation, all of it at the wrist.

    Returns wrist_rel_rotmats (..., 3, 3) = (G_shoulder R_elbow)^T R_target; the forearm does not turn, so a large
    pronation shows up as a large wrist twist (a broken wrist).
    """
    return (shoulder_glob_rotmats @ elbow_rel_rotmats).transpose(-1, -2) @ target_wrist_glob_rotmats


def realign_forearms(global_orient: torch.Tensor, body_pose: torch.Tensor, target_wrist_glob: torch.Tensor,
                     forearm_axes: torch.Tensor, use_target: torch.Tensor, method: ForearmMethod,
                     twist_limit_rad: float = math.pi) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-solve both forearms so that the wrists' global rotations equal `target_wrist_glob` where `use_target`.

    global_orient (N, 3), body_pose (N, 21, 3) radians; target_wrist_glob (N, 2, 3, 3); forearm_axes (N, 2, 3);
    use_target (N, 2) bool. Returns (body_pose (N, 21, 3) with new elbow/wrist rotvecs where used,
    wrist_twist_rad (N, 2) of the wrists' final local rotations about the forearm axes).
    """
    local = local_arm_rotmats(global_orient, body_pose)
    glob = local_to_global(local, ARM_TREE_PARENTS)
    sh, el, wr = (list(ARM_SLOTS[k]) for k in ("shoulder", "elbow", "wrist"))
    elbow_new, wrist_new = solve_forearm(glob[:, sh], local[:, el], local[:, wr], target_wrist_glob, forearm_axes,
                                         method, twist_limit_rad, check=False)
    keep = use_target[..., None, None]
    elbow_rel = torch.where(keep, elbow_new, local[:, el])
    wrist_rel = torch.where(keep, wrist_new, local[:, wr])
    out = body_pose.clone()
    for k, side in enumerate(SIDES):
        _, _, elbow_joint, wrist_joint = SIDE_JOINTS[side]
        use = use_target[:, k, None]
        out[:, elbow_joint - 1] = torch.where(use, rotmat_to_rotvec(elbow_rel[:, k]), body_pose[:, elbow_joint - 1])
        out[:, wrist_joint - 1] = torch.where(use, rotmat_to_rotvec(wrist_rel[:, k]), body_pose[:, wrist_joint - 1])
    return out, twist_angle(wrist_rel, forearm_axes)


def convert_hands(hands: pa.Table, hands_mean_left: np.ndarray, hands_mean_right: np.ndarray,
                  ) -> dict[str, dict[str, np.ndarray]]:
    """Convert the hand table once, by the conventions declared in its schema metadata.

    hands_mean_left/right: (45,) float, radians, the model's hands_meanl / hands_meanr (flat axis-angle).
    Returns per side {"present" (N,) bool, "score" (N,) float64, "wrist_rotvecs" (N, 3) radians, camera frame of
    the subject (mirrored back), "hand_pose" (N, 15, 3) radians, SMPL-X mean-relative, "finite" (N,) bool}.
    """
    meta = hands.schema.metadata or {}
    convention = meta.get(b"hand_pose_convention", b"").decode()
    mirrored = meta.get(b"left_hand_mirrored", b"").decode()
    if convention not in ("flat", "mean_relative") or mirrored not in ("true", "false"):
        raise schemas.SchemaError(
            f"hands table declares hand_pose_convention={convention!r}, left_hand_mirrored={mirrored!r}; the hand "
            "backend must declare flat|mean_relative and true|false in the schema metadata")
    means = {"left": np.asarray(hands_mean_left, np.float64).reshape(15, 3),
             "right": np.asarray(hands_mean_right, np.float64).reshape(15, 3)}
    out = {}
    for side in SIDES:
        wrist = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_global_orient", np.float64))
        pose = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_hand_pose", np.float64))
        if side == "left" and mirrored == "true":
            # A mirrored left hand is a right hand in the YZ-mirrored camera frame: M R M for every rotation.
            wrist, pose = mirror_rotvec(wrist), mirror_rotvec(pose)
        pose = pose.numpy()
        if convention == "flat":
            pose = pose - means[side]
        wrist = wrist.numpy()
        score = hands.column(f"{side}_score").to_numpy(zero_copy_only=False).astype(np.float64)
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        out[side] = {"present": present, "score": np.nan_to_num(score, nan=0.0), "wrist_rotvecs": wrist,
                     "hand_pose": pose, "finite": finite_rows(wrist, pose) & np.isfinite(score)}
    return out


# ---------------------------------------------------------------------------------------------------------------
# Hand gaps
# ---------------------------------------------------------------------------------------------------------------

def hand_gap_plan(detected: np.ndarray, video_ids: np.ndarray, timestamps_s: np.ndarray, eligible: np.ndarray,
                  max_gap_s: float, blend_s: float) -> dict[str, np.ndarray]:
    """Which frames of one hand to fill between detections and which to blend into the fallback (vectorised).

    detected: (N,) bool, frames whose hand comes from the hand estimator; video_ids (N,) (rows of a video
    contiguous, frame order); timestamps_s (N,) float64 s; eligible: (N,) bool, frames that can take a hand at all
    (the body estimator found the signer). A hole is a run of undetected frames between two detections of the same
    video; its length is the time from the frame after the first detection to the second detection (k missing
    frames at interval dt: k dt). Returns
    - `fill` (N,) bool: eligible frames of holes of at most max_gap_s; `prev`, `next` (N,) int the bounding
      detections (valid where fill) and `fraction` (N,) in (0, 1), the time fraction from prev to next;
    - `blend` (N,) bool: other eligible undetected frames within blend_s of a detection of the same video;
      `source` (N,) int that detection, `weight` (N,) in (0, 1) its share, 1 - d / (blend_s + dt) at time d from
      it (dt the frame interval next to it), so that blend_s = 0.1 s at 30 fps gives 0.75, 0.5, 0.25, then 0.
    """
    n = len(detected)
    idx = np.arange(n)
    same_video = lambda j: (j >= 0) & (j < n) & (video_ids[np.clip(j, 0, n - 1)] == video_ids)  # noqa: E731
    prev = np.maximum.accumulate(np.where(detected, idx, -1))
    nxt = np.minimum.accumulate(np.where(detected, idx, n)[::-1])[::-1]
    has_prev, has_next = same_video(prev) & ~detected, same_video(nxt) & ~detected
    p, q = np.clip(prev, 0, n - 1), np.clip(nxt, 0, n - 1)
    t = np.asarray(timestamps_s, np.float64)
    dt_after_prev = t[np.clip(p + 1, 0, n - 1)] - t[p]
    dt_before_next = t[q] - t[np.clip(q - 1, 0, n - 1)]
    hole_s = t[q] - t[p] - dt_after_prev
    # 1e-6 s of slack: k frames at 1/30 s must count as k/30 s whatever the rounding of the timestamps.
    fill = has_prev & has_next & (hole_s <= max_gap_s + 1e-6) & eligible
    with np.errstate(invalid="ignore", divide="ignore"):
        fraction = np.where(fill, (t - t[p]) / np.where(fill, t[q] - t[p], 1.0), 0.0)
    d_prev = np.where(has_prev, t - t[p], np.inf)
    d_next = np.where(has_next, t[q] - t, np.inf)
    from_prev = d_prev <= d_next
    d = np.where(from_prev, d_prev, d_next)
    dt = np.where(from_prev, dt_after_prev, dt_before_next)
    with np.errstate(invalid="ignore"):
        weight = np.clip(1.0 - d / (blend_s + dt), 0.0, 1.0) if blend_s > 0 else np.zeros(n)
    weight = np.nan_to_num(weight, nan=0.0)
    blend = (weight > 1e-9) & ~fill & ~detected & eligible & (has_prev | has_next)   # 1e-9: rounding of 1 - 1
    return {"fill": fill, "prev": p, "next": q, "fraction": fraction, "blend": blend,
            "source": np.where(from_prev, p, q), "weight": np.where(blend, weight, 0.0)}


def _interpolate(a: torch.Tensor, b: torch.Tensor, fraction: np.ndarray) -> torch.Tensor:
    """Geodesic interpolation of rotations a, b (N, ..., 3, 3) with one fraction per row (N,)."""
    f = torch.from_numpy(np.asarray(fraction, np.float64)).reshape((-1,) + (1,) * (a.ndim - 3))
    return geodesic_interpolate(a, b, f.expand(a.shape[:-2]))


# ---------------------------------------------------------------------------------------------------------------
# The operator
# ---------------------------------------------------------------------------------------------------------------

class AlignOperator(GeometryOperator):
    """Body + hands -> aligned SMPL-X parameters (see the module docstring)."""

    name = "align"
    inputs = ("body", "hands")
    #: The face operator's table (operators/face_align.py; without it the body's face is kept), the pose
    #: keypoints (they say whether the legs were seen: `lower_body_observed`) and the detections (the signer box and
    #: track, which with the body's shape say where a video cuts to another shot or signer: `signer_segment`).
    optional_inputs = ("faces", "keypoints", "detections")
    output = "aligned"
    config_section = "align"

    def __init__(self, config: AlignConfig, context: OperatorContext | None = None, *,
                 max_gap_s: float | None = None, fallback_blend_s: float | None = None,
                 face: "FaceConfig | None" = None, cut_thresholds: tuple[float, float] | None = None):
        """max_gap_s / fallback_blend_s: the hand gap settings of the run's [hand] section (its defaults when
        None): holes up to max_gap_s are interpolated, fallback runs are blended in and out over fallback_blend_s.
        face: the run's [face] section (how the SMPL-X face is fitted to the faces table; its defaults when None).
        cut_thresholds: the run's [smooth] (cut_threshold, betas_cut_threshold), where a video cuts
        (`signer_segment`; its defaults when None)."""
        super().__init__(config, context)
        from .face import FaceConfig
        from .hand import HandConfig
        self.method: ForearmMethod = config.forearm
        self.twist_limit_rad = math.radians(config.forearm_twist_limit_deg)
        self.min_hand_score = float(config.min_hand_score)
        self.max_gap_s = float(HandConfig().max_gap_s if max_gap_s is None else max_gap_s)
        self.blend_s = float(HandConfig().fallback_blend_s if fallback_blend_s is None else fallback_blend_s)
        self.face = face if face is not None else FaceConfig()
        self.unseen_legs = config.unseen_legs
        self.shape = config.shape
        self.cut_thresholds = default_cut_thresholds() if cut_thresholds is None else tuple(map(float, cut_thresholds))

    @classmethod
    def from_run_config(cls, run_config: Any) -> "AlignOperator":
        return cls(run_config.align, OperatorContext.of(run_config), max_gap_s=run_config.hand.max_gap_s,
                   fallback_blend_s=run_config.hand.fallback_blend_s, face=run_config.face,
                   cut_thresholds=(run_config.smooth.cut_threshold, run_config.smooth.betas_cut_threshold))

    def identity(self) -> dict[str, Any]:
        return {"operator": self.name, "forearm": self.method, "forearm_twist_limit_rad": self.twist_limit_rad,
                "min_hand_score": self.min_hand_score, "max_gap_s": self.max_gap_s, "fallback_blend_s": self.blend_s,
                "face": {"source": self.face.source, "enabled": self.face.enabled}, "unseen_legs": self.unseen_legs,
                "cut_thresholds": list(self.cut_thresholds), "shape": self.shape}

    def compute(self, inputs: dict[str, pa.Table]) -> dict[str, Any]:
        faces, keypoints, detections = inputs.get("faces"), inputs.get("keypoints"), inputs.get("detections")
        for name, table in (("faces", faces), ("keypoints", keypoints), ("detections", detections)):
            if table is not None:
                check_same_keys(inputs["body"], table, "body", name)
        return align_tables(inputs["body"], inputs["hands"], self._heavy_body_model, method=self.method,
                            twist_limit_rad=self.twist_limit_rad, min_hand_score=self.min_hand_score,
                            max_gap_s=self.max_gap_s, blend_s=self.blend_s, faces=faces, face_config=self.face,
                            keypoints=keypoints, unseen_legs=self.unseen_legs, detections=detections,
                            cut_thresholds=self.cut_thresholds, shape=self.shape)


def default_cut_thresholds() -> tuple[float, float]:
    """The [smooth] section's defaults of (cut_threshold, betas_cut_threshold) (`fit.temporal`, their one source)."""
    return float(CUT_THRESHOLD), float(BETAS_CUT_THRESHOLD)


def signer_shapes(betas: np.ndarray, video_ids: np.ndarray, body_valid: np.ndarray, segments: np.ndarray,
                  shape: str) -> np.ndarray:
    """(N, B) the body shape each frame takes under [align] shape: "segment", the median of the body estimator's
    betas (N, B) over the valid frames of the frame's signer segment (segments (N,) int within each video), or
    "frame", the estimator's own."""
    from .face_align import per_segment_median
    if shape == "segment":
        return per_segment_median(betas, video_ids, body_valid, segments)
    if shape == "frame":
        return betas
    raise ValueError(f"unknown align.shape {shape!r}; choose one of {SHAPE_MODES}")


def signer_segments(body: pa.Table, detections: pa.Table | None, betas: np.ndarray, body_valid: np.ndarray,
                    cut_thresholds: tuple[float, float]) -> np.ndarray:
    """(N,) int32: each frame's segment within its video (`fit.temporal.segment_ids`): the detections' signer box
    and track where there is a detections table, and the body estimator's shape (betas (N, 10), body_valid (N,))."""
    n = body.num_rows
    if detections is None:
        boxes, tracks = np.full((n, 4), np.nan), np.full(n, -1, np.int64)
    else:
        boxes = schemas.column_to_numpy(detections, "person_box", np.float64)
        tracks = detections.column("track_id").to_numpy(zero_copy_only=False).astype(np.int64)
    return segment_ids(body.column("video_id").to_numpy(zero_copy_only=False), boxes, tracks, betas,
                       np.asarray(body_valid, bool), *cut_thresholds)


def signer_groups(aligned: pa.Table) -> np.ndarray:
    """(N,) int64: one id per (video, signer segment) of the aligned table's frames (0, 1, ... in sorted order):
    the groups that take one body shape (the depth operator's hand and face models)."""
    return segment_groups(aligned.column("video_id").to_numpy(zero_copy_only=False),
                          aligned.column("signer_segment").to_numpy(zero_copy_only=False))


#: MediaPipe Pose hips, knees, ankles (both sides) and the visibility at which they count as seen.
LEG_LANDMARKS = (23, 24, 25, 26, 27, 28)
LEG_MIN_VISIBILITY = 0.5
#: body_pose rows (joint - 1) of the legs: hips 1/2, knees 4/5, ankles 7/8, feet 10/11.
LEG_BODY_POSE_ROWS = (0, 1, 3, 4, 6, 7, 9, 10)


def lower_body_observed(keypoints: pa.Table | None, n: int) -> np.ndarray:
    """(N,) bool: both legs' hips, knees and ankles seen (visibility >= LEG_MIN_VISIBILITY, inside the frame: a
    joint the frame cuts off is MediaPipe's guess, operators/keypoints.py); all False without keypoints (nothing
    says the legs were seen)."""
    from .keypoints import table_landmarks_in_image

    if keypoints is None:
        return np.zeros(n, bool)
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, list(LEG_LANDMARKS)]
    in_frame = table_landmarks_in_image(keypoints)[:, list(LEG_LANDMARKS)]
    detected = keypoints.column("pose_detected").to_numpy(zero_copy_only=False).astype(bool)
    return detected & ((np.nan_to_num(conf) >= LEG_MIN_VISIBILITY) & in_frame).all(-1)


def align_tables(body: pa.Table, hands: pa.Table, body_model: Any, *, method: ForearmMethod = DEFAULT_FOREARM,
                 twist_limit_rad: float = math.radians(90.0), min_hand_score: float = 0.3,
                 max_gap_s: float = 0.3, blend_s: float = 0.1, align_forearm: bool = True,
                 faces: pa.Table | None = None, face_config: Any = None, keypoints: pa.Table | None = None,
                 unseen_legs: str = "keep", detections: pa.Table | None = None,
                 cut_thresholds: tuple[float, float] | None = None, shape: str = "segment") -> dict[str, Any]:
    """The columns of the `aligned` table (the operator's work, callable without an operator).

    align_forearm=False only converts and substitutes the finger poses (the ablation's `coord_conversion` row):
    the wrist keeps the body estimator's rotation. faces / face_config: the face operator's table and the [face]
    section (operators/face_align.py); without a faces table the body estimator's jaw and expression are kept.
    keypoints: the pose keypoints, for `lower_body_observed`; unseen_legs: "keep" the body estimator's legs where
    they were not observed, or "rest" (zero rotations). detections / cut_thresholds: the detect operator's table
    (None: cuts from the shape alone) and [smooth] (cut_threshold, betas_cut_threshold) (None: their defaults),
    which split each video into signer segments (`signer_segments`); shape: [align] shape (`signer_shapes`).

    Hand gaps (`hand_gap_plan`) are handled here because this is where the hand source is chosen per frame and
    where the hand is in one convention (mirrored back, mean-relative, wrist in the camera frame): a filled frame
    then goes through the same forearm alignment as a detected one, so refine and smooth see an ordinary aligned
    arm, and the hand table stays what the estimator said. Filled frames: the finger rotations (full pose,
    stored + hands_mean) and the wrist's global target rotation are interpolated on the SO(3) geodesic between
    the two detections (source `interpolated`, hand score 0: no estimator saw it). Blend frames (the first and
    last `blend_s` of a fallback run next to a detection) go from the detected hand to the body's own hand on the
    geodesic, fingers and wrist, and keep the source `body_fallback`.
    """
    params = read_params(body)
    n = body.num_rows
    body_valid = body.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    body_score = body.column("body_score").to_numpy(zero_copy_only=False).astype(np.float32)
    # A frame whose body parameters are not finite is flagged invalid and reset to the rest pose, never aligned.
    finite_body = finite_rows(*params.values())
    body_valid = body_valid & finite_body
    body_score = np.where(finite_body, np.nan_to_num(body_score, nan=0.0), 0.0).astype(np.float32)
    for k, v in params.items():
        v[~finite_body] = 0.0
    # The face: jaw, expression, eyes from the face operator; head and neck made consistent with it.
    from .face import FaceConfig
    from .face_align import align_face
    _, focal, principal = table_camera(body)
    segments = signer_segments(body, detections, params["betas"], body_valid,
                               default_cut_thresholds() if cut_thresholds is None else cut_thresholds)
    video_ids = body.column("video_id").to_numpy(zero_copy_only=False)
    params["betas"] = signer_shapes(params["betas"], video_ids, body_valid, segments, shape)
    params, face_columns = align_face(params, body_valid, faces, body_model, face_config or FaceConfig(),
                                      camera=(focal, principal), segments=segments)
    hand = convert_hands(hands, body_model.hands_mean_left, body_model.hands_mean_right)
    detected = np.stack([hand[s]["present"] & hand[s]["finite"] & (hand[s]["score"] >= min_hand_score) & body_valid
                         for s in SIDES], axis=1)  # (N, 2)

    global_orient = torch.from_numpy(params["global_orient"])
    body_pose = torch.from_numpy(params["body_pose"].copy())
    rest = torch.from_numpy(rest_joints_of(body_model, params["betas"]))
    axes = arm_rest_bones(rest)["forearm_axes"]
    target_rotvecs = np.stack([np.where(detected[:, k, None], hand[s]["wrist_rotvecs"], 0.0)
                               for k, s in enumerate(SIDES)], axis=1)
    target = rotvec_to_rotmat(torch.from_numpy(target_rotvecs))          # (N, 2, 3, 3) camera frame
    body_wrists = wrist_glob_rotmats(global_orient, body_pose)           # the fallback's own wrists
    timestamps = body.column("timestamp_s").to_numpy()
    means = {"left": np.asarray(body_model.hands_mean_left, np.float64).reshape(15, 3),
             "right": np.asarray(body_model.hands_mean_right, np.float64).reshape(15, 3)}
    hand_pose, plans = {}, {}
    use = detected.copy()
    for k, side in enumerate(SIDES):
        plan = plans[side] = hand_gap_plan(detected[:, k], video_ids, timestamps, body_valid, max_gap_s, blend_s)
        fill, blend = plan["fill"], plan["blend"]
        pose = np.where(detected[:, k, None, None], hand[side]["hand_pose"], params[f"{side}_hand_pose"])
        if fill.any() or blend.any():
            # Only the rows that change and the detections they come from are converted (a few % of the frames).
            fill_rows, blend_rows = np.flatnonzero(fill), np.flatnonzero(blend)
            p, q, frac = plan["prev"][fill_rows], plan["next"][fill_rows], plan["fraction"][fill_rows]
            src, w = plan["source"][blend_rows], plan["weight"][blend_rows]
            rows = np.unique(np.concatenate((fill_rows, p, q, blend_rows, src)))
            at = np.full(len(pose), -1)
            at[rows] = np.arange(len(rows))
            full = rotvec_to_rotmat(torch.from_numpy(pose[rows] + means[side]))        # (R, 15, 3, 3)
            tk = target[:, k].clone()
            new_fill = _interpolate(full[at[p]], full[at[q]], frac)
            new_blend = _interpolate(full[at[blend_rows]], full[at[src]], w)
            tk[fill_rows] = _interpolate(tk[p], tk[q], frac)
            tk[blend_rows] = _interpolate(body_wrists[blend_rows, k], tk[src], w)
            target[:, k] = tk
            pose = pose.copy()
            pose[fill_rows] = rotmat_to_rotvec(new_fill).numpy() - means[side]
            pose[blend_rows] = rotmat_to_rotvec(new_blend).numpy() - means[side]
            use[:, k] |= fill | blend
        hand_pose[side] = pose
    use_t = torch.from_numpy(use)
    if align_forearm:
        body_pose, twist = realign_forearms(global_orient, body_pose, target, axes, use_t, method, twist_limit_rad)
    else:
        _, twist = realign_forearms(global_orient, body_pose, target, axes, torch.zeros_like(use_t), method,
                                    twist_limit_rad)

    out: dict[str, Any] = {c: body.column(c) for c in _BODY_COLUMNS_KEPT}
    for c in ("global_orient", "jaw_pose", "betas", "expression", "transl"):
        out[c] = params[c].astype(np.float32)
    out["body_pose"] = body_pose.numpy().astype(np.float32)
    cam = schemas.column_to_numpy(body, "camera_weak_perspective", np.float64)
    out["camera_weak_perspective"] = np.where(finite_rows(cam)[:, None], cam, 0.0).astype(np.float32)
    for k, side in enumerate(SIDES):
        out[f"{side}_hand_pose"] = hand_pose[side].astype(np.float32)
        out[f"{side}_hand_source"] = np.where(
            detected[:, k], "hand_estimator",
            np.where(plans[side]["fill"], "interpolated", np.where(body_valid, "body_fallback", "missing"))).tolist()
        score = np.where(hand[side]["present"] & hand[side]["finite"], hand[side]["score"], 0.0)
        out[f"{side}_hand_score"] = score.astype(np.float32)
        out[f"{side}_wrist_twist_rad"] = twist[:, k].numpy().astype(np.float32)
    observed = lower_body_observed(keypoints, n) & body_valid
    if unseen_legs == "rest":
        bp = out["body_pose"].reshape(n, 21, 3)
        bp[np.ix_(~observed, list(LEG_BODY_POSE_ROWS))] = 0.0
        out["body_pose"] = bp.reshape(out["body_pose"].shape)
    elif unseen_legs != "keep":
        raise ValueError(f"unknown align.unseen_legs {unseen_legs!r}; choose keep or rest")
    out["lower_body_observed"] = observed
    out["body_valid"] = body_valid
    out["body_score"] = body_score
    out.update(face_columns)
    out["signer_segment"] = segments
    return out
