"""release: the table other researchers load; the smoothed table plus the video's metadata."""
import pyarrow as pa

from . import declare
from ._fields import scalar
from .hand_depth import CONTACT_CLASSES, CONTACT_DOC
from .smoothed import FIELDS as SMOOTHED_FIELDS

NAME = "release"
FIELDS = SMOOTHED_FIELDS[:3] + [
    scalar("signer", pa.string(), nullable=True, doc="signer id from the manifest"),
    scalar("sentence", pa.string(), nullable=True, doc="sentence id or text from the manifest"),
    scalar("split", pa.string(), nullable=True, doc="train / val / test from the manifest"),
] + SMOOTHED_FIELDS[3:] + [
    scalar(f"{side}_hand_contact", pa.string(), nullable=True, convention="|".join(CONTACT_CLASSES),
           doc=f"{side} hand: " + CONTACT_DOC + "; null where the run has no hand_depth table")
    for side in ("left", "right")
]
SCHEMA = declare(NAME, FIELDS)
