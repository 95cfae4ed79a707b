"""MediaPipe Pose landmark indices (the subject's own sides) and when a landmark counts as seen: shared by the
backends that read MediaPipe Pose output (body IK, shape fit, landmark boxes) and those that write it."""
import numpy as np

from tamaththul3d.schemas.keypoints import NUM_LANDMARKS

#: MediaPipe Pose landmark indices (subject's own sides).
MP = dict(nose=0, l_eye=2, r_eye=5, l_ear=7, r_ear=8, l_shoulder=11, r_shoulder=12, l_elbow=13, r_elbow=14,
          l_wrist=15, r_wrist=16, l_pinky=17, r_pinky=18, l_index=19, r_index=20, l_hip=23, r_hip=24, l_knee=25,
          r_knee=26, l_ankle=27, r_ankle=28)

#: Landmarks at or above this visibility count as seen.
MIN_VISIBILITY = 0.5


def no_pose(n: int) -> dict[str, np.ndarray]:
    """A keypoints backend's output for n frames without a pose (operators/keypoints.py: the backend contract):
    pose_detected False, keypoints_2d (n, 33, 2) and world_landmarks (n, 33, 3) NaN, keypoints_conf 0, float32."""
    return dict(pose_detected=np.zeros(n, bool), keypoints_2d=np.full((n, NUM_LANDMARKS, 2), np.nan, np.float32),
                keypoints_conf=np.zeros((n, NUM_LANDMARKS), np.float32),
                world_landmarks=np.full((n, NUM_LANDMARKS, 3), np.nan, np.float32))
