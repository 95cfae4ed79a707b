"""video_quality: per-video quality figures shipped with a release bundle."""
import pyarrow as pa

from . import declare
from ._fields import scalar

NAME = "video_quality"
_HOW = ("the release table's joints (joints-only FK of its SMPL-X parameters, transl applied) projected with its "
        "camera_weak_perspective (u = s x + tx, v = s y + ty); operators/image_agreement.py")


def _image_agreement(side: str) -> list[pa.Field]:
    """Per-side image agreement of the final avatar with the run's own 2D detections."""
    return [
        scalar(f"{side}_arm_image_error_px", pa.float32(), unit="px", nullable=True, convention=_HOW,
               doc=f"mean distance of the {side} shoulder and elbow from the pose keypoints (confidence >= 0.5, "
                   "inside the frame) and of the wrist from the hand estimator's wrist landmark where it found the "
                   "hand, from the pose wrist where not (schema 1.3.0); null where none was seen"),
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


_CONTACT = ("the release table's full SMPL-X mesh (camera frame); hand, head and torso vertex sets from the body "
            "model's skinning weights (hands: MANO_SMPLX_vertex_ids where present); each hand vertex's signed "
            "distance from its nearest vertex of the other surface, along that vertex's normal inside; "
            "operators/contact_metrics.py")


def _contact(side: str) -> list[pa.Field]:
    """Per-side surface contact of the final avatar where the 2D evidence shows it (schema 1.3.0)."""
    return [
        scalar(f"{side}_face_contact_frames", pa.int32(), convention=_CONTACT,
               doc=f"frames where a fingertip landmark of the {side} hand lies in the face region (the Face Mesh "
                   "points' convex hull, else the pose face keypoints', grown by a finger radius)"),
        scalar(f"{side}_hand_head_distance_mm", pa.float32(), unit="mm", nullable=True, convention=_CONTACT,
               doc=f"median over those frames of the distance between the {side} hand's and the head's mesh "
                   "surfaces (0 where they overlap); null without such frames"),
        scalar(f"{side}_hand_head_distance_off_face_mm", pa.float32(), unit="mm", nullable=True,
               convention=_CONTACT, doc="the same median over the other frames (no fingertip in the face region)"),
        scalar(f"{side}_hand_contact_frames", pa.int32(), convention=_CONTACT,
               doc=f"frames where a fingertip landmark of the {side} hand lies in the other hand's landmarks' "
                   "convex hull grown by two finger radii"),
        scalar(f"{side}_hand_hand_distance_mm", pa.float32(), unit="mm", nullable=True, convention=_CONTACT,
               doc="median over those frames of the distance between the two hands' mesh surfaces (0 where they "
                   "overlap); null without such frames"),
        scalar(f"{side}_penetration_p95_mm", pa.float32(), unit="mm", nullable=True, convention=_CONTACT,
               doc=f"95th percentile over frames of how deep the {side} hand's deepest vertex lies inside the "
                   "head, torso or other hand (0 where none is inside)"),
        scalar(f"{side}_penetration_max_mm", pa.float32(), unit="mm", nullable=True, convention=_CONTACT,
               doc="the same, largest over frames"),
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
] + [field for side in ("left", "right") for field in _image_agreement(side)]
  + [field for side in ("left", "right") for field in _contact(side)])
