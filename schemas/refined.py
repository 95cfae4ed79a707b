"""refined: aligned parameters after the 2D-supervised refinement (operators/refine.py, `refine.joints`): the paper's
shoulders only, `shoulders_elbows`, or `arms` (the default), which also fits the collars, the root's position and the
camera's scale per frame, and one focal length (camera_focal_px) and one body shape step (betas) per video."""
import pyarrow as pa

from . import declare
from ._fields import scalar
from .aligned import FIELDS as ALIGNED_FIELDS

NAME = "refined"
FIELDS = ALIGNED_FIELDS + [
    scalar("reproj_error_initial_px", pa.float32(), unit="px", nullable=True,
           doc="confidence-weighted mean 2D error of shoulders, elbows, wrists before refinement; null if unseen"),
    scalar("reproj_error_px", pa.float32(), unit="px", nullable=True,
           doc="the same after refinement"),
]
SCHEMA = declare(NAME, FIELDS)
