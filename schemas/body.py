"""body: the whole-body estimator's SMPL-X parameters per frame (hands in SMPL-X mean-relative convention)."""
import pyarrow as pa

from . import declare
from ._fields import camera_fields, image_size_fields, key_fields, scalar, smplx_param_fields

NAME = "body"
#: The estimator's own uncertainty of its shape. refine's shape step takes it as its prior's width (one per video:
#: the median over the video's frames), so each estimator's betas are trusted as far as they were measured to be.
SHAPE_UNCERTAINTY_FIELDS = [
    scalar("betas_std", pa.float32(), unit="shape-space std",
           doc="how far the signer's betas may be from this frame's, per beta, in the shape space's standard "
               "deviations (the betas are unit-variance over the model's training population): the estimator's "
               "error on the shape, bias and noise together. Declared by the body backend (`[body] betas_std` "
               "overrides it; operators/body.py)"),
]
SCHEMA = declare(NAME, key_fields() + image_size_fields() + smplx_param_fields() + camera_fields()
                 + SHAPE_UNCERTAINTY_FIELDS + [
    scalar("body_valid", pa.bool_(), doc="a signer was found; when false the parameters are the rest pose"),
    scalar("body_score", pa.float32(), doc="estimator confidence in [0, 1]"),
])
