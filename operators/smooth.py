"""smooth: temporal smoothing of every SMPL-X parameter (paper step 5), as an explicit list of passes over a shard.

`smoothing_passes` says the order:
1. `whittaker_pass`: every parameter smoothed on its own by the exact multi-order Whittaker-Henderson smoother
   (operators/fit/temporal.py: min sum_t w_t (x_t - y_t)^2 + sum_k l_k |D_k x|^2, banded Cholesky, O(T)), with
   derivative weights per channel group and data weights per frame; then the forearms re-solved in closed form
   (`operators.align.realign_forearms`) so that the smoothed wrists carry exactly the smoothed hand orientation and
   the wrist twist stays anatomical;
2. `arm_image_pass` (`smooth.image_pass`): the shoulders and elbows of all frames refitted to the 2D evidence the
   refinement used, with the temporal penalty on the joint positions (operators/fit/arm_pass.py), because the arm
   composed of separately smoothed rotations drifts off the image; with the depth operator's `hand_depth` table
   (an optional input) also the wrists' depths along their rays and the touching hands' contacts, as the
   refinement takes them (`arm_pass_depth`, operators/fit/depth_terms.py);
3. `finger_pass` (`smooth.finger_pass`): each hand's MCP and PIP rotations refitted to the hand landmarks at each
   video's measured noise, with the smoother's own motion prior (operators/fit/finger_pass.py), because a smoother
   with the same weight in every direction smooths away the handshapes the image pins down.

Derivative weights. The configured l_k are per frame at 30 fps (`temporal.REFERENCE_FPS`) and every difference is
taken at the frames' real times (`temporal.difference_stencils`), so each group's -3 dB frequency
(`temporal.cutoff_hz`) holds in Hz at any frame rate and across dropped frames; a container clock's rounding is not
taken for a change of rate. The body's (l1, l2, l3) are `smooth.weight_velocity/acceleration/jerk`; the other groups
take multiples of them: hands and the wrists' global rotations (hand_multiplier; under the arm pass with the 16
hand landmarks, the wrists take the pass's scale instead), jaw and eyes (jaw_multiplier, for mouthings at the
syllable rate of speech and blinks), expression (expression_multiplier, so a brief brow raise survives),
translation + weak camera (translation_multiplier) and shape (shape_multiplier). With `smooth.hand_noise_adaptive`
the finger weights are scaled per video and hand by (sigma / hand_reference_noise_deg)^2, at most 1, sigma the hand
estimator's measured finger noise (`fit.noise.finger_noise_deg`): the lambda is a noise-to-signal variance ratio, so
an estimator that jitters less is smoothed less. With `smooth.body_noise_adaptive` the body's and the translation's
weights are scaled per video the same way by (sigma / body_reference_noise_deg)^2, sigma the refined arms' measured
rotation noise (`fit.noise.arm_noise_deg`), so that a body estimator quieter than the synthetic one the weights were
chosen on keeps its fast true arm motion (and a hand-held camera's shake of the root) instead of flattening it.
Where each default comes from: docs/decisions.md (the body reference: docs/depth_and_contact.md).

Data weights per frame and group (`frame_weights`; a caller can hand its own to `smooth_tables(..., weights=...)`):
body-like groups the body score where the body estimator found the signer, else 0; hands the hand score for
hand-estimator frames, smooth.fallback_weight x the body weight for body-fallback hands, 0 for interpolated and
missing hands (the smoother fills them from the neighbours); the jaw, eyes and expression the face operator's score
where its fit counts, the body's weight where the body estimator gives the face, 0 for a neutral face.

Segments: the whole shard is one banded system; difference rows whose window crosses a video boundary or a cut are
left out, so no information leaks across it. A cut is a signer track change, a signer box jump (centre or height
change > `smooth.cut_threshold` x box height), a shape jump (|delta betas| > `smooth.betas_cut_threshold`), or a
run of frames without a body longer than `smooth.max_gap_s`. Frames of such a run, and runs at the start or end of
a segment, are passed through as they are; shorter runs inside a segment are filled from both sides.

Rotations are smoothed as 6D (first two rotation-matrix columns: no double cover, continuous) and mapped back to
SO(3) by Gram-Schmidt; hand poses on the full pose (stored + hands_mean).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import torch
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from tamaththul3d.kinematics.skeleton import HEAD

from tamaththul3d import schemas
from tamaththul3d.settings import opt

from .align import (
    AlignConfig,
    ForearmMethod,
    finite_rows,
    read_params,
    realign_forearms,
    rest_joints_of,
)
from .backends.hand_ik import hand_skeleton
from .base import GeometryOperator, OperatorContext
from .fit.arm_chain import arm_rest_bones, hand_offsets, wrist_glob_rotmats
from .fit.arm_pass import image_consistency_pass
from .depth import DepthConfig, surface_samples
from .fit.camera import DEFAULT_CAMERA, table_camera
from .fit.depth_terms import ANCHOR_OTHER_WRIST, read_depth_targets, wrist_targets
from .fit.evidence import hand_supervision, hand_targets, hand_targets_at_scale, landmark_targets
from .fit.finger_pass import finger_image_pass, hand_points
from .fit.indices import HAND21_FROM_MEDIAPIPE, HAND_JOINTS, SIDES
from .fit.noise import (
    arm_noise_deg,
    finger_noise_deg,
    hand_noise_scale,
    landmark_noise_hand_sizes,
    noise_lambda_scale,
)
from .fit.temporal import (BETAS_CUT_THRESHOLD, CUT_THRESHOLD, difference_stencils, sampling_times, segment_ids,
                           smooth_rotations, take_stencils, whittaker_smooth)
from .refine import RefineConfig, supervision
from .tables import check_same_keys


#: The refined arms' rotation noise (degrees per component and frame, `fit.noise.arm_noise_deg`) of the synthetic
#: body estimator the body weights were chosen on (benchmarks/integration.py's corpus, "good" body, its
#: `refined_arm_noise_deg`): its least video's, rounded down, so that every synthetic video is smoothed as configured.
BODY_REFERENCE_NOISE_DEG = 3.0


#: The [smooth] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class SmoothConfig:
    """Derivative weights are per frame at 30 fps; the differences are taken at each frame's real time
    (`difference_stencils`), so each group's -3 dB frequency (operators/smooth.py `cutoff_hz`, for a sure frame, data
    weight 1), given at 30 fps, holds in Hz at other frame rates (within 3 % from 24 to 60 fps)."""
    enabled: bool = opt(True, "run the temporal smoother")
    weight_velocity: float = opt(0.0, "lambda_1 (|D1 X|^2), body joints: pulls towards a constant (alone, 1.0 has its "
                                      "-3 dB at 3.1 Hz at 30 fps) and bends straight motion inside gaps; 0 by default",
                                 min=0)
    weight_acceleration: float = opt(2.0, "lambda_2 (|D2 X|^2), body joints: pulls towards straight lines", min=0)
    weight_jerk: float = opt(10.0, "lambda_3 (|D3 X|^2), body joints: pulls towards parabolas; with lambda_2 = 2 the "
                                   "body's -3 dB is 2.61 Hz at 30 fps", min=0)
    hand_multiplier: float = opt(2.0, "derivative weights of the finger joints and the wrists' global rotations = "
                                      "body weights x this (2: -3 dB 2.27 Hz at 30 fps)", min=0)
    jaw_multiplier: float = opt(0.1, "derivative weights of the jaw and eye rotations = body weights x this (0.1: -3 dB "
                                     "4.07 Hz at 30 fps, for mouthings at the syllable rate of speech, about 4-5 Hz, "
                                     "and blinks)", min=0)
    expression_multiplier: float = opt(0.2, "derivative weights of the expression coefficients = body weights x "
                                            "this (0.2: -3 dB 3.56 Hz at 30 fps; brow raises start in 100-300 ms "
                                            "and a 0.3 s raise keeps > 90% of its peak)", min=0)
    translation_multiplier: float = opt(1.0, "derivative weights of transl and the weak-perspective camera = body "
                                             "weights x this (1: -3 dB 2.61 Hz at 30 fps)", min=0)
    shape_multiplier: float = opt(100.0, "derivative weights of the betas = body weights x this (100: -3 dB 0.97 Hz "
                                         "at 30 fps; the shape is constant within a segment)", min=0)
    hand_noise_adaptive: bool = opt(True, "scale the finger joints' derivative weights per video and hand by (its "
                                          "measured finger noise / hand_reference_noise_deg)^2, at most 1 (never "
                                          "harder than configured): a hand estimator that jitters less is smoothed "
                                          "less, so its handshapes are kept (operators/smooth.py finger_noise_deg)")
    hand_reference_noise_deg: float = opt(7.0, "the finger noise (degrees per rotation-vector component, per frame) "
                                               "at which hand_multiplier's weights hold: the synthetic hand "
                                               "estimator's (benchmarks/integration.py), on which they were chosen",
                                          min=0.01)
    body_noise_adaptive: bool = opt(True, "scale the body's and the translation's derivative weights per video by "
                                          "(the refined arms' measured rotation noise / body_reference_noise_deg)"
                                          "^2, at most 1 (never harder than configured): a body estimator that "
                                          "jitters less is smoothed less, so fast true arm motion is kept "
                                          "(operators/fit/noise.py arm_noise_deg)")
    body_reference_noise_deg: float = opt(BODY_REFERENCE_NOISE_DEG, "the arms' rotation noise (degrees per "
                                                                    "rotation-vector component, per frame) at which "
                                                                    "the body weights hold: the synthetic body "
                                                                    "estimator's after refinement "
                                                                    "(benchmarks/integration.py), on which they "
                                                                    "were chosen", min=0.01)
    fallback_weight: float = opt(0.3, "data weight of a hand that came from the body fallback, x the body weight "
                                      "(interpolated and missing hands have 0)", min=0, max=1)
    max_gap_s: float = opt(1.0, "a run of frames without a body longer than this (s) cuts the segment and is left "
                                "as it is; a shorter one inside a segment is filled by the smoother from both sides "
                                "(1.0 s: 30 frames at 30 fps; a signer missing longer has most likely moved)",
                           min=0, max=60)
    cut_threshold: float = opt(CUT_THRESHOLD, "a cut is declared where the signer box jumps by more than this "
                                              "fraction of its height, or the shape changes abruptly (align's "
                                              "signer segments use the same cuts)", min=0)
    betas_cut_threshold: float = opt(BETAS_CUT_THRESHOLD, "a cut is declared where the 10 betas change by more than "
                                                          "this (L2) between consecutive frames", min=0)
    image_pass: bool = opt(True, "after smoothing, re-fit the shoulders and elbows of all frames to the 2D evidence "
                                 "the refinement used, with the smoother's temporal weights on the joint positions "
                                 "(operators/fit/arm_pass.py), so that smoothing does not undo the image fit")
    image_pass_iterations: int = opt(5, "Levenberg-Marquardt iterations of the image-consistency pass, at most "
                                         "(it stops when converged)", min=0, max=10000)
    image_pass_temporal_scale: float = opt(0.03, "the image-consistency pass's velocity/acceleration/jerk weights on "
                                                "the joint positions = the body weights x this (chosen on the "
                                                "synthetic ground truth; operators/fit/arm_pass.py)", min=0)
    finger_pass: bool = opt(True, "after smoothing (and the image pass), re-fit each hand's MCP and PIP rotations "
                                  "(10 of its 15 finger joints) of all frames to the hand estimator's 2D landmarks, at each video's measured "
                                  "landmark noise, with the smoother's motion prior (operators/fit/finger_pass.py), "
                                  "so that smoothing keeps the handshapes the image shows")
    finger_pass_iterations: int = opt(2, "Gauss-Newton iterations of the finger image pass (it starts at the smoothed "
                                         "fingers; 4 changed no figure of benchmarks/realvideo.py by more than 0.001 "
                                         "hand sizes)", min=0, max=100)
    finger_pass_temporal_scale: float = opt(1.0, "the finger pass's motion prior = the smoother's finger weights / "
                                                 "hand_reference_noise_deg^2 x this (1: the smoother's own prior on "
                                                 "finger motion)", min=0)


@dataclass(frozen=True)
class SmoothSettings:
    """What the smoother reads, built from the run's sections (`from_config`) and nowhere else: its defaults are
    the sections' own, so a setting has one default."""
    weight_velocity: float
    weight_acceleration: float
    weight_jerk: float
    hand_multiplier: float
    jaw_multiplier: float
    expression_multiplier: float
    translation_multiplier: float
    shape_multiplier: float
    fallback_weight: float
    hand_noise_adaptive: bool
    hand_reference_noise_deg: float
    body_noise_adaptive: bool
    body_reference_noise_deg: float
    max_gap_s: float
    cut_threshold: float
    betas_cut_threshold: float
    method: ForearmMethod
    forearm_twist_limit_deg: float
    # The image pass (operators/fit/arm_pass.py), the finger pass and the refinement targets they re-use.
    image_pass_iterations: int
    image_pass_temporal_scale: float
    finger_pass_iterations: int
    finger_pass_temporal_scale: float
    camera: str
    min_keypoint_confidence: float
    off_image_keypoints: bool
    hand_targets: bool
    #: `refine.joints = "arms"`: the hand targets are the hand estimator's 16 hand landmarks (operators/fit/arm_fit.py).
    full_hand_targets: bool
    weight_hand_2d: float
    min_hand_score: float
    depth_size_std: float
    depth_finger_radius_m: float
    depth_contact_z_score: float

    @classmethod
    def from_config(cls, s: SmoothConfig | None = None, align: AlignConfig | None = None,
                    refine: RefineConfig | None = None, camera: str | None = None,
                    depth: DepthConfig | None = None) -> SmoothSettings:
        """The [smooth] section, plus align's forearm method, twist limit and hand score threshold (the forearm
        re-solve), refine's 2D targets (the image pass re-uses them), the run's camera model ([body] camera) and
        the [depth] section's size std and finger radius (the depth and contact targets); each one's default when
        None."""
        s = s if s is not None else SmoothConfig()
        depth = depth if depth is not None else DepthConfig()
        align = align if align is not None else AlignConfig()
        camera = camera if camera is not None else DEFAULT_CAMERA
        r = refine if refine is not None else RefineConfig()
        return cls(weight_velocity=s.weight_velocity, weight_acceleration=s.weight_acceleration,
                   weight_jerk=s.weight_jerk, hand_multiplier=s.hand_multiplier, jaw_multiplier=s.jaw_multiplier,
                   expression_multiplier=s.expression_multiplier, translation_multiplier=s.translation_multiplier,
                   shape_multiplier=s.shape_multiplier, fallback_weight=s.fallback_weight, max_gap_s=s.max_gap_s,
                   hand_noise_adaptive=s.hand_noise_adaptive, hand_reference_noise_deg=s.hand_reference_noise_deg,
                   body_noise_adaptive=s.body_noise_adaptive, body_reference_noise_deg=s.body_reference_noise_deg,
                   cut_threshold=s.cut_threshold, betas_cut_threshold=s.betas_cut_threshold,
                   method=align.forearm, forearm_twist_limit_deg=align.forearm_twist_limit_deg,
                   image_pass_iterations=s.image_pass_iterations if s.image_pass else 0,
                   image_pass_temporal_scale=s.image_pass_temporal_scale, camera=camera,
                   finger_pass_iterations=s.finger_pass_iterations if s.finger_pass else 0,
                   finger_pass_temporal_scale=s.finger_pass_temporal_scale,
                   min_keypoint_confidence=r.min_keypoint_confidence, off_image_keypoints=r.off_image_keypoints,
                   hand_targets=r.joints in ("shoulders_elbows", "arms"),
                   full_hand_targets=r.joints == "arms",
                   weight_hand_2d=r.weight_hand_2d, min_hand_score=align.min_hand_score,
                   depth_size_std=depth.size_std, depth_finger_radius_m=depth.finger_radius_m,
                   depth_contact_z_score=depth.contact_z_score)

    @property
    def body_lambdas(self) -> np.ndarray:
        return np.array([self.weight_velocity, self.weight_acceleration, self.weight_jerk])

    def group_lambdas(self) -> dict[str, np.ndarray]:
        """(l1, l2, l3) per channel group (GROUPS)."""
        body = self.body_lambdas
        hand = body * self.hand_multiplier
        wrist = hand
        if self.full_hand_targets and self.image_pass_iterations > 0:
            # The image pass turns the wrists onto the 16 hand landmarks with its own temporal terms (the body's
            # weights x image_pass_temporal_scale): the wrists' smoothing is the pass's, at its scale.
            wrist = hand * self.image_pass_temporal_scale
        return {"body": body, "jaw": body * self.jaw_multiplier, "left_hand": hand, "right_hand": hand,
                "left_wrist": wrist, "right_wrist": wrist, "translation": body * self.translation_multiplier,
                "betas": body * self.shape_multiplier, "expression": body * self.expression_multiplier}


#: The least data weight of a frame whose body the estimator found (its score may be 0): still evidence.
MIN_BODY_WEIGHT = 0.01

#: Channel groups: each has its own derivative weights (SmoothSettings.group_lambdas) and data weights per frame
#: (frame_weights). "translation" is transl + the weak-perspective camera.
GROUPS = ("body", "jaw", "left_hand", "right_hand", "left_wrist", "right_wrist", "translation", "betas",
          "expression")


# ---------------------------------------------------------------------------------------------------------------
# The banded solver
# ---------------------------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------------------------
# Segments and weights
# ---------------------------------------------------------------------------------------------------------------

def frame_weights(table: pa.Table, settings: SmoothSettings) -> dict[str, np.ndarray]:
    """Per-frame data weights (T,) >= 0 of every channel group (GROUPS); 0 where a frame has no evidence.

    Body-like groups (body, jaw, translation, betas, expression): body_score in [MIN_BODY_WEIGHT, 1] where
    body_valid, else 0.
    Hands and wrists per side: the hand score where the hand came from the hand estimator, fallback_weight x the
    body weight for a body-fallback hand, 0 for interpolated and missing hands.
    """
    valid = table.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    score = np.nan_to_num(table.column("body_score").to_numpy(zero_copy_only=False).astype(np.float64))
    # A body the estimator found is evidence even at a score of 0: it counts at least MIN_BODY_WEIGHT.
    body = np.where(valid, np.clip(score, MIN_BODY_WEIGHT, 1.0), 0.0)
    out = {g: body for g in ("body", "jaw", "translation", "betas", "expression")}
    for side in SIDES:
        source = table.column(f"{side}_hand_source").to_numpy(zero_copy_only=False)
        hs = np.nan_to_num(table.column(f"{side}_hand_score").to_numpy(zero_copy_only=False).astype(np.float64))
        hand = np.where(source == "hand_estimator", np.clip(hs, 0.0, 1.0),
                        np.where(source == "body_fallback", settings.fallback_weight * body, 0.0))
        out[f"{side}_hand"] = out[f"{side}_wrist"] = hand
    # The face: a fitted face weighs by its score; the body estimator's face by the body's weight; a neutral
    # (missing / poor / disabled) face not at all, so the smoother bridges it from its neighbours.
    face_source = table.column("face_source").to_numpy(zero_copy_only=False)
    face_score = np.nan_to_num(table.column("face_score").to_numpy(zero_copy_only=False).astype(np.float64))
    face = np.where(face_source == "face_operator", np.clip(face_score, 0.0, 1.0),
                    np.where(face_source == "body_estimator", body, 0.0))
    out["jaw"] = out["expression"] = face
    return out


def evidence_segments(segment_ids_: np.ndarray, evidence: np.ndarray, timestamps_s: np.ndarray,
                      max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Split segments at long runs without evidence; mark the frames to pass through unsmoothed.

    segment_ids_: (T,) int shard-wide segment ids (contiguous runs); evidence: (T,) bool (the body estimator found
    the signer); timestamps_s: (T,) s. A run of frames without evidence is `passed` (left as it is, its own
    segment) when it is longer than max_gap_s (from the frame after the last evidence to the next evidence) or
    has no evidence on one side inside its segment; other runs stay inside their segment, to be filled.
    Returns (new shard-wide segment ids (T,), passed (T,) bool).
    """
    n = len(evidence)
    if n == 0:
        return segment_ids_.copy(), np.zeros(0, bool)
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(evidence, idx, -1))
    nxt = np.minimum.accumulate(np.where(evidence, idx, n)[::-1])[::-1]
    p, q = np.clip(prev, 0, n - 1), np.clip(nxt, 0, n - 1)
    has_prev = (prev >= 0) & (segment_ids_[p] == segment_ids_)
    has_next = (nxt < n) & (segment_ids_[q] == segment_ids_)
    t = np.asarray(timestamps_s, np.float64)
    gap_s = t[q] - t[np.clip(p + 1, 0, n - 1)]
    passed = ~evidence & ~(has_prev & has_next & (gap_s <= max_gap_s + 1e-6))
    change = np.r_[True, (segment_ids_[1:] != segment_ids_[:-1]) | (passed[1:] != passed[:-1])]
    return (np.cumsum(change) - 1).astype(np.int64), passed


# ---------------------------------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Shard:
    """A shard as the smoothing passes see it: the inputs, the segments, data weights, lambdas and times every pass
    shares, and the values being smoothed, which each pass reads and replaces in turn.

    params: the refined table's SMPL-X parameters (`read_params`, float64); vids (N,); shard_seg (N,) one id per
    (video, segment) over the shard; passed (N,) bool, frames passed through as they are; weights {group: (N,)} and
    lambdas {group: (3,)} (GROUPS); times (N,) s (`sampling_times`) and stencils their differences
    (`difference_stencils`); means {side: (15, 3)} the model's hands_mean; columns: the output table being built.
    After the Whittaker pass: global_orient (N, 3), body_pose (N, 21, 3), twist (N, 2) radians; wrist_targets
    (N, 2, 3, 3) the wrists' smoothed global rotations; rest (N, 55, 3) m of the smoothed betas; forearm_axes,
    use_wrist (N, 2): the forearm re-solve's axes and where it applies; transl_cam (N, 6) transl + weak camera;
    noise_scale {side: (N,)} the finger lambdas' factors (`hand_noise_scale`)."""
    refined: pa.Table
    keypoints: pa.Table | None
    hands: pa.Table | None
    body_model: Any
    settings: SmoothSettings
    params: dict[str, np.ndarray]
    vids: np.ndarray
    shard_seg: np.ndarray
    passed: np.ndarray
    weights: dict[str, np.ndarray]
    lambdas: dict[str, np.ndarray]
    times: np.ndarray
    stencils: dict[int, np.ndarray]
    means: dict[str, np.ndarray]
    columns: dict[str, Any]
    global_orient: torch.Tensor | None = None
    body_pose: torch.Tensor | None = None
    twist: torch.Tensor | None = None
    wrist_targets: torch.Tensor | None = None
    rest: torch.Tensor | None = None
    forearm_axes: torch.Tensor | None = None
    use_wrist: torch.Tensor | None = None
    transl_cam: np.ndarray | None = None
    noise_scale: dict[str, np.ndarray] | None = None
    hand_depth: pa.Table | None = None

    @property
    def num_frames(self) -> int:
        return self.refined.num_rows

    def realign(self, wrist_targets: torch.Tensor) -> None:
        """The forearms re-solved (`realign_forearms`) so that the wrists carry wrist_targets (N, 2, 3, 3)."""
        s = self.settings
        self.body_pose, self.twist = realign_forearms(self.global_orient, self.body_pose, wrist_targets,
                                                      self.forearm_axes, self.use_wrist, s.method,
                                                      math.radians(s.forearm_twist_limit_deg))


def smoothing_passes(settings: SmoothSettings, keypoints: pa.Table | None,
                     hands: pa.Table | None) -> list[Callable[[Shard], None]]:
    """The smoother's passes, in order: the Whittaker smoother of every parameter; then, where enabled and their
    evidence is given, the arm image pass (the shoulders and elbows refitted to the 2D evidence over time) and the
    finger pass (the MCP and PIP joints refitted to the hand landmarks)."""
    passes: list[Callable[[Shard], None]] = [whittaker_pass]
    if settings.image_pass_iterations > 0 and keypoints is not None:
        passes.append(arm_image_pass)
    if settings.finger_pass_iterations > 0 and hands is not None:
        passes.append(finger_pass)
    return passes


def smooth_tables(refined: pa.Table, detections: pa.Table, body_model: Any, settings: SmoothSettings,
                  keypoints: pa.Table | None = None, hands: pa.Table | None = None,
                  weights: dict[str, np.ndarray] | None = None,
                  hand_depth: pa.Table | None = None) -> dict[str, Any]:
    """The columns of the `smoothed` table (the operator's work, callable without an operator): the shard's
    segments and weights (`prepare_shard`), then each of `smoothing_passes` in turn.

    weights: optional per-frame data weights {group: (T,) >= 0} that replace `frame_weights`' for the groups given
    (GROUPS), e.g. weights that follow the image evidence; 0 marks a frame without evidence for that group. The
    "body" group's zeros also decide the gaps (filled, or cut and passed through when longer than max_gap_s).
    keypoints, hands: the 2D evidence of the image passes (`smoothing_passes`; hands: arm targets only with
    `settings.hand_targets`). hand_depth: the depth operator's table, whose wrist depths the arm image pass takes
    as targets along their rays under the perspective camera (operators/fit/depth_terms.py).
    """
    shard = prepare_shard(refined, detections, body_model, settings, keypoints, hands, weights)
    shard.hand_depth = hand_depth
    for smoothing_pass in smoothing_passes(settings, keypoints, hands):
        smoothing_pass(shard)
    return shard_columns(shard)


def prepare_shard(refined: pa.Table, detections: pa.Table, body_model: Any, settings: SmoothSettings,
                  keypoints: pa.Table | None, hands: pa.Table | None,
                  weights: dict[str, np.ndarray] | None) -> Shard:
    """The `Shard` of smooth_tables' arguments: segments (cuts, then long gaps), data weights, lambdas, times."""
    params = read_params(refined)
    if not finite_rows(*params.values()).all():
        raise ValueError("the refined table holds non-finite SMPL-X parameters; re-run align and refine")
    n = refined.num_rows
    vids = refined.column("video_id").to_numpy(zero_copy_only=False)
    valid = refined.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    seg = segment_ids(vids, schemas.column_to_numpy(detections, "person_box", np.float64),
                      detections.column("track_id").to_numpy(zero_copy_only=False).astype(np.int64),
                      params["betas"], valid, settings.cut_threshold, settings.betas_cut_threshold)
    # One id per (video, segment) over the shard, so that one banded system covers everything.
    shard_seg = np.cumsum(np.r_[True, (vids[1:] != vids[:-1]) | (seg[1:] != seg[:-1])]) - 1
    w = frame_weights(refined, settings)
    for group, values in (weights or {}).items():
        if group not in GROUPS or np.shape(values) != (n,):
            raise ValueError(f"weights[{group!r}]: expected one of {GROUPS} with shape ({n},), got "
                             f"{np.shape(values)}")
        w[group] = np.asarray(values, np.float64)
    timestamps = refined.column("timestamp_s").to_numpy()
    shard_seg, passed = evidence_segments(shard_seg, w["body"] > 0, timestamps, settings.max_gap_s)
    # The differences over each frame's real time: the same smoother in Hz whatever the video's frame rate, and
    # across dropped frames and variable frame rates (`difference_stencils`).
    times = sampling_times(vids, timestamps)
    means = {"left": np.asarray(body_model.hands_mean_left, np.float64).reshape(15, 3),
             "right": np.asarray(body_model.hands_mean_right, np.float64).reshape(15, 3)}
    return Shard(refined, keypoints, hands, body_model, settings, params, vids, shard_seg, passed, w,
                 settings.group_lambdas(), times, difference_stencils(times), means,
                 {name: refined.column(name) for name in refined.schema.names})


def whittaker_pass(shard: Shard) -> None:
    """Every parameter smoothed on its own (`whittaker_smooth`, rotations in 6D), then the forearms re-solved so
    that the wrists carry the smoothed wrist orientations."""
    settings, params, w, lam, st, seg = (shard.settings, shard.params, shard.weights, shard.lambdas, shard.stencils,
                                         shard.shard_seg)
    out, n = shard.columns, shard.num_frames
    # Body rotations: pelvis and 21 body joints. The face's rotations (jaw and both eyes) with the jaw's weights.
    body_scale = None
    if settings.body_noise_adaptive:
        body_scale = noise_lambda_scale(*arm_noise_deg(params["body_pose"], w["body"] > 0, shard.vids, shard.times),
                                        settings.body_reference_noise_deg)
    body_rotvecs = np.concatenate((params["global_orient"][:, None], params["body_pose"]), axis=1)
    body_sm = rotmat_to_rotvec(smooth_rotations(rotvec_to_rotmat(torch.from_numpy(body_rotvecs)), w["body"],
                                                seg, lam["body"], body_scale, st))
    shard.global_orient, shard.body_pose = body_sm[:, 0], body_sm[:, 1:22]
    face_rotvecs = np.stack([params["jaw_pose"]] + [schemas.column_to_numpy(shard.refined, c, np.float64)
                                                    for c in ("leye_pose", "reye_pose")], axis=1)
    face_sm = rotmat_to_rotvec(smooth_rotations(rotvec_to_rotmat(torch.from_numpy(face_rotvecs)), w["jaw"],
                                                seg, lam["jaw"], stencils=st))
    out["jaw_pose"] = face_sm[:, 0].numpy().astype(np.float32)
    out["leye_pose"] = face_sm[:, 1].numpy().astype(np.float32)
    out["reye_pose"] = face_sm[:, 2].numpy().astype(np.float32)
    shard.noise_scale = {}
    for side in SIDES:
        full = torch.from_numpy(params[f"{side}_hand_pose"] + shard.means[side])
        scale = None
        if settings.hand_noise_adaptive:
            detected = shard.refined.column(f"{side}_hand_source").to_numpy(zero_copy_only=False) == "hand_estimator"
            scale = hand_noise_scale(*finger_noise_deg(params[f"{side}_hand_pose"], detected, shard.vids,
                                                       shard.times), settings.hand_reference_noise_deg)
        shard.noise_scale[side] = np.ones(n) if scale is None else scale
        sm = rotmat_to_rotvec(smooth_rotations(rotvec_to_rotmat(full), w[f"{side}_hand"], seg,
                                               lam[f"{side}_hand"], shard.noise_scale[side], st))
        out[f"{side}_hand_pose"] = (sm.numpy() - shard.means[side]).astype(np.float32)
    # Wrist orientations: smoothed with the hands' weights, then the forearms re-solved to carry them.
    wrist_glob = wrist_glob_rotmats(torch.from_numpy(params["global_orient"]), torch.from_numpy(params["body_pose"]))
    shard.wrist_targets = torch.stack([smooth_rotations(wrist_glob[:, k:k + 1], w[f"{side}_wrist"], seg,
                                                        lam[f"{side}_wrist"], stencils=st)[:, 0]
                                       for k, side in enumerate(SIDES)], dim=1)
    betas = whittaker_smooth(params["betas"], w["betas"], seg, lam["betas"], stencils=st)
    out["betas"] = betas.astype(np.float32)
    shard.rest = torch.from_numpy(rest_joints_of(shard.body_model, betas))
    shard.forearm_axes = arm_rest_bones(shard.rest)["forearm_axes"]
    # Every frame of a smoothed segment (evidence, or a short gap filled from both sides) carries its wrists.
    shard.use_wrist = torch.from_numpy(np.repeat(~shard.passed[:, None], 2, axis=1))
    shard.realign(shard.wrist_targets)
    transl_cam = np.concatenate((params["transl"],
                                 schemas.column_to_numpy(shard.refined, "camera_weak_perspective", np.float64)), axis=1)
    shard.transl_cam = whittaker_smooth(transl_cam, w["translation"], seg, lam["translation"], body_scale,
                                        stencils=st)
    out["expression"] = whittaker_smooth(params["expression"], w["expression"], seg,
                                         lam["expression"], stencils=st).astype(np.float32)


def arm_image_pass(shard: Shard) -> None:
    """The shoulders and elbows of all frames refitted to the 2D evidence the refinement used, with the smoother's
    temporal weights on the joint positions (operators/fit/arm_pass.py), and the wrists turned onto the hand
    landmarks with `full_hand_targets`; then the forearms re-solved for the wrists."""
    settings, refined, hands, n = shard.settings, shard.refined, shard.hands, shard.num_frames
    offsets = None
    if settings.full_hand_targets:
        rotmats = shard.body_model.full_pose_rotmats(
            shard.global_orient, shard.body_pose.reshape(n, 63), None,
            torch.from_numpy(shard.columns["left_hand_pose"].astype(np.float64).reshape(n, 45)),
            torch.from_numpy(shard.columns["right_hand_pose"].astype(np.float64).reshape(n, 45)))
        offsets = hand_offsets(shard.body_model.joints_forward(rotmats, shard.rest)[1].numpy())
    valid = refined.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    cam = shard.transl_cam[:, 3:]
    kp, conf = supervision(shard.keypoints, valid, cam, settings.min_keypoint_confidence,
                           settings.off_image_keypoints)
    if settings.full_hand_targets:
        hand_t, hand_w = hand_targets(hands, refined, settings.min_hand_score, cam)
    else:
        hand_t, hand_w = hand_supervision(hands if settings.hand_targets else None, refined, cam,
                                          settings.min_hand_score)
    rays, contact, penetration = None, None, None
    if shard.hand_depth is not None and settings.camera == "perspective":
        rays, contact, penetration = arm_pass_depth(shard)
    shard.body_pose, wrist_targets = image_consistency_pass(
        shard.global_orient, shard.body_pose, shard.rest, torch.from_numpy(shard.transl_cam[:, :3]),
        torch.from_numpy(cam), kp, conf, hand_t, hand_w, shard.wrist_targets, shard.shard_seg, shard.lambdas["body"],
        settings.weight_hand_2d, settings.image_pass_iterations, settings.image_pass_temporal_scale,
        *(torch.from_numpy(a) for a in table_camera(refined)[1:]), settings.camera, offsets,
        fit_wrists=settings.full_hand_targets, stencils=shard.stencils, depth_rays=rays, contact=contact,
        penetration=penetration)
    shard.realign(wrist_targets)


def arm_pass_depth(shard: Shard) -> tuple[tuple[torch.Tensor, torch.Tensor], dict[str, torch.Tensor] | None,
                                          dict[str, torch.Tensor] | None]:
    """The arm image pass's 3D rows from the shard's hand_depth table (operators/fit/depth_terms.py): the wrists'
    ray targets (target, row) (N, 2, 3) (`wrist_targets`: relative to the avatar's head as the Whittaker pass
    left it, at the refined table's focal length where a frame has no head estimate), the touching hands'
    contact samples of that avatar (`ArmPassProblem.contact`, or None where no hand touches anything) and its
    non-penetration samples (`ArmPassProblem.penetration`, or None where no hand is near a part)."""
    n, refined, settings = shard.num_frames, shard.refined, shard.settings
    _, focal, principal = table_camera(refined)
    transl = shard.transl_cam[:, :3]
    params = {"global_orient": shard.global_orient.numpy(), "body_pose": shard.body_pose.numpy().reshape(n, 63),
              "transl": transl, **{name: np.asarray(shard.columns[name], np.float64).reshape(n, -1) for name in (
                  "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose", "right_hand_pose", "betas", "expression")}}
    rotmats = shard.body_model.full_pose_rotmats(*(torch.from_numpy(params[k]) for k in (
        "global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose", "leye_pose", "reye_pose")))
    joints = shard.body_model.joints_forward(rotmats, shard.rest)[1] + torch.from_numpy(transl)[:, None]
    head_z = joints[:, HEAD, 2]
    d = read_depth_targets(shard.hand_depth, np.zeros((n, 3)), settings.depth_size_std)
    t = torch.from_numpy
    target, row = wrist_targets(t(d.hand_position_m), t(d.hand_ray_std_m), t(d.head_position_m)[:, None],
                                   t(d.head_ray_std_m)[:, None], head_z[:, None], t(d.focal_px)[:, None],
                                   t(focal[:, :1]), settings.depth_size_std)
    surfaces, samples = surface_samples(shard.body_model, params, joints.numpy(), shard.hand_depth, focal, principal,
                                        settings.depth_finger_radius_m, settings.depth_contact_z_score)
    penetration = None
    if samples is not None:
        # Head and torso samples are offsets from the root, which the pass keeps: camera-frame points.
        on_other = t(samples.other)
        penetration = {"hand": t(samples.hand_points), "other": on_other, "normals": t(samples.surface_normals),
                       "surface": torch.where(on_other[..., None], t(samples.surface_points),
                                              t(samples.surface_points) + t(transl)[:, None, None]),
                       "std": torch.tensor(samples.std_m, dtype=torch.float64)}
    if surfaces is None:
        return (target, row), None, penetration
    other = t(surfaces.anchor == ANCHOR_OTHER_WRIST)
    points = t(surfaces.surface_points)
    points = torch.where(other[..., None, None], points, points + t(transl)[:, None, None])
    # Given the touch (the table's decision: a finite gap std), the gap is 0 up to the finger's radius.
    touch = np.isfinite(surfaces.gap_std_m)
    inv = t(np.where(touch, 1.0 / surfaces.radius_m, 0.0))
    core = t(np.where(touch, focal[:, :1] / d.focal_px[:, None] * np.nan_to_num(surfaces.tolerance_m, nan=1.0)
                      / surfaces.radius_m, 1.0))
    contact = {"hand": t(surfaces.hand_points), "surface": points, "other": other, "inv_std": inv, "core": core,
               "radius": torch.tensor(surfaces.radius_m, dtype=torch.float64)}
    return (target, row), contact, penetration


def finger_pass(shard: Shard) -> None:
    """Each hand's MCP and PIP rotations of all frames refitted to the hand estimator's 2D landmarks, at each
    video's measured landmark noise, with the smoother's motion prior (operators/fit/finger_pass.py), on the final
    arms and wrists; only the segments that hold landmarks of that hand."""
    settings, refined, n = shard.settings, shard.refined, shard.num_frames
    cam = shard.transl_cam[:, 3:]
    targets, weights = landmark_targets(shard.hands, refined, settings.min_hand_score, HAND21_FROM_MEDIAPIPE, cam)
    stored = {side: torch.from_numpy(shard.columns[f"{side}_hand_pose"].astype(np.float64).reshape(n, 45))
              for side in SIDES}
    rotmats = shard.body_model.full_pose_rotmats(shard.global_orient, shard.body_pose.reshape(n, 63), None,
                                                 stored["left"], stored["right"])
    glob, joints = shard.body_model.joints_forward(rotmats, shard.rest)
    _, focal, principal = (torch.from_numpy(a) for a in table_camera(refined))
    cam_t = torch.from_numpy(cam)
    transl = torch.from_numpy(shard.transl_cam[:, :3])
    for k, side in enumerate(SIDES):
        w = weights[:, k]                                                               # (N, 21) per landmark
        seen = w.max(-1) > 0
        # Only the segments that hold landmarks of this hand: elsewhere the pass would return its start.
        rows = np.flatnonzero(np.isin(shard.shard_seg, shard.shard_seg[seen]))
        if not rows.size:
            continue
        tree = list(HAND_JOINTS[side])
        rest21 = hand_rest_points(shard.body_model, side, shard.rest[rows][:, tree])
        wrist_glob = glob[rows, tree[0]]
        wrist_pos = joints[rows, tree[0]] + transl[rows]
        full = torch.from_numpy(shard.columns[f"{side}_hand_pose"][rows].astype(np.float64).reshape(-1, 15, 3)
                                + shard.means[side])
        lm = torch.from_numpy(targets[rows, k])
        if settings.camera != "perspective":
            # Weak perspective draws the hand at the torso's scale: the targets scaled about their wrist to the
            # avatar hand's 2D size, as the arm pass does (evidence.hand_targets_at_scale).
            _, pts = hand_points(full, wrist_glob, wrist_pos, rest21)
            lm = hand_targets_at_scale(lm[:, None], (pts - wrist_pos[:, None])[:, None], cam_t[rows, 0])[:, 0]
        noise = landmark_noise_hand_sizes(targets[rows, k], seen[rows], shard.vids[rows], shard.times[rows])
        reference = math.radians(settings.hand_reference_noise_deg)
        mu = shard.lambdas[f"{side}_hand"] / reference ** 2 * settings.finger_pass_temporal_scale
        estimate = torch.from_numpy(shard.params[f"{side}_hand_pose"][rows].reshape(-1, 15, 3) + shard.means[side])
        theta = finger_image_pass(full, estimate, shard.weights[f"{side}_hand"][rows],
                                  reference * np.sqrt(shard.noise_scale[side][rows]), wrist_glob, wrist_pos, rest21,
                                  lm.numpy(), w[rows], noise, shard.shard_seg[rows], mu, cam_t[rows], focal[rows],
                                  principal[rows], settings.camera, settings.finger_pass_iterations,
                                  take_stencils(shard.stencils, rows))
        pose = shard.columns[f"{side}_hand_pose"].astype(np.float32).copy()
        pose[rows] = (theta.numpy() - shard.means[side]).reshape(pose[rows].shape).astype(np.float32)
        shard.columns[f"{side}_hand_pose"] = pose


def hand_rest_points(body_model: Any, side: str, rest16: torch.Tensor) -> torch.Tensor:
    """(T, 21, 3) m: a hand's 16 rest joints rest16 (T, 16, 3) (MANO order) and its five fingertips, on each distal
    bone's line at the template's tip-to-bone ratio (hand_ik.hand_skeleton)."""
    template = hand_skeleton(body_model, side).rest_joints.numpy()
    ratio = torch.from_numpy(np.linalg.norm(template[16:] - template[[3, 6, 9, 12, 15]], axis=-1)
                             / np.linalg.norm(template[[3, 6, 9, 12, 15]] - template[[2, 5, 8, 11, 14]], axis=-1))
    distal, middle = rest16[:, [3, 6, 9, 12, 15]], rest16[:, [2, 5, 8, 11, 14]]
    return torch.cat([rest16, distal + ratio[None, :, None] * (distal - middle)], dim=1)


def shard_columns(shard: Shard) -> dict[str, Any]:
    """The `smoothed` table's columns after the passes."""
    out, vids = shard.columns, shard.vids
    out["global_orient"] = shard.global_orient.numpy().astype(np.float32)
    out["body_pose"] = shard.body_pose.numpy().astype(np.float32)
    out["transl"] = shard.transl_cam[:, :3].astype(np.float32)
    out["camera_weak_perspective"] = shard.transl_cam[:, 3:].astype(np.float32)
    for k, side in enumerate(SIDES):
        out[f"{side}_wrist_twist_rad"] = shard.twist[:, k].numpy().astype(np.float32)
    # Segment ids within each video: 0 at its first frame, +1 at every cut (detected, or a long gap).
    first_of_video = np.maximum.accumulate(np.where(np.r_[True, vids[1:] != vids[:-1]], shard.shard_seg, 0))
    out["segment_id"] = (shard.shard_seg - first_of_video).astype(np.int32)
    out["smoothing_weight"] = shard.weights["body"].astype(np.float32)
    return out


class SmoothOperator(GeometryOperator):
    """Refined + detections -> smoothed (see the module docstring).

    `align`, `refine`: the run's [align] section (forearm method, twist limit, hand score threshold of the forearm
    re-solve) and [refine] section (the 2D targets the image pass re-uses), their defaults when None; the camera
    model is the context's ([body] camera)."""

    name = "smooth"
    inputs = ("refined", "detections")
    #: The 2D evidence of the final image-consistency pass (smooth.image_pass).
    optional_inputs = ("keypoints", "hands", "hand_depth")
    output = "smoothed"
    config_section = "smooth"

    def __init__(self, config: SmoothConfig, context: OperatorContext | None = None, *,
                 align: AlignConfig | None = None, refine: RefineConfig | None = None,
                 depth: DepthConfig | None = None):
        super().__init__(config, context)
        self.settings = SmoothSettings.from_config(config, align, refine, self.context.camera, depth)
        self.enabled = bool(config.enabled)

    @classmethod
    def from_run_config(cls, run_config: Any) -> SmoothOperator:
        return cls(run_config.smooth, OperatorContext.of(run_config), align=run_config.align,
                   refine=run_config.refine, depth=run_config.depth)

    def identity(self) -> dict[str, Any]:
        return {"operator": self.name, "enabled": self.enabled, **self.settings.__dict__}

    def compute(self, inputs: dict[str, pa.Table]) -> dict[str, Any]:
        settings = self.settings
        if not self.enabled:
            settings = SmoothSettings(**{**settings.__dict__, "weight_velocity": 0.0, "weight_acceleration": 0.0,
                                         "weight_jerk": 0.0, "image_pass_iterations": 0,
                                         "finger_pass_iterations": 0})
        refined, detections = inputs["refined"], inputs["detections"]
        keypoints, hands, hand_depth = inputs.get("keypoints"), inputs.get("hands"), inputs.get("hand_depth")
        for name, table in (("keypoints", keypoints), ("hands", hands), ("hand_depth", hand_depth)):
            if table is not None:
                check_same_keys(refined, table, "refined", name)
        return smooth_tables(refined, detections, self._heavy_body_model, settings, keypoints, hands,
                             hand_depth=hand_depth)
