"""The image-agreement floors on the shared REAL clips (../shared/data/videos): the final avatar against the run's
own 2D detections, with the embedded default, through the shard worker's own code path (as benchmarks/realvideo.py).

- hand joints vs the hand estimator's 2D landmarks <= 0.15 hand sizes (mean) on every clip and side;
- every arm joint <= 2.5 % of the signer box height on every clip: shoulders and elbows against the pose keypoints
  inside the frame, the wrist against the hand estimator's wrist landmark where it found that hand and against the
  pose wrist only where not (`arm_share`; `arm_pose_share`, every joint against the pose keypoints, is printed);
- smoothing keeps each joint group within what the detections' noise explains (`image_agreement.smoothing_bound`:
  smooth <= max(refine + 1.25 sigma, 1.1 refine + 1 px)) on every clip, side and group.
Where a floor is not met the test is a strict xfail, so it reports as an XPASS-failure the day it starts to hold and
must then be promoted to a plain test. What already holds is asserted plainly, with refinement and the smoother's
image-consistency pass not making the image agreement worse, and the wrists keeping the hand estimator's rotation.
"""
from __future__ import annotations

import numpy as np
import pytest
from shared_data import SHARED_CLIPS as CLIPS, realvideo_marks

FLOOR_HAND_SIZES = 0.15
FLOOR_ARM_SHARE = 0.025

pytestmark = realvideo_marks(CLIPS)


@pytest.fixture(scope="module")
def figures(default_runs_on_shared_clips, body_model):
    from tamaththul3d.operators import image_agreement as ia
    from tamaththul3d.workflow.config import Config

    camera = Config().body.camera
    out = {}
    for clip in CLIPS:
        tables = default_runs_on_shared_clips[clip]
        kp, hands, det = ia.stage_inputs(tables)
        out[clip] = {stage: ia.image_agreement(tables[table], kp, hands, det, body_model, camera=camera)
                     for stage, table in (("align", "aligned"), ("refine", "refined"), ("smooth", "smoothed"))}
        out[clip]["tables"] = tables
    return out

def _mean(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def _print(clip, agreement):
    for stage in ("align", "refine", "smooth"):
        a = agreement[stage]
        arm = [f"{_mean(a.arm_pose_share[:, k, j]) * 100:.2f}" for k in range(2) for j in range(3)]
        print(f"\n{clip} {stage}: arm % box (L sh/el/wr, R sh/el/wr) {arm}; hand sizes L/R "
              f"{_mean(a.hand_sizes[:, 0]):.3f}/{_mean(a.hand_sizes[:, 1]):.3f}")


@pytest.mark.parametrize("clip", CLIPS)
def test_refinement_and_image_pass_do_not_worsen_the_image_agreement(figures, clip):
    agreement = figures[clip]
    _print(clip, agreement)
    for k in range(2):
        # Per side, the mean over shoulder, elbow and wrist (what the refinement minimises; the paper's
        # shoulder-only refinement may move one joint away to bring another closer).
        align, refine, smooth = (_mean(agreement[s].arm_pose_px[:, k]) for s in ("align", "refine", "smooth"))
        if np.isfinite(align):
            # 2D-supervised on these keypoints: the refined arm is not worse than the aligned one (5 % slack: L1
            # versus the mean), and the smoother with its image pass keeps the refined fit within 25 % (its
            # temporal terms trade some of it for smoothness).
            assert refine <= 1.05 * align + 0.5, (clip, k, align, refine)
            assert smooth <= 1.25 * refine + 0.5, (clip, k, refine, smooth)


@pytest.mark.parametrize("clip", CLIPS)
def test_wrists_keep_the_hand_estimators_rotation(figures, clip, body_model):
    """Refinement keeps each estimated hand's wrist rotation exactly, except where the forearm twist limit
    (align.forearm_twist_limit_deg) cuts the twist the new shoulder would need: there the elbow twist
    sits at the limit and the wrist stays within a few degrees."""
    import math

    import torch

    from tamaththul3d import schemas
    from tamaththul3d.kinematics.rotations import geodesic_distance, twist_angle
    from tamaththul3d.operators import align as al
    from tamaththul3d.workflow.config import Config

    tables = figures[clip]["tables"]
    refined = tables["refined"]
    go = torch.from_numpy(schemas.column_to_numpy(refined, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(refined, "body_pose", np.float64)).reshape(-1, 21, 3)
    glob = al.wrist_glob_rotmats(go, bp)
    aligned = tables["aligned"]
    target = al.wrist_glob_rotmats(torch.from_numpy(schemas.column_to_numpy(aligned, "global_orient", np.float64)),
                                   torch.from_numpy(schemas.column_to_numpy(aligned, "body_pose", np.float64)))
    rest = torch.from_numpy(al.rest_joints_of(body_model, schemas.column_to_numpy(refined, "betas", np.float64)))
    axes = al.arm_rest_bones(rest)["forearm_axes"]
    elbow_twist = twist_angle(al.local_arm_rotmats(go, bp)[:, list(al.ARM_SLOTS["elbow"])], axes)   # (N, 2)
    limit = math.radians(Config().align.forearm_twist_limit_deg)
    for k, side in enumerate(("left", "right")):
        used = np.asarray(refined.column(f"{side}_hand_source").to_pylist()) == "hand_estimator"
        limited = (elbow_twist[:, k].abs() >= limit - 1e-3).numpy()
        err = geodesic_distance(glob[:, k], target[:, k]).numpy()
        if (used & ~limited).any():
            assert float(err[used & ~limited].max()) < 1e-5, side
        if (used & limited).any():
            print(f"\n{clip} {side}: {int((used & limited).sum())}/{int(used.sum())} estimated-hand frames at the "
                  f"twist limit, wrist off by at most {math.degrees(float(err[used & limited].max())):.2f} deg")
            assert (used & limited).mean() <= 0.1 and float(err[used & limited].max()) < math.radians(10.0)
        twist = np.abs(tables["smoothed"].column(f"{side}_wrist_twist_rad").to_numpy())
        assert (twist <= np.deg2rad(45.0)).all(), side


@pytest.mark.parametrize("clip", CLIPS)
def test_floor_hand_joints_within_0_15_hand_sizes(figures, clip):
    a = figures[clip]["smooth"]
    for k in range(2):
        value = _mean(a.hand_sizes[:, k])
        assert not np.isfinite(value) or value <= FLOOR_HAND_SIZES, (clip, k, value)


def test_floor_every_arm_joint_within_2_5_percent_of_the_box(figures):
    worst = {}
    for clip in CLIPS:
        a = figures[clip]["smooth"]
        worst[clip] = max(_mean(a.arm_share[:, k, j]) for k in range(2) for j in range(3))
        pose = max(_mean(a.arm_pose_share[:, k, j]) for k in range(2) for j in range(3))
        print(f"{clip}: worst arm joint {worst[clip] * 100:.2f} % of the box ({pose * 100:.2f} % with the pose wrist)")
    assert all(v <= FLOOR_ARM_SHARE for v in worst.values()), worst


def test_smoothing_keeps_every_joint_group_within_its_noise_bound(figures):
    from tamaththul3d.operators import image_agreement as ia

    outside = []
    for clip in CLIPS:
        tables = figures[clip]["tables"]
        kp, hands, _ = ia.stage_inputs(tables)
        bound = ia.smoothing_within_bound(ia.summarise(figures[clip]["refine"]), ia.summarise(figures[clip]["smooth"]),
                                          ia.detection_noise_px(kp, hands))
        outside += [(clip, side, group, g) for side in ("left", "right") for group, g in bound[side].items()
                    if g["within"] is False]
    assert not outside, outside
