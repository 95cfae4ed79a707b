"""aligned: SMPL-X parameters after coordinate conversion, mirroring and geometric forearm alignment."""
import pyarrow as pa

from . import declare
from ._fields import (AXIS_ANGLE, IMAGE_FRAME, camera_fields, hand_source_fields, image_size_fields, key_fields,
                      quality_fields, scalar, smplx_param_fields, vec)
from .body import SHAPE_UNCERTAINTY_FIELDS
from .faces import face_param_fields

NAME = "aligned"
#: The SMPL-X parameter table's fields (refined and smoothed start from these).
FIELDS = (key_fields() + image_size_fields() + smplx_param_fields() + camera_fields() + hand_source_fields()
          + quality_fields() + face_param_fields())
#: What align's SMPL-X face fit (kinematics/face_fit.py) found besides jaw and expression: its weak camera
#: q = s R L + t. The depth operator starts the head's perspective fit from it instead of fitting the face again.
#: Only in this table: refine and smooth do not carry them.
FACE_FIT_FIELDS = [
    vec("face_fit_head_orient", (3,), unit="rad", frame="camera", convention=AXIS_ANGLE,
        doc="the face fit's head rotation (head frame, SMPL-X model axes -> camera): the weak fit's rotation, which "
            "is relative to the head's viewing ray, turned onto that ray "
            "(`kinematics.rotations.viewing_ray_rotmats` at face_fit_transl_px); NaN where the fit did not run "
            "or is not finite (face_fit_error null)"),
    scalar("face_fit_scale", pa.float32(), unit="px/m",
           doc="the face fit's weak-perspective scale s: pixels per metre on the face, its camera looking along the "
               "head's viewing ray (s R_ray^T R L + t; a pinhole at depth f / s); "
               "NaN where face_fit_head_orient is"),
    vec("face_fit_transl_px", (2,), unit="px", frame=IMAGE_FRAME,
        doc="the face fit's translation t (x, y): where its weak camera puts the head joint in the image; NaN where "
            "face_fit_head_orient is"),
]
#: Which signer each frame shows: align's face fit and the depth operator take one body shape per segment.
#: Only in this table (the smoother finds the same cuts again from its own inputs), as is the body estimator's
#: `betas_std` (schemas/body.py), which the arms' shape step reads.
SEGMENT_FIELDS = [
    scalar("signer_segment", pa.int32(),
           doc="segment within the video: 0 from its first frame, +1 at each cut (a new shot or signer: the signer "
               "box jumps, the track changes or the body estimator's shape jumps; operators/fit/temporal.py "
               "`segment_ids`, with [smooth] cut_threshold and betas_cut_threshold). One shape per segment"),
]
SCHEMA = declare(NAME, FIELDS + FACE_FIT_FIELDS + SEGMENT_FIELDS + SHAPE_UNCERTAINTY_FIELDS)
