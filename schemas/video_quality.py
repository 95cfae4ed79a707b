"""video_quality: per-video quality figures shipped with a release bundle."""
import pyarrow as pa

from . import declare
from ._fields import scalar

NAME = "video_quality"
_HOW = ("the release table's joints (joints-only FK of its SMPL-X parameters, transl applied) projected with its "
        "camera_weak_perspective (u = s x + tx, v = s y + ty); operators/image_agreement.py")


def _image_agreement(side: str) -> list[pa.Field]:
    """Per-side image agreement of the final avatar with the run's own 2D detections (issue 9)."""
    return [
        scalar(f"{side}_arm_image_error_px", pa.float32(), unit="px", nullable=True, convention=_HOW,
               doc=f"mean distance of the {side} shoulder, elbow and wrist from the pose keypoints (confidence >= "
                   "0.5, inside the frame); null where none was seen"),
        scalar(f"{side}_arm_image_error_box_share", pa.float32(), unit="", nullable=True, convention=_HOW,
               doc=f"the worst of the {side} shoulder's, elbow's and wrist's mean distance from its pose keypoint, "
                   "each distance divided by the frame's signer box height"),
        scalar(f"{side}_hand_image_error_px", pa.float32(), unit="px", nullable=True, convention=_HOW,
               doc=f"mean distance of the {side} wrist and 15 finger joints from the hand estimator's 2D "
                   "landmarks, frames whose hand came from the hand estimator; null where there is none"),
        scalar(f"{side}_hand_image_error_hand_sizes", pa.float32(), unit="hand size", nullable=True,
               convention=_HOW, doc="the same, each frame's distances divided by the detection's 2D wrist -> "
                                    "middle-knuckle length"),
        scalar(f"{side}_hand_articulation_error_hand_sizes", pa.float32(), unit="hand size", nullable=True,
               convention=_HOW, doc="the same after a 2D similarity Procrustes of the projected hand onto the "
                                    "landmarks: the handshape's error without placement, in-plane rotation, scale"),
    ]


SCHEMA = declare(NAME, [
    scalar("video_id", pa.string()),
    scalar("frames", pa.int32()),
    scalar("body_detection_rate", pa.float32(), doc="fraction of frames with a body"),
    scalar("left_hand_detection_rate", pa.float32(), doc="fraction of frames whose left hand came from the hand estimator"),
    scalar("right_hand_detection_rate", pa.float32()),
    scalar("left_fallback_frames", pa.int32(), doc="frames that used the body estimator's left hand"),
    scalar("right_fallback_frames", pa.int32()),
    scalar("left_interpolated_frames", pa.int32(), doc="frames whose left hand was interpolated over a short hole "
                                                       "between two detections (schema 1.1.0)"),
    scalar("right_interpolated_frames", pa.int32()),
    scalar("frame_rate_fps", pa.float32(), unit="1/s", nullable=True,
           doc="1 / the median step of the video's timestamps (schema 1.2.0); null with fewer than 2 frames"),
    scalar("irregular_frame_steps", pa.int32(),
           doc="timestamp steps that differ from the median step by more than a container clock's rounding "
               "(operators.smooth.STEP_ROUNDING_S): dropped frames or a variable frame rate, which the smoother "
               "takes at their real times (schema 1.2.0)"),
    scalar("reproj_error_px", pa.float32(), unit="px", nullable=True, doc="mean arm-joint 2D error after refinement"),
    scalar("jitter_body_mm_per_frame3", pa.float32(), unit="mm/frame^3", nullable=True,
           doc="mean |third difference| of body joint positions (x27 for m/s^3 at 30 fps)"),
    scalar("jitter_hands_mm_per_frame3", pa.float32(), unit="mm/frame^3", nullable=True),
    scalar("broken_wrist_frames", pa.int32(), doc="frames whose wrist twist exceeds 45 degrees"),
    scalar("face_found_rate", pa.float32(), doc="fraction of frames in which the face operator found a face"),
    scalar("face_fit_rate", pa.float32(),
           doc="fraction of frames whose jaw / expression / eyes come from a face fit that counts (face_valid)"),
    scalar("face_fit_error", pa.float32(), unit="face box", nullable=True,
           doc="mean reprojection error of the fitted SMPL-X face landmarks over the fitted frames, as a fraction "
               "of the face box size (sqrt(width x height))"),
] + [field for side in ("left", "right") for field in _image_agreement(side)])
