"""keypoints: MediaPipe Pose 2D/3D landmarks per frame (33 landmarks, the subject's own left/right)."""
import pyarrow as pa

from . import declare
from ._fields import IMAGE_FRAME, image_size_fields, key_fields, scalar, vec

NAME = "keypoints"
NUM_LANDMARKS = 33
SCHEMA = declare(NAME, key_fields() + image_size_fields() + [
    scalar("pose_detected", pa.bool_(), doc="a pose was found; when false the landmarks are NaN and conf 0"),
    vec("keypoints_2d", (NUM_LANDMARKS, 2), unit="px", frame=IMAGE_FRAME,
        convention="MediaPipe Pose order: 0 nose, 11/12 shoulders (subject's left/right), 13/14 elbows, 15/16 wrists, "
                   "23/24 hips", doc="NaN where not detected"),
    vec("keypoints_conf", (33,), unit="", convention="MediaPipe visibility in [0, 1]; 0 where not detected"),
    vec("world_landmarks", (33, 3), unit="m",
        frame="MediaPipe pose world: origin between the hips, camera-aligned axes (x right, y down, z away)",
        doc="NaN where not detected"),
], {"keypoint_layout": "mediapipe_pose_33"})
