"""Seeded, procedural signing-like SMPL-X motion: the ground truth of every synthetic test and benchmark.

What a sequence looks like
- A signer (fixed betas, expression, position, body yaw, dominant hand, tempo) stands 2-3 m in front of a fixed
  camera (OpenCV axes: x right, y down, z forward; metres) and signs "sentences": sequences of signs drawn from a
  seeded lexicon, separated by rests with the hands low in front of the belly.
- A sign moves the hands in signing space in front of the chest and face: each arm is driven by 7 anatomical
  parameters (see `ARM_PARAMETERS`) that follow minimum-jerk point-to-point moves between key poses, plus the
  sign's own repeated movement (windowed sinusoids) and a little tremor.
- Forearm pronation/supination goes up to +-80 degrees (twist about the rest-pose forearm axis), SPLIT between
  the SMPL-X elbow and wrist joints: a signer's `wrist_twist_share` (drawn per signer in [0.1, 0.4]) of it sits
  in the wrist's local rotation, the rest at the elbow. Anatomy: the radius turns about the ulna along the whole
  forearm, so the skin's twist grows from the elbow to the wrist; SMPL-X's rigid forearm (skinned to the elbow
  and wrist joints) can only show that as part elbow twist, part wrist twist. The share is a modelling
  assumption (no published figure for SMPL-X fits), drawn over a range so that no alignment method's own
  assumption (all at the elbow, or the projection's remainder) matches the truth by construction.
  The wrist also flexes/extends and deviates (ARM_PARAMETERS). A body estimator that under-estimates the twist
  leaves it for the wrist, which is the "broken wrist" of naive hand substitution that alignment has to undo.
- Fingers switch between hand shapes (a small library) during transitions, with a travelling flexion wave on top.
- The torso, neck and head sway a few degrees; the legs stay still.
- `cuts` splits the stream into segments with different signers (new betas, position, scale): a discontinuity
  that the temporal smoother must not smooth across.
- The hands stay out of the body: after a segment's arms are drawn, synthetic/clearance.py turns the shoulders
  and elbows, smoothly and only near the frames that need it, so that no hand vertex lies more than
  `clearance.PENETRATION_TOLERANCE_M` inside the head, torso or other hand of the body model's mesh (the one
  mesh-dependent step; `generate_sequence(clearance=False)` gives the arms as drawn).

Layout: the arrays of `SyntheticSequence` are exactly the columns of the `smoothed` table (schemas/_fields.py):
axis-angle radians, hand poses in the STORED SMPL-X convention (relative to hands_mean, flat_hand_mean=False).
The motion is generated in the stored convention directly - a stored pose of zero is the model's relaxed mean
hand - so it stays plausible for any model's hands_mean; only the clearance step poses a body model.

Determinism: every random draw comes from a numpy Generator seeded by a SeedSequence of integers derived from
(seed, names) with SHA-256 (`rng_for`), never from Python's salted `hash()`, so any process regenerates the same
arrays. Video i of a corpus depends only on (corpus seed, its video_id, the corpus settings and the body model
the hands are kept out of), which is how the synthetic estimator backends (operators/backends/synthetic.py) work
without pixels.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields, replace
from typing import Callable, Literal, Sequence

import numpy as np
from scipy.spatial.transform import Rotation
from tamaththul3d.kinematics.skeleton import (
    HEAD,
    L_COLLAR,
    L_ELBOW,
    L_SHOULDER,
    L_WRIST,
    NECK,
    R_COLLAR,
    R_ELBOW,
    R_SHOULDER,
    R_WRIST,
    SPINE1,
    SPINE2,
    SPINE3,
)

from tamaththul3d.settings import opt

#: The [synthetic] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class SyntheticConfig:
    seed: int = opt(0, "synthetic backends: corpus seed; a video's motion and estimator noise derive from it and "
                       "the video id (synthetic/motion.py)", min=0)
    min_frames: int = opt(90, "synthetic video length range, used when the frame source does not declare it "
                              "(a synthetic:// URI's frames=N does)", min=1)
    max_frames: int = opt(150, "see min_frames", min=1)
    num_signers: int = opt(5, "signers in the synthetic population", min=1)
    cut_probability: float = opt(0.2, "share of synthetic videos (of at least 2 s) with a signer change inside",
                                 min=0, max=1)
    body_quality: Literal["good", "poor"] = opt("good", "synthetic body estimator: `good` (SMPLer-X-like) or `poor`")
    hand_miss_rate: float = opt(0.05, "share of frames in which the synthetic hand estimator misses each hand",
                                min=0, max=0.9)


__all__ = [
    "ARM_PARAMETERS", "ARM_RANGES", "HAND_SHAPES", "SIGN_LOCATIONS", "Signer", "Sign", "SyntheticSequence",
    "CorpusSettings", "make_signer", "make_lexicon",
    "generate_sequence", "generate_corpus", "corpus_video", "corpus_video_ids", "corpus_settings", "video_uri",
    "rng_for",
    "CANONICAL_TO_CAMERA", "NOMINAL_PELVIS_REST", "DEFAULT_IMAGE_SIZE", "FAIL_VIDEO_MARKER",
]

#: SMPL-X canonical frame (y up, z out of the front of the body, x to the subject's left) to the camera frame
#: (x right, y down, z away from the camera) for a signer facing the camera: a half turn about x.
CANONICAL_TO_CAMERA = Rotation.from_rotvec([np.pi, 0.0, 0.0])
#: Approximate SMPL-X rest-pose pelvis joint (J_regressor @ v_template) in metres. smplx keeps the root joint at its
#: rest position and adds `transl` afterwards, so the pelvis lands at NOMINAL_PELVIS_REST + transl; the generator
#: uses this nominal value (no body model needed), so the pelvis is placed within a few cm of where it aims.
NOMINAL_PELVIS_REST = np.array([0.0, -0.35, 0.01])
DEFAULT_IMAGE_SIZE = (640, 480)
#: Focal length of the nominal perspective camera, in multiples of the image's longer side (a ~45 degree
#: horizontal field of view: the upper body of a signer 2-3 m away fills the frame).
FOCAL_PER_LONG_SIDE = 1.2
#: A video id containing this marker stands for a video the estimators cannot process (fault-injection tests).
FAIL_VIDEO_MARKER = "fail-video"

NUM_BETAS = 10
NUM_EXPRESSION = 10

# ---------------------------------------------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------------------------------------------


def _words(key: object) -> list[int]:
    digest = hashlib.sha256(repr(key).encode()).digest()
    return [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]


def rng_for(seed: int, *names: object) -> np.random.Generator:
    """A Generator determined by `seed` and `names` alone, identical in every process and on every platform.

    Each consumer draws from its own named stream (e.g. `rng_for(seed, "video", video_id, "motion")`), so adding a
    draw in one place never shifts the numbers of another.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    entropy = [int(seed)]
    for name in names:
        entropy += _words(name)
    return np.random.default_rng(np.random.SeedSequence(entropy))


# ---------------------------------------------------------------------------------------------------------------
# Anatomy: arm parameters, hand shapes
# ---------------------------------------------------------------------------------------------------------------

#: The 7 parameters that drive one arm, all radians, written for the RIGHT arm (the left arm uses the same values
#: and is mirrored about the YZ plane, so equal parameters give mirror-symmetric arms):
#: shoulder: `elevation` (0 = arm horizontal, pi/2 = hanging), `forward` (0 = lateral, pi/2 = straight forward),
#: `internal` (rotation about the upper-arm axis that brings the forearm towards the midline);
#: `elbow_flexion` (0 = straight); `forearm_twist` (pronation/supination about the forearm axis, at the elbow);
#: wrist `flexion` (towards the palm) and `deviation` (radial/ulnar).
ARM_PARAMETERS = ("elevation", "forward", "internal", "elbow_flexion", "forearm_twist", "wrist_flexion",
                  "wrist_deviation")
#: Range of each arm parameter in signing space (radians), inside human joint limits.
ARM_RANGES = np.array([
    [0.35, 1.25],              # elevation: upper arm 20-72 degrees below horizontal
    [0.35, 1.20],              # forward: upper arm swung 20-69 degrees forward
    [-1.30, 0.50],             # internal (+) / external (-) rotation: external lifts the hand towards the face
    [1.00, 2.35],              # elbow flexion 57-135 degrees: the hand in front of the chest or face
    [np.deg2rad(-80.0), np.deg2rad(80.0)],  # forearm twist (pronation/supination)
    [-0.55, 0.55],             # wrist flexion/extension
    [-0.25, 0.25],             # wrist deviation
])
#: Arm parameters of the rest between sentences: hands low, in front of the belly, apart. Chosen on the stand-in
#: mesh so that neither hand touches the belly or the other hand for any of 200 signers (`make_signer`, seeds
#: 0-39): with the internal rotation at 0.55 and the arm at 1.22 the rest hands lay up to 15 mm inside them.
REST_ARM = np.array([1.10, 0.42, 0.25, 1.35, 0.0, 0.1, 0.0])
#: (elevation, forward, internal, elbow flexion) of the passive arm of a "base" two-handed sign: the hand held in
#: front of the chest for the other to act on. Chosen as REST_ARM was, on 100 signers with any forearm twist in
#: +-0.6 rad: at (1.0, 0.55, 0.6, 1.7) the base hand lay up to 35 mm inside the chest, here nowhere.
BASE_HAND_ARM = (1.0, 0.55, 0.4, 1.5)
#: Amplitude of the per-sign repeated movement, per arm parameter (radians); the key poses are drawn at least this
#: far inside ARM_RANGES so that key pose + movement + tremor never leaves the range.
SIGN_MOVEMENT_AMPLITUDE = np.array([0.08, 0.08, 0.10, 0.12, 0.20, 0.20, 0.05])
TREMOR_AMPLITUDE = np.array([0.015, 0.015, 0.015, 0.02, 0.02, 0.02, 0.01])
#: Peak joint speeds (rad/s) of the point-to-point moves; a minimum-jerk move over D radians in T seconds peaks at
#: 1.875 D / T, so a long move takes longer (as a real arm: fast but not ballistic).
ARM_PEAK_SPEED = 5.0
FINGER_PEAK_SPEED = 8.0
#: Peak speed (rad/s) of a sign's repeated movement: its amplitude is capped at this / (2 pi frequency).
MOVEMENT_PEAK_SPEED = 3.0

_EX, _EY, _EZ = np.eye(3)
#: Finger flexion axis of the right hand in its rest frame (fingers along -x, palm down): +z curls the fingers
#: towards -y, the palm. Abduction (spread) is about y. The left hand is the mirror image.
_FLEX_AXIS = _EZ
_SPREAD_AXIS = _EY
#: Thumb axes of the right hand: the rest thumb points forward (+z) and slightly outwards; flexion swings it across
#: the palm (axis = thumb x palm-normal), abduction lifts it away from the palm.
_THUMB_FLEX_AXIS = np.array([0.9, 0.0, 0.43]) / np.linalg.norm([0.9, 0.0, 0.43])
_THUMB_ABDUCT_AXIS = _EY


def _shape(index: tuple[float, float, float], middle: tuple[float, float, float], pinky: tuple[float, float, float],
           ring: tuple[float, float, float], thumb: tuple[float, float, float, float],
           spread: float = 0.0) -> np.ndarray:
    """A right-hand shape as the 45 stored (mean-relative) values; fingers are (MCP, PIP, DIP) flexion in radians
    ABOVE the mean hand (negative = straighter), thumb is (abduction, flexion 1, 2, 3), `spread` fans the fingers."""
    pose = np.zeros((15, 3))
    # MANO/SMPL-X finger order: index, middle, pinky, ring, thumb; fan direction of each finger's MCP.
    fan = {0: 1.0, 1: 0.0, 2: -1.5, 3: -0.7}
    for f, flex in enumerate((index, middle, pinky, ring)):
        pose[3 * f:3 * f + 3] = np.asarray(flex)[:, None] * _FLEX_AXIS
        pose[3 * f] += spread * fan[f] * _SPREAD_AXIS
    abduct, *thumb_flex = thumb
    pose[12:15] = np.asarray(thumb_flex)[:, None] * _THUMB_FLEX_AXIS
    pose[12] += abduct * _THUMB_ABDUCT_AXIS
    return pose.reshape(45)


_STRAIGHT = (-0.25, -0.3, -0.2)
_CURLED = (1.15, 1.25, 0.65)
_HALF = (0.55, 0.65, 0.35)
#: The hand-shape library (stored convention, right hand). Names follow common sign-language hand shapes.
HAND_SHAPES: dict[str, np.ndarray] = {
    "relaxed": np.zeros(45),
    "flat_B": _shape(_STRAIGHT, _STRAIGHT, _STRAIGHT, _STRAIGHT, (-0.1, 0.3, 0.1, 0.0)),
    "spread_5": _shape(_STRAIGHT, _STRAIGHT, _STRAIGHT, _STRAIGHT, (0.35, -0.2, -0.1, -0.1), spread=0.18),
    "fist_A": _shape(_CURLED, _CURLED, _CURLED, _CURLED, (0.0, 0.2, 0.2, 0.1)),
    "point_1": _shape(_STRAIGHT, _CURLED, _CURLED, _CURLED, (-0.1, 0.5, 0.4, 0.3)),
    "victory_V": _shape(_STRAIGHT, _STRAIGHT, _CURLED, _CURLED, (-0.1, 0.5, 0.4, 0.3), spread=0.2),
    "claw_C": _shape(_HALF, _HALF, _HALF, _HALF, (0.25, 0.2, 0.2, 0.15)),
    "ring_O": _shape((0.8, 0.9, 0.45), (0.8, 0.9, 0.45), (0.8, 0.9, 0.45), (0.8, 0.9, 0.45), (0.1, 0.55, 0.35, 0.3)),
    "horns_Y": _shape(_CURLED, _CURLED, _STRAIGHT, _CURLED, (0.4, -0.2, -0.1, -0.1)),
    "angle_L": _shape(_STRAIGHT, _CURLED, _CURLED, _CURLED, (0.45, -0.2, -0.1, -0.1)),
}
_SHAPE_NAMES = tuple(HAND_SHAPES)
_SHAPE_MATRIX = np.stack([HAND_SHAPES[n] for n in _SHAPE_NAMES])  # (S, 45)
#: Amplitude (radians) of the travelling flexion wave over the fingers and its frequency range (Hz).
FINGER_WAVE_AMPLITUDE = 0.12
FINGER_WAVE_HZ = (0.6, 1.6)


def _mirror_rotvecs(rotvecs: np.ndarray) -> np.ndarray:
    """Mirror about the YZ plane: rotvec (x, y, z) -> (x, -y, -z) on the last axis (..., 3)."""
    return rotvecs * np.array([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------------------------------------------
# Signers and the lexicon
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Signer:
    """Who signs: shape, face, where they stand and how they move. Built by `make_signer(seed, signer_id)`.

    betas: (10,) float64 SMPL-X shape; expression: (10,) float64 resting expression;
    pelvis_camera_m: (3,) float64 aimed-at pelvis position in the camera frame (x right, y down, z depth), metres;
    yaw_rad: body turn about the vertical (0 = facing the camera); dominant: the signing hand;
    tempo: speed multiplier of signing (1 = average); wrist_twist_share: the share of the forearm twist that sits in
    the wrist's local rotation (the rest at the elbow; module docstring).
    """
    signer_id: int
    betas: np.ndarray
    expression: np.ndarray
    pelvis_camera_m: np.ndarray
    yaw_rad: float
    dominant: Literal["right", "left"]
    tempo: float
    wrist_twist_share: float = 0.0


def make_signer(seed: int, signer_id: int) -> Signer:
    """Signer `signer_id` of the population of `seed` (the same signer in every video that names it)."""
    rng = rng_for(seed, "signer", int(signer_id))
    betas = np.clip(rng.normal(0.0, 0.8, NUM_BETAS), -2.0, 2.0)
    expression = rng.normal(0.0, 0.3, NUM_EXPRESSION)
    depth = rng.uniform(2.0, 3.0)
    # Lateral offset and height scale with depth so that the signer stays framed at any distance.
    pelvis = np.array([rng.uniform(-0.08, 0.08) * depth, rng.uniform(0.10, 0.16) * depth, depth])
    return Signer(signer_id=int(signer_id), betas=betas, expression=expression, pelvis_camera_m=pelvis,
                  yaw_rad=float(rng.uniform(-0.25, 0.25)), dominant="left" if rng.random() < 0.15 else "right",
                  tempo=float(rng.uniform(0.8, 1.25)),
                  # Drawn last, so that every other property of a signer is what it was before the split existed.
                  wrist_twist_share=float(rng.uniform(0.1, 0.4)))


@dataclass(frozen=True)
class Sign:
    """One lexicon entry, written for a right-dominant signer.

    dominant_start/dominant_end: (7,) arm parameters (`ARM_PARAMETERS`) at the start and end of the sign;
    passive: (7,) arm parameters of the non-dominant arm (its rest pose for a one-handed sign; the mirror of the
    dominant arm, or a base hand in front of the chest, for two-handed signs); shapes: indices into `HAND_SHAPES`
    (dominant at start, at end, non-dominant); movement_hz and movement_amplitude (7,): the repeated movement.
    """
    sign_id: int
    dominant_start: np.ndarray
    dominant_end: np.ndarray
    passive: np.ndarray
    two_handed: Literal["no", "symmetric", "base"]
    shapes: tuple[int, int, int]
    duration_s: float
    movement_hz: float
    movement_amplitude: np.ndarray


#: Where signs are made, as (elevation, forward, internal, elbow_flexion) of the right arm; the wrist ends up
#: (stand-in model, metres from the pelvis, canonical frame): forehead/cheek/mouth ~0.55 up and 0.2 forward,
#: shoulder 0.5 up, chest/neutral space ~0.3 up and 0.2-0.35 forward, belly ~0.2 up.
SIGN_LOCATIONS: dict[str, tuple[float, float, float, float]] = {
    "forehead": (0.45, 0.80, -1.15, 2.25),
    "cheek": (0.50, 0.60, -1.00, 2.20),
    "mouth": (0.55, 0.95, -0.85, 2.15),
    "shoulder": (0.55, 0.45, -0.70, 2.10),
    "chest": (0.95, 0.85, 0.15, 1.95),
    "neutral": (0.75, 0.75, -0.45, 1.45),
    "far": (0.55, 0.90, -0.50, 1.10),
    "belly": (1.10, 0.75, 0.25, 1.55),
}
_LOCATION_MATRIX = np.array(list(SIGN_LOCATIONS.values()))
_KEY_LO = ARM_RANGES[:, 0] + SIGN_MOVEMENT_AMPLITUDE + TREMOR_AMPLITUDE
_KEY_HI = ARM_RANGES[:, 1] - SIGN_MOVEMENT_AMPLITUDE - TREMOR_AMPLITUDE


def _arm_key_pose(rng: np.random.Generator, location: int) -> np.ndarray:
    """Arm parameters near sign location `location`, any forearm twist and wrist pose, inside the key range."""
    pose = np.empty(7)
    pose[:4] = _LOCATION_MATRIX[location] + rng.normal(0.0, [0.07, 0.08, 0.10, 0.08])
    pose[5:] = rng.uniform(_KEY_LO[5:], _KEY_HI[5:])
    # Twists favour large magnitudes (density rising towards the limit): they are what breaks naive substitution.
    pose[4] = rng.choice([-1.0, 1.0]) * _KEY_HI[4] * np.sqrt(rng.random())
    return np.clip(pose, _KEY_LO, _KEY_HI)


def make_lexicon(seed: int, num_signs: int = 48) -> tuple[Sign, ...]:
    """The signs of the language of `seed`: each is its own seeded stream, so sign k does not depend on num_signs."""
    if num_signs < 1:
        raise ValueError(f"num_signs must be >= 1, got {num_signs}")
    signs = []
    for k in range(num_signs):
        rng = rng_for(seed, "sign", k)
        location = int(rng.integers(len(SIGN_LOCATIONS)))
        start = _arm_key_pose(rng, location)
        # Most signs move within their location; some travel to another one.
        end_location = int(rng.integers(len(SIGN_LOCATIONS))) if rng.random() < 0.3 else location
        end = np.clip(_arm_key_pose(rng, end_location) * 0.5 + start * 0.5 if end_location == location
                      else _arm_key_pose(rng, end_location), _KEY_LO, _KEY_HI)
        kind = rng.choice(["no", "symmetric", "base"], p=[0.5, 0.3, 0.2])
        if kind == "symmetric":
            passive = start.copy()
        elif kind == "base":
            passive = np.array([*BASE_HAND_ARM, rng.uniform(-0.6, 0.6), 0.0, 0.0])
        else:
            passive = REST_ARM + rng.normal(0.0, 0.04, 7)
        dom_shape = int(rng.integers(len(_SHAPE_NAMES)))
        end_shape = int(rng.integers(len(_SHAPE_NAMES))) if rng.random() < 0.3 else dom_shape
        passive_shape = dom_shape if kind == "symmetric" else int(rng.integers(len(_SHAPE_NAMES)))
        movement_hz = float(rng.uniform(0.8, 2.2))
        amplitude = SIGN_MOVEMENT_AMPLITUDE * rng.uniform(0.0, 1.0, 7) * (rng.random(7) < 0.6)
        # Fast signers repeat faster (tempo up to 1.25): cap the amplitude for the fastest.
        amplitude = np.minimum(amplitude, MOVEMENT_PEAK_SPEED / (2 * np.pi * movement_hz * 1.25))
        signs.append(Sign(sign_id=k, dominant_start=start, dominant_end=end, passive=passive, two_handed=str(kind),
                          shapes=(dom_shape, end_shape, passive_shape), duration_s=float(rng.uniform(0.45, 0.9)),
                          movement_hz=movement_hz, movement_amplitude=amplitude))
    return tuple(signs)


# ---------------------------------------------------------------------------------------------------------------
# The sequence
# ---------------------------------------------------------------------------------------------------------------

_ARRAY_FIELDS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "betas",
                 "expression", "transl", "camera_weak_perspective", "camera_focal_px", "camera_principal_px",
                 "timestamps_s", "frame_indices", "signer_ids", "segment_ids", "sign_ids", "forearm_twist_rad")


@dataclass
class SyntheticSequence:
    """Ground-truth SMPL-X parameters of one synthetic video, in the `smoothed` table layout (float64).

    global_orient (T, 3): pelvis axis-angle, canonical -> camera frame, radians.
    body_pose (T, 63): local axis-angle of joints 1..21; legs are zero.
    left_hand_pose, right_hand_pose (T, 45): STORED SMPL-X convention (relative to hands_mean), MANO joint order.
    jaw_pose (T, 3); betas (T, 10), constant within a segment; expression (T, 10).
    transl (T, 3): metres, camera frame (added after posing; the pelvis is at rest_pelvis + transl).
    camera_weak_perspective (T, 3): (s px/m, tx px, ty px) with s = f / pelvis depth, (tx, ty) = principal point.
    camera_focal_px (T, 2), camera_principal_px (T, 2): the nominal perspective camera that "filmed" the video.
    timestamps_s (T,) float64; frame_indices (T,) int32 (0..T-1).
    signer_ids (T,) int32: signer of each frame (see `make_signer`); segment_ids (T,) int32: 0 before the first cut,
    +1 at every cut; sign_ids (T,) int32: lexicon sign being signed, -1 during transitions and rests.
    forearm_twist_rad (T, 2): (left, right) ground-truth forearm twist (elbow and wrist parts together), signed
    angle about each side's own rest elbow->wrist axis (x for the left arm, -x for the right arm), radians;
    the signer's `wrist_twist_share` of it is in the wrist's local rotation.
    """
    video_id: str
    fps: float
    image_width: int
    image_height: int
    global_orient: np.ndarray
    body_pose: np.ndarray
    left_hand_pose: np.ndarray
    right_hand_pose: np.ndarray
    jaw_pose: np.ndarray
    betas: np.ndarray
    expression: np.ndarray
    transl: np.ndarray
    camera_weak_perspective: np.ndarray
    camera_focal_px: np.ndarray
    camera_principal_px: np.ndarray
    timestamps_s: np.ndarray
    frame_indices: np.ndarray
    signer_ids: np.ndarray
    segment_ids: np.ndarray
    sign_ids: np.ndarray
    forearm_twist_rad: np.ndarray
    signers: tuple[Signer, ...] = field(default=())

    @property
    def num_frames(self) -> int:
        return int(self.global_orient.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    def take(self, rows: np.ndarray | slice) -> "SyntheticSequence":
        """The sequence restricted to `rows` (positions 0..T-1, e.g. the frames a batch asks for)."""
        return replace(self, **{name: getattr(self, name)[rows] for name in _ARRAY_FIELDS})

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name in _ARRAY_FIELDS}


def _minimum_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]: zero velocity and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10.0 + s * (-15.0 + 6.0 * s))


def _piecewise_minimum_jerk(times: np.ndarray, key_times: np.ndarray, key_values: np.ndarray) -> np.ndarray:
    """Values at `times` (T,) of a path through keys (K,) x (K, D) with a minimum-jerk move between neighbours.

    Keys must be strictly increasing in time; before the first key and after the last the path holds still.
    """
    seg = np.clip(np.searchsorted(key_times, times, side="right") - 1, 0, len(key_times) - 2)
    t0, t1 = key_times[seg], key_times[seg + 1]
    weight = _minimum_jerk((times - t0) / (t1 - t0))[:, None]
    return key_values[seg] + weight * (key_values[seg + 1] - key_values[seg])


def _sinusoids(rng: np.random.Generator, times: np.ndarray, amplitude: np.ndarray,
               hz: tuple[float, float] = (0.1, 0.6), terms: int = 3) -> np.ndarray:
    """Smooth random sway: a sum of `terms` sinusoids per channel with peak at most `amplitude` (D,). -> (T, D)."""
    amplitude = np.asarray(amplitude, dtype=float)
    freq = rng.uniform(*hz, size=(terms, amplitude.size))
    phase = rng.uniform(0.0, 2 * np.pi, size=(terms, amplitude.size))
    weights = rng.dirichlet(np.ones(terms), size=amplitude.size).T  # per channel, terms sum to 1
    waves = np.sin(2 * np.pi * freq[None] * times[:, None, None] + phase[None])  # (T, terms, D)
    return np.einsum("ktd,td->kd", waves, weights) * amplitude


@dataclass
class _Timeline:
    """Key poses of one segment: times (K,), arms (K, 2, 7) and hands (K, 2, 45) as (left, right) in the right-hand
    convention; plus the time interval of every sign, for its repeated movement."""
    key_times: list[float] = field(default_factory=list)
    arms: list[np.ndarray] = field(default_factory=list)
    hands: list[np.ndarray] = field(default_factory=list)
    intervals: list[tuple[float, float, Sign]] = field(default_factory=list)

    def move(self, duration: float, arms: np.ndarray, hands: np.ndarray) -> float:
        """Add a key `duration` seconds (or longer, to respect the peak speeds) after the last; return its time."""
        if self.key_times:
            duration = max(duration, 1.875 * np.abs(arms - self.arms[-1]).max() / ARM_PEAK_SPEED,
                           1.875 * np.abs(hands - self.hands[-1]).max() / FINGER_PEAK_SPEED)
            t = self.key_times[-1] + duration
        else:
            t = duration
        self.key_times.append(float(t))
        self.arms.append(arms)
        self.hands.append(hands)
        return float(t)


def _build_timeline(rng: np.random.Generator, duration_s: float, signer: Signer,
                    lexicon: Sequence[Sign]) -> _Timeline:
    """Sentences of signs until `duration_s` is covered, starting and ending each sentence at rest."""
    dom = 1 if signer.dominant == "right" else 0
    rest_arms = np.stack([REST_ARM, REST_ARM])
    rest_hands = np.stack([HAND_SHAPES["relaxed"], HAND_SHAPES["relaxed"]])

    def sided(dominant: np.ndarray, passive: np.ndarray) -> np.ndarray:
        out = np.empty((2,) + dominant.shape)
        out[dom], out[1 - dom] = dominant, passive
        return out

    tl = _Timeline()
    tl.move(0.0, rest_arms, rest_hands)
    t = tl.move(float(rng.uniform(0.05, 0.3)), rest_arms, rest_hands)
    while t < duration_s:
        # One sentence: 2-6 signs, then back to rest.
        for _ in range(int(rng.integers(2, 7))):
            sign = lexicon[int(rng.integers(len(lexicon)))]
            # Each performance differs a little from the citation form.
            jitter = rng.normal(0.0, 0.04, 7)
            start, end = sign.dominant_start + jitter, sign.dominant_end + jitter
            passive = sign.passive + rng.normal(0.0, 0.03, 7)
            passive_end = end if sign.two_handed == "symmetric" else passive
            shapes = _SHAPE_MATRIX[list(sign.shapes)]
            t_start = tl.move(rng.uniform(0.15, 0.35) / signer.tempo, sided(start, passive),
                              sided(shapes[0], shapes[2]))
            t = tl.move(sign.duration_s / signer.tempo, sided(end, passive_end), sided(shapes[1], shapes[2]))
            tl.intervals.append((t_start, t, sign))
            if t >= duration_s:
                break
        tl.move(rng.uniform(0.3, 0.6) / signer.tempo, rest_arms, rest_hands)
        t = tl.move(rng.uniform(0.1, 0.5), rest_arms, rest_hands)
    return tl


def _arm_local_rotations(params: np.ndarray, wrist_twist_share: float = 0.0,
                         ) -> tuple[Rotation, Rotation, Rotation]:
    """Shoulder, elbow, wrist local rotations of a RIGHT arm from (N, 7) arm parameters (see ARM_PARAMETERS).

    In the right arm's rest frame the arm points along -x with the palm down:
    shoulder = R_y(forward) R_z(elevation) R_x(internal) - R_z(+) lowers the arm, R_y(+) swings it forward,
    R_x(+) turns the forearm towards the midline; elbow = R_y(flexion) R_twist((1 - share) twist) with the twist
    about the forearm axis -x (a twist never moves the wrist); wrist = R_twist(share twist) R_z(flexion)
    R_y(deviation): the distal part of the pronation first, then the hand's flexion and deviation.
    """
    elev, fwd, internal, flex, twist, wflex, wdev = params.T

    def about(axis: np.ndarray, angle: np.ndarray) -> Rotation:
        return Rotation.from_rotvec(angle[:, None] * axis)

    shoulder = about(_EY, fwd) * about(_EZ, elev) * about(_EX, internal)
    elbow = about(_EY, flex) * about(-_EX, (1.0 - wrist_twist_share) * twist)
    wrist = about(-_EX, wrist_twist_share * twist) * about(_EZ, wflex) * about(_EY, wdev)
    return shoulder, elbow, wrist


def _segment_motion(rng: np.random.Generator, times: np.ndarray, signer: Signer, lexicon: Sequence[Sign],
                    body_model=None, fps: float = 30.0) -> dict[str, np.ndarray]:
    """All pose arrays of one segment (one signer), times (T,) in seconds from the segment start; with a
    body_model, its arms turned so that the hands stay out of the body on that model's mesh (`_keep_hands_out`)."""
    n = times.size
    tl = _build_timeline(rng, float(times[-1]) + 1e-6, signer, lexicon)
    key_times = np.asarray(tl.key_times)
    arms = _piecewise_minimum_jerk(times, key_times, np.stack(tl.arms).reshape(len(key_times), 14)).reshape(n, 2, 7)
    hands = _piecewise_minimum_jerk(times, key_times, np.stack(tl.hands).reshape(len(key_times), 90))
    hands = hands.reshape(n, 2, 45)

    # The sign's own repeated movement, faded in and out over the sign (sin^2 window) so the path stays smooth.
    sign_ids = np.full(n, -1, dtype=np.int32)
    dom = 1 if signer.dominant == "right" else 0
    for t0, t1, sign in tl.intervals:
        inside = (times >= t0) & (times < t1)
        if not inside.any():
            continue
        sign_ids[inside] = sign.sign_id
        phase = (times[inside] - t0) / (t1 - t0)
        window = np.sin(np.pi * phase) ** 2
        wave = np.sin(2 * np.pi * sign.movement_hz * signer.tempo * (times[inside] - t0))
        movement = (window * wave)[:, None] * sign.movement_amplitude
        arms[inside, dom] += movement
        if sign.two_handed == "symmetric":
            arms[inside, 1 - dom] += movement
    arms += np.stack([_sinusoids(rng, times, TREMOR_AMPLITUDE, hz=(1.5, 4.0)) for _ in range(2)], axis=1)

    # Travelling flexion wave over the four fingers (and the thumb, weaker): a phase lag per finger.
    wave_hz = rng.uniform(*FINGER_WAVE_HZ, size=2)
    lag = np.array([0.0, 0.6, 1.8, 1.2, 0.3])  # index, middle, pinky, ring, thumb (radians of phase)
    gain = np.array([1.0, 1.0, 1.0, 1.0, 0.5])
    phases = 2 * np.pi * wave_hz[None, :, None] * times[:, None, None] - lag  # (T, 2, 5)
    flex = FINGER_WAVE_AMPLITUDE * gain * np.sin(phases)
    axes = np.concatenate([np.tile(_FLEX_AXIS, (12, 1)), np.tile(_THUMB_FLEX_AXIS, (3, 1))])  # (15, 3)
    hands += (np.repeat(flex, 3, axis=-1)[..., None] * axes).reshape(n, 2, 45)

    body_pose = np.zeros((n, 21, 3))
    for side, (collar, shoulder_j, elbow_j, wrist_j) in enumerate(
            ((L_COLLAR, L_SHOULDER, L_ELBOW, L_WRIST), (R_COLLAR, R_SHOULDER, R_ELBOW, R_WRIST))):
        rots = [r.as_rotvec() for r in _arm_local_rotations(arms[:, side], signer.wrist_twist_share)]
        collar_rv = _sinusoids(rng, times, np.array([0.02, 0.04, 0.05]))
        for joint, rv in zip((collar, shoulder_j, elbow_j, wrist_j), [collar_rv] + rots):
            body_pose[:, joint - 1] = _mirror_rotvecs(rv) if side == 0 else rv
    # Torso and head sway (radians): lean about x, turn about y, side bend about z.
    for joint, amp in ((SPINE1, (0.03, 0.03, 0.02)), (SPINE2, (0.03, 0.03, 0.02)), (SPINE3, (0.02, 0.03, 0.02)),
                       (NECK, (0.06, 0.09, 0.04)), (HEAD, (0.07, 0.09, 0.04))):
        body_pose[:, joint - 1] = _sinusoids(rng, times, np.array(amp), hz=(0.1, 0.8))

    # Yaw of the signer plus a slow sway of the whole body, then the half turn into the camera frame.
    sway = _sinusoids(rng, times, np.array([0.02, 0.04, 0.015]), hz=(0.05, 0.3))
    body_turn = Rotation.from_rotvec(sway + np.array([0.0, signer.yaw_rad, 0.0]))
    global_orient = (CANONICAL_TO_CAMERA * body_turn).as_rotvec()

    jaw_open = 0.08 + 0.07 * np.sin(2 * np.pi * rng.uniform(1.5, 3.0) * times + rng.uniform(0, 2 * np.pi))
    jaw_pose = np.stack([jaw_open, np.zeros(n), np.zeros(n)], axis=1)
    expression = signer.expression + _sinusoids(rng, times, np.full(NUM_EXPRESSION, 0.3), hz=(0.1, 0.7))
    pelvis = signer.pelvis_camera_m + _sinusoids(rng, times, np.array([0.01, 0.005, 0.01]), hz=(0.05, 0.4))
    transl = pelvis - NOMINAL_PELVIS_REST

    # Signed twist about each side's own rest forearm axis: the right elbow turns by +twist about -x; mirroring
    # keeps a rotvec's x component, so the left elbow turns by +twist about -x too, i.e. -twist about its axis +x.
    forearm_twist = np.stack([-arms[:, 0, 4], arms[:, 1, 4]], axis=1)
    out = dict(global_orient=global_orient, body_pose=body_pose.reshape(n, 63),
               left_hand_pose=_mirror_rotvecs(hands[:, 0].reshape(n, 15, 3)).reshape(n, 45),
               right_hand_pose=hands[:, 1].copy(), jaw_pose=jaw_pose, betas=np.tile(signer.betas, (n, 1)),
               expression=expression, transl=transl, sign_ids=sign_ids, forearm_twist_rad=forearm_twist)
    if body_model is not None:
        out["body_pose"] = _keep_hands_out(out, arms, signer.wrist_twist_share, body_model, fps)
    return out


def _arm_rotmats(wrist_twist_share: float) -> Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]:
    """The map (arm parameters (M, 7), side 0 left / 1 right) -> (shoulder, elbow) local rotation matrices
    (M, 3, 3) of `_arm_local_rotations`, the left arm mirrored about the YZ plane (M R M, M = diag(-1, 1, 1), the
    matrix form of `_mirror_rotvecs`)."""
    mirror = np.diag([-1.0, 1.0, 1.0])

    def rotmats(params: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
        shoulder, elbow, _ = _arm_local_rotations(np.asarray(params, np.float64), wrist_twist_share)
        pair = shoulder.as_matrix(), elbow.as_matrix()
        return pair if side == 1 else tuple(mirror @ r @ mirror for r in pair)
    return rotmats


def _keep_hands_out(arrays: dict[str, np.ndarray], arms: np.ndarray, wrist_twist_share: float, body_model,
                    fps: float) -> np.ndarray:
    """(T, 63) body_pose of a segment whose shoulders and elbows are turned by `clearance.keep_hands_out` (the
    hands kept out of the head, torso and other hand on body_model's mesh); the rows it leaves alone are the
    input's, bit for bit. arrays: `_segment_motion`'s pose arrays; arms (T, 2, 7) their arm parameters."""
    import torch

    from .clearance import ARM_JOINTS, keep_hands_out

    t = {k: torch.from_numpy(np.asarray(arrays[k], np.float64)) for k in
         ("global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose")}
    rel = body_model.full_pose_rotmats(t["global_orient"], t["body_pose"], t["jaw_pose"], t["left_hand_pose"],
                                       t["right_hand_pose"]).numpy()
    turned = keep_hands_out(rel, arms, _arm_rotmats(wrist_twist_share), arrays["betas"], arrays["expression"],
                            body_model, fps)
    body_pose = arrays["body_pose"].reshape(len(arms), 21, 3).copy()
    for side, joints in enumerate(ARM_JOINTS):
        rows = np.flatnonzero((turned[:, side] != arms[:, side]).any(-1))
        if not len(rows):
            continue
        shoulder, elbow, _ = _arm_local_rotations(turned[rows, side], wrist_twist_share)
        for joint, rotation in zip(joints, (shoulder, elbow)):
            rv = rotation.as_rotvec()
            body_pose[rows, joint - 1] = _mirror_rotvecs(rv) if side == 0 else rv
    return body_pose.reshape(len(arms), 63)


def _segment_lengths(rng: np.random.Generator, num_frames: int, cuts: int, min_frames: int) -> np.ndarray:
    free = num_frames - (cuts + 1) * min_frames
    if free < 0:
        raise ValueError(f"cannot place {cuts} cut(s) in {num_frames} frames with segments of at least {min_frames} "
                         f"frames; use fewer cuts or at least {(cuts + 1) * min_frames} frames")
    extra = np.floor(rng.dirichlet(np.ones(cuts + 1)) * free).astype(int)
    extra[-1] += free - extra.sum()
    return extra + min_frames


def generate_sequence(seed: int, num_frames: int, fps: float = 30.0, *, signer: Signer | int | None = None,
                      cuts: int = 0, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                      lexicon: Sequence[Sign] | None = None, cut_signers: Sequence[Signer] | None = None,
                      video_id: str | None = None, body_model=None, clearance: bool = True) -> SyntheticSequence:
    """A seeded synthetic signing video of `num_frames` frames at `fps`.

    seed: drives the motion (sentences, timings, sway) and, unless given, the signer and the lexicon.
    signer: a Signer, a signer id of the population of `seed`, or None (signer 0 of `seed`).
    cuts: signer changes inside the stream; segment k > 0 is signed by `cut_signers[k - 1]` (default: the next
    signer ids of the population of `seed`), each from its own position, with its motion restarting.
    image_size: (width, height) px of the nominal camera. lexicon: the signs (default `make_lexicon(seed)`).
    video_id: the id the tables will carry (default f"synthetic-{seed}"); it also keys the motion's random stream.
    clearance: keep the hands out of the head, torso and other hand (synthetic/clearance.py) on the mesh of
    body_model (a kinematics.body_model.BodyModel; default `load_body_model_or_standin()`, the model every
    benchmark and synthetic backend poses with unless told otherwise); false: the arms as drawn.
    Same arguments -> identical arrays.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if cuts < 0:
        raise ValueError(f"cuts must be >= 0, got {cuts}")
    video_id = f"synthetic-{seed}" if video_id is None else video_id
    width, height = (int(v) for v in image_size)
    if width < 16 or height < 16:
        raise ValueError(f"image_size must be (width, height) of at least 16 px each, got {image_size}")
    lexicon = make_lexicon(seed) if lexicon is None else lexicon
    first = make_signer(seed, 0) if signer is None else (
        make_signer(seed, signer) if isinstance(signer, (int, np.integer)) else signer)
    if cut_signers is None:
        cut_signers = [make_signer(seed, first.signer_id + k) for k in range(1, cuts + 1)]
    if len(cut_signers) != cuts:
        raise ValueError(f"{cuts} cut(s) need {cuts} cut_signers, got {len(cut_signers)}")
    signers = (first, *cut_signers)
    if clearance and body_model is None:
        from tamaththul3d.kinematics.body_model import load_body_model_or_standin
        body_model = load_body_model_or_standin()

    rng = rng_for(seed, "sequence", video_id)
    # A segment lasts at least a second: a signer change is a scene, not a glitch (and the smoother needs frames).
    lengths = _segment_lengths(rng, num_frames, cuts, min_frames=int(np.ceil(fps))) if cuts else np.array([num_frames])
    parts, segment_ids, signer_ids = [], [], []
    for k, (length, who) in enumerate(zip(lengths, signers)):
        seg_rng = rng_for(seed, "sequence", video_id, "segment", k)
        parts.append(_segment_motion(seg_rng, np.arange(length) / fps, who, lexicon,
                                     body_model if clearance else None, fps))
        segment_ids.append(np.full(length, k, dtype=np.int32))
        signer_ids.append(np.full(length, who.signer_id, dtype=np.int32))
    arrays = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    focal = FOCAL_PER_LONG_SIDE * max(width, height)
    principal = np.array([width / 2.0, height / 2.0])
    pelvis_depth = arrays["transl"][:, 2] + NOMINAL_PELVIS_REST[2]
    weak = np.column_stack([focal / pelvis_depth, np.full(num_frames, principal[0]), np.full(num_frames, principal[1])])
    return SyntheticSequence(
        video_id=video_id, fps=float(fps), image_width=width, image_height=height,
        camera_weak_perspective=weak, camera_focal_px=np.full((num_frames, 2), focal),
        camera_principal_px=np.tile(principal, (num_frames, 1)),
        timestamps_s=np.arange(num_frames) / fps, frame_indices=np.arange(num_frames, dtype=np.int32),
        signer_ids=np.concatenate(signer_ids), segment_ids=np.concatenate(segment_ids), signers=signers, **arrays)


# ---------------------------------------------------------------------------------------------------------------
# Corpora
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CorpusSettings:
    """What, besides the seed, defines a synthetic corpus (every worker must use the same values)."""
    frames_per_video: tuple[int, int] = (90, 150)
    num_signers: int = 5
    cut_probability: float = 0.2
    fps: float = 30.0
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    #: Scales the wrist flexion/deviation of every sign (1: the signing-like default ranges of ARM_RANGES; 2 reaches
    #: about 57 deg flexion / 29 deg deviation, near the anatomical extremes): a stress test for forearm methods.
    wrist_range_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.wrist_range_scale <= 2.5:
            raise ValueError(f"wrist_range_scale must be in [0, 2.5], got {self.wrist_range_scale}")
        lo, hi = self.frames_per_video
        if not 1 <= lo <= hi:
            raise ValueError(f"frames_per_video must be (lo, hi) with 1 <= lo <= hi, got {self.frames_per_video}")
        if self.num_signers < 1:
            raise ValueError(f"num_signers must be >= 1, got {self.num_signers}")
        if not 0.0 <= self.cut_probability <= 1.0:
            raise ValueError(f"cut_probability must be in [0, 1], got {self.cut_probability}")


def corpus_video_ids(seed: int, num_videos: int) -> list[str]:
    """The ids of the first `num_videos` videos of corpus `seed`."""
    return [f"syn{seed}-{i:05d}" for i in range(num_videos)]


def corpus_video(seed: int, video_id: str, settings: CorpusSettings = CorpusSettings(),
                 num_frames: int | None = None, body_model=None) -> SyntheticSequence:
    """The video `video_id` of corpus `seed`: its length, signer(s), cut and motion depend on (seed, video_id,
    settings) only, so any worker regenerates it alone. Any string works as a video id.

    num_frames: overrides the length drawn from settings.frames_per_video (a frame source that declares its
    length, e.g. a synthetic:// URI); every other draw stays the same.
    body_model: the mesh the hands are kept out of (`generate_sequence`; default the process's default model).
    """
    rng = rng_for(seed, "corpus-video", video_id)
    lo, hi = settings.frames_per_video
    drawn = int(rng.integers(lo, hi + 1))
    num_frames = drawn if num_frames is None else int(num_frames)
    cut = int(num_frames >= 2 * settings.fps and rng.random() < settings.cut_probability)
    first = int(rng.integers(settings.num_signers))
    signers = [make_signer(seed, (first + k) % settings.num_signers) for k in range(cut + 1)]
    if cut and settings.num_signers == 1:
        # A single-signer population still gets a visible cut: the same person filmed from elsewhere.
        s = signers[0]
        signers[1] = replace(s, pelvis_camera_m=s.pelvis_camera_m * np.array([-1.0, 1.0, 1.15]))
    motion_seed = int(rng.integers(2 ** 31))
    lexicon = make_lexicon(seed)
    if settings.wrist_range_scale != 1.0:
        k = settings.wrist_range_scale
        scale = np.array([1.0, 1.0, 1.0, 1.0, 1.0, k, k])       # ARM_PARAMETERS: wrist flexion, deviation last
        lexicon = tuple(replace(sign, dominant_start=sign.dominant_start * scale,
                                dominant_end=sign.dominant_end * scale, passive=sign.passive * scale)
                        for sign in lexicon)
    return generate_sequence(motion_seed, num_frames, settings.fps, signer=signers[0], cuts=cut,
                             cut_signers=signers[1:], image_size=settings.image_size,
                             lexicon=lexicon, video_id=video_id, body_model=body_model)


def generate_corpus(seed: int, num_videos: int, frames_per_video: tuple[int, int] = (90, 150), *,
                    num_signers: int = 5, cut_probability: float = 0.2, fps: float = 30.0,
                    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, wrist_range_scale: float = 1.0,
                    body_model=None) -> list[tuple[str, SyntheticSequence]]:
    """`num_videos` videos of corpus `seed`: signers from a shared population, sentences from a shared lexicon.

    Video i is `corpus_video(seed, corpus_video_ids(seed, n)[i], settings)`, independent of `num_videos`.
    """
    if num_videos < 0:
        raise ValueError(f"num_videos must be >= 0, got {num_videos}")
    settings = CorpusSettings(tuple(frames_per_video), num_signers, cut_probability, fps, tuple(image_size),
                              wrist_range_scale)
    return [(vid, corpus_video(seed, vid, settings, body_model=body_model))
            for vid in corpus_video_ids(seed, num_videos)]


def corpus_settings(config: "SyntheticConfig", *, fps: float = 30.0,
                    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> CorpusSettings:
    """The CorpusSettings that a `[synthetic]` config section describes (fps and size come from the video)."""
    return CorpusSettings(frames_per_video=(config.min_frames, config.max_frames), num_signers=config.num_signers,
                          cut_probability=config.cut_probability, fps=float(fps), image_size=tuple(image_size))


def video_uri(seq: SyntheticSequence) -> str:
    """The frame-source URI of a synthetic video (workflow/frames.py): its id, length, size and rate."""
    return (f"synthetic://{seq.video_id}?frames={seq.num_frames}&width={seq.image_width}"
            f"&height={seq.image_height}&fps={seq.fps:g}")


# ---------------------------------------------------------------------------------------------------------------
# Contact scenes
# ---------------------------------------------------------------------------------------------------------------

#: Where `contact_sequence` brings the right index fingertip: the chin, or the left palm.
CONTACT_KINDS = ("face", "hand")
#: Right arm joints `contact_sequence` turns to reach the contact (body_pose rows: SMPL-X joint - 1).
CONTACT_ARM_JOINTS = (R_COLLAR, R_SHOULDER, R_ELBOW)
#: Frames over which the reach blends in before the contact span and out after it (minimum jerk).
CONTACT_RAMP_FRAMES = 10
#: Where the aim starts: the fingertip vertex this far off the target vertex, along its normal (metres): the
#: fingertip vertex is the finger's end, and its pad reaches a few mm further round.
CONTACT_STANDOFF_M = 0.006
#: Rounds of aim -> measure the whole hand -> move the aim point: each round moves each frame's aim point along
#: the target's normal by the hand's smallest signed distance to the target part, so the deepest (or nearest)
#: hand vertex ends on that surface; the rounds stop early where every contact frame is within
#: CONTACT_GAP_TOLERANCE_M (a bound on the cost: the synthetic scenes' median gap is within 1.5 mm after four).
CONTACT_AIM_ROUNDS = 4
#: |smallest hand-to-target signed distance| (m) accepted on a contact frame: the ground truth's tolerance for
#: penetration (synthetic/clearance.py), so a contact touches and does not go in.
CONTACT_GAP_TOLERANCE_M = 0.002


def contact_vertices(body_model) -> dict[str, int]:
    """Rest-pose mesh vertices of the contact scenes: {"fingertip": the right index fingertip (the right index3
    vertex farthest along the rest arm, -x), "chin": the jaw vertex farthest forward and down (max z - y), "palm":
    the left wrist vertex nearest a point 3 cm on the palm side (-y) of the wrist -> middle-knuckle midpoint}.
    body_model: a kinematics.body_model.BodyModel (its skinning weights, rest vertices and joints)."""
    from tamaththul3d.kinematics.skeleton import JAW, LEFT_HAND_JOINTS, RIGHT_HAND_JOINTS

    v = np.asarray(body_model.v_template)
    joints = np.asarray(body_model.J_template)
    owner = np.asarray(body_model.lbs_weights).argmax(-1)
    index3, left_middle1 = RIGHT_HAND_JOINTS[2], LEFT_HAND_JOINTS[3]
    tip = np.flatnonzero(owner == index3)
    chin = np.flatnonzero(owner == JAW)
    palm = np.flatnonzero(owner == L_WRIST)
    palm_point = 0.5 * (joints[L_WRIST] + joints[left_middle1]) - np.array([0.0, 0.03, 0.0])
    return {"fingertip": int(tip[np.argmin(v[tip, 0])]), "chin": int(chin[np.argmax(v[chin, 2] - v[chin, 1])]),
            "palm": int(palm[np.argmin(np.linalg.norm(v[palm] - palm_point, axis=-1))])}


def _rigid_vertex_frame(body_model, betas, rest_joints, vertex: int, standoff_m=0.0):
    """(main skinning joint j, (T, 3) the vertex's rest offset from joint j for the frames' betas, plus standoff_m
    (a scalar or (T,) per frame) along its rest normal): a vertex moved rigidly with joint j is
    glob_j @ offset + joint_j (no pose blend shapes), what `contact_sequence` aims with. betas (T, B),
    rest_joints (T, 55, 3) torch float64."""
    import torch

    from tamaththul3d.kinematics.surface import vertex_normals

    j = int(np.asarray(body_model.lbs_weights)[vertex].argmax())
    dirs = torch.from_numpy(np.array(body_model.shapedirs[vertex], np.float64)[:, :betas.shape[-1]])
    rest = torch.from_numpy(np.array(body_model.v_template[vertex], np.float64)) + betas @ dirs.T
    normal = vertex_normals(torch.from_numpy(np.array(body_model.v_template, np.float64)), body_model.faces)[vertex]
    standoff = torch.as_tensor(np.asarray(standoff_m, np.float64)).reshape(-1, 1)
    return j, rest - rest_joints[:, j] + standoff * normal


def _contact_gap(body_model, kind: str, rel_rotmats: np.ndarray, betas: np.ndarray, expression: np.ndarray,
                 ) -> np.ndarray:
    """(T,) m: the smallest signed distance of the right hand's vertices to the contact's part (the head for
    "face", the left hand for "hand"; negative inside), posed with local rotations rel_rotmats (T, 55, 3, 3),
    betas (T, B), expression (T, E): the rule of the contact metrics (synthetic/clearance.py `hand_depths`).
    The torso is not in it: with it, the aim point moved along the chin's normal does not take the palm out of
    the neck below the chin, and the fingers left the chin (median 45 mm on one scene)."""
    from .clearance import CANDIDATE_GAP_M, PARTS, clearance_mesh, hand_depths, pose_clearance_mesh

    mesh = clearance_mesh(body_model)
    vertices, _ = pose_clearance_mesh(mesh, body_model, rel_rotmats, betas, expression)
    gaps = hand_depths(mesh, vertices)
    part = PARTS.index("head" if kind == "face" else "other_hand")
    gap = gaps.distance[:, 1, :, part].min(-1)
    # A hand beyond the measure's reach (CANDIDATE_GAP_M) from its target: the aim point moves by that reach.
    return np.where(np.isfinite(gap), gap, CANDIDATE_GAP_M)


#: Height (m) of the head joint above the pelvis joint on the stand-in (a 1.70 m adult): where a near signer's
#: pelvis is placed below the optical axis so that the face is in the middle of the image.
HEAD_ABOVE_PELVIS_M = 0.6


def contact_sequence(seed: int, body_model, kind: str = "face", num_frames: int = 90, fps: float = 30.0,
                     contact_span: tuple[int, int] = (35, 65), iterations: int = 100,
                     signer_depth_m: float | None = None) -> SyntheticSequence:
    """A synthetic video (`generate_sequence(seed, num_frames, fps)`, no cuts) whose right index fingertip touches
    the chin (kind "face") or the left palm (kind "hand") on the frames of `contact_span` (first, last), reaching
    there and back over CONTACT_RAMP_FRAMES frames.

    The reach turns the right collar, shoulder and elbow (`CONTACT_ARM_JOINTS`) by the smallest rotations (Adam,
    `iterations` steps, a small ridge on the turn) that put the fingertip vertex on an aim point off the target
    vertex (`contact_vertices`) along its normal, both moved rigidly with their main joint. The aim point starts
    CONTACT_STANDOFF_M off and is then moved per frame until the whole hand touches (`CONTACT_AIM_ROUNDS`): its
    smallest signed distance to the target part, on the posed mesh, within CONTACT_GAP_TOLERANCE_M of 0, so no
    finger goes into the jaw or the palm. body_model: the model whose mesh the contact is made on.
    signer_depth_m: place the signer (`make_signer(seed, 0)`) this far from the camera, as a selfie video frames
    it: the face in the middle of the image (kind "face"), or the touching hands (kind "hand": the left palm's
    mean position over the contact frames on the optical axis at that depth; at arm's length a phone cannot frame
    both the head and hands at the chest, and hands in front of the body are nearer than the face). Default: where the population puts them, 2-3 m; the depth operator decides
    contact only for hands within about 0.6 m, where apparent size resolves 10 cm of depth.
    Same arguments -> identical arrays.
    """
    import torch

    from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    if kind not in CONTACT_KINDS:
        raise ValueError(f"kind must be one of {CONTACT_KINDS}, got {kind!r}")
    first, last = contact_span
    if not (CONTACT_RAMP_FRAMES <= first <= last < num_frames - CONTACT_RAMP_FRAMES):
        raise ValueError(f"contact_span {contact_span} must lie inside the {num_frames} frames with "
                         f"{CONTACT_RAMP_FRAMES} frames to spare at each end")
    signer = make_signer(seed, 0)
    if signer_depth_m is not None:
        signer = replace(signer, pelvis_camera_m=np.array([0.0, HEAD_ABOVE_PELVIS_M, float(signer_depth_m)]))
    seq = generate_sequence(seed, num_frames, fps, video_id=f"synthetic-contact-{kind}-{seed}",
                            body_model=body_model, signer=signer)
    marks = contact_vertices(body_model)
    rows = np.arange(first, last + 1)
    t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[rows])  # noqa: E731
    betas = t(seq.betas)
    rest_joints = body_model.rest_joints(betas)
    base = body_model.full_pose_rotmats(t(seq.global_orient), t(seq.body_pose), t(seq.jaw_pose),
                                        t(seq.left_hand_pose), t(seq.right_hand_pose))
    arm = list(CONTACT_ARM_JOINTS)
    delta = torch.zeros(len(rows), len(arm), 3, dtype=torch.float64, requires_grad=True)
    tip_joint, tip_offset = _rigid_vertex_frame(body_model, betas, rest_joints, marks["fingertip"])
    target = marks["chin" if kind == "face" else "palm"]
    standoff = np.full(len(rows), CONTACT_STANDOFF_M)
    for _ in range(CONTACT_AIM_ROUNDS):
        target_joint, target_offset = _rigid_vertex_frame(body_model, betas, rest_joints, target, standoff)
        optimiser = torch.optim.Adam([delta], lr=0.04)
        for _ in range(iterations):
            rotmats = base.clone()
            rotmats[:, arm] = base[:, arm] @ rotvec_to_rotmat(delta)
            glob, joints = body_model.joints_forward(rotmats, rest_joints)
            tip = torch.einsum("tij,tj->ti", glob[:, tip_joint], tip_offset) + joints[:, tip_joint]
            aim = torch.einsum("tij,tj->ti", glob[:, target_joint], target_offset) + joints[:, target_joint]
            loss = ((tip - aim) ** 2).sum() + 1e-4 * (delta ** 2).sum()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            rotmats = base.clone()
            rotmats[:, arm] = base[:, arm] @ rotvec_to_rotmat(delta)
        gap = _contact_gap(body_model, kind, rotmats.numpy(), betas.numpy(), t(seq.expression).numpy())
        if (np.abs(gap) <= CONTACT_GAP_TOLERANCE_M).all():
            break
        standoff = standoff - gap
    # Blend: the span's turns in full, ramped in and out with minimum jerk from the span's end frames.
    turns = np.zeros((num_frames, len(arm), 3))
    turns[rows] = delta.detach().numpy()
    ramp = _minimum_jerk(np.arange(1, CONTACT_RAMP_FRAMES + 1) / (CONTACT_RAMP_FRAMES + 1))
    turns[first - CONTACT_RAMP_FRAMES:first] = ramp[:, None, None] * turns[first]
    turns[last + 1:last + 1 + CONTACT_RAMP_FRAMES] = ramp[::-1, None, None] * turns[last]
    body_pose = seq.body_pose.reshape(num_frames, -1, 3).copy()
    local = rotvec_to_rotmat(torch.as_tensor(body_pose[:, [j - 1 for j in arm]]))
    body_pose[:, [j - 1 for j in arm]] = rotmat_to_rotvec(local @ rotvec_to_rotmat(torch.as_tensor(turns))).numpy()
    transl = seq.transl
    if signer_depth_m is not None and kind == "hand":
        # The whole sequence moved rigidly (the truth's contacts and clearances are unchanged) so that the palm's
        # mean camera position lies on the optical axis at signer_depth_m.
        palm = aim.detach().numpy().mean(0) + np.asarray(seq.transl, np.float64)[rows].mean(0)
        shift = np.array([palm[0], palm[1], palm[2] - float(signer_depth_m)])
        transl = (np.asarray(seq.transl, np.float64) - shift).astype(np.asarray(seq.transl).dtype)
    return replace(seq, body_pose=body_pose.reshape(num_frames, -1), transl=transl)
