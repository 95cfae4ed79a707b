"""hand_depth: depth from apparent size and contact, per frame: each hand's and the head's 3D position in the
camera frame with its uncertainty, and each hand's contact class (operators/depth.py).

Positions come from perspective fits of metric models to the image landmarks (operators/hand_depth.py): the body
model's hand with the hand estimator's articulation against the hand's 21 landmarks, the SMPL-X face against the
face landmarks, both under the camera of `camera_focal_px`. Under a focal length k times that one, the same
pixels put a position (x, y, z) at (x, y, k z): depths scale with the focal length, and the ratio of two depths of
one frame does not depend on it (to first order in an object's depth extent over its distance).
Values are NaN where the object was not seen (no hand detection, no face) or its fit failed.
"""
import pyarrow as pa

from . import declare
from ._fields import AXIS_ANGLE, CAMERA_FRAME, IMAGE_FRAME, key_fields, scalar, vec

NAME = "hand_depth"
#: Contact classes of `*_hand_contact`, in order of precedence (operators/contact.py decides them; the codes are
#: the indices).
CONTACT_CLASSES = ("none", "face", "hand", "body")
CONTACT_DOC = ("what the hand touches: `face` (a finger landmark, tip or knuckle, seen on the face whose depth "
               "agrees with the face's within their uncertainty), `hand` (on the other hand), `body` (on the "
               "torso), or `none` (no finger landmark on any of them in the image, the hand clearly nearer the "
               "camera than the surface it is seen over, or depths too uncertain to tell); a face or hand touch "
               "also covers the frames between two of its frames on which the fingers stay on a surface in the image "
               "(`[depth] hold_touches`)")


def _side(side: str) -> list[pa.Field]:
    return [
        vec(f"{side}_hand_position_m", (3,), unit="m", frame=CAMERA_FRAME,
            doc=f"the {side} wrist joint from the hand's perspective fit; NaN where the hand was not detected"),
        vec(f"{side}_hand_position_cov_m2", (3, 3), unit="m^2", frame=CAMERA_FRAME,
            doc="covariance of the position: the fit's residual noise through its Jacobian"),
        scalar(f"{side}_hand_ray_std_m", pa.float32(), unit="m",
               doc="standard deviation of the position along its viewing ray (grows as the hand is seen smaller "
                   "and its landmarks noisier)"),
        vec(f"{side}_hand_orient", (3,), unit="rad", frame="camera", convention=AXIS_ANGLE,
            doc="the fitted wrist rotation (hand model frame -> camera)"),
        scalar(f"{side}_hand_depth_m", pa.float32(), unit="m",
               doc="mean depth (z) of the fitted hand's 21 landmarks: the depth the image measures best"),
        scalar(f"{side}_hand_size_px", pa.float32(), unit="px", doc="wrist to middle knuckle in the image"),
        scalar(f"{side}_hand_reprojection_px", pa.float32(), unit="px",
               doc="rms distance between the fitted hand's projection and its landmarks"),
        scalar(f"{side}_hand_contact", pa.string(), convention="|".join(CONTACT_CLASSES), doc=CONTACT_DOC),
        scalar(f"{side}_contact_gap_m", pa.float32(), unit="m",
               doc="depth of the finger landmark most likely touching minus the depth of the surface it is seen over "
                   "(< 0: the tip is nearer the camera), of the contact's surface (else the nearest tip of any); "
                   "NaN where no finger landmark is seen over a surface"),
        scalar(f"{side}_contact_gap_std_m", pa.float32(), unit="m", doc="standard deviation of the gap"),
    ]


SCHEMA = declare(NAME, key_fields() + [
    vec("camera_focal_px", (2,), unit="px", frame=IMAGE_FRAME,
        doc="the focal length (fx, fy) the positions were solved with (the aligned table's)"),
] + _side("left") + _side("right") + [
    vec("head_position_m", (3,), unit="m", frame=CAMERA_FRAME,
        doc="the head joint from the face's perspective fit; NaN where no face was fitted"),
    vec("head_position_cov_m2", (3, 3), unit="m^2", frame=CAMERA_FRAME, doc="covariance of head_position_m"),
    scalar("head_ray_std_m", pa.float32(), unit="m", doc="standard deviation of head_position_m along its ray"),
    scalar("face_depth_m", pa.float32(), unit="m", doc="mean depth (z) of the fitted face's landmarks"),
    scalar("face_size_px", pa.float32(), unit="px", doc="the face's size in the image (sqrt of its box area)"),
    scalar("face_reprojection_px", pa.float32(), unit="px",
           doc="rms distance between the fitted face's projection and its landmarks"),
])
