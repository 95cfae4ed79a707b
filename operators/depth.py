"""depth: each hand's and the head's 3D position from apparent size, and each hand's contact, per frame.

Reads `aligned` (the camera, the signer's shape per segment, the face's validity and the body for the torso)
and, where the pipeline has them, `hands` (the hand estimator's 2D landmarks and articulation), `faces` (the face
landmarks) and `keypoints` (the pose's torso outline); writes `hand_depth` (schemas/hand_depth.py). It runs after
align and before refine, whose arm fit and smoother take the positions as 3D targets (docs/depth_and_contact.md).

Per frame, every frame of a shard at once:
1. hands (operators/hand_depth.py `hand_depth`): the body model's hand with the signer's shape (the median betas
   of the aligned table over the frame's signer segment, aligned's signer_segment), posed with the hands table's
   finger rotations, fitted by perspective-n-point to the 21 landmarks inside the frame, started at the hand
   estimator's wrist rotation, then refitted with each landmark weighted by its precision (pixel noise and the
   articulation's error, measured per segment and side);
2. head (`head_depth`): align's SMPL-X face fit (kinematics/face_fit.py; its jaw, expression and weak camera are
   in the aligned table), refitted by perspective-n-point on its 51 inner landmarks, started at the fit's head
   rotation and at depth f / s; only where align accepted the face fit (face_valid);
3. contact (operators/contact.py): a finger landmark (a fingertip or a knuckle: `CONTACT_LANDMARKS`) seen over
   the face oval, the other hand or the torso outline whose depth agrees with that surface's within
   `[depth] contact_z_score` standard deviations plus a finger's radius. Each depth's standard deviation there is
   its fit's (residuals through the Jacobian) and `[depth] size_std` x its depth: the fit cannot see an error of
   the model's metric size, which moves the depth in proportion without leaving a residual. Against the other
   hand the size error is one for both (one shape, both hands) and scales the gap itself (`finger_contact`). The
   torso's surface is the aligned body's mesh, scaled about the camera centre (which leaves its image unchanged)
   so that its head joint has the face's depth.
With `[depth] enabled = false`, or without a hands table, every hand is NaN / `none`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.face_fit import contour_view, face_landmarks_local, face_model_from_body_model
from tamaththul3d.kinematics.face_landmarks import NUM_CONTOUR, mediapipe_to_ibug68
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat, viewing_ray_rotmats
from tamaththul3d.kinematics.skeleton import HEAD, L_WRIST, PELVIS, R_WRIST, SPINE1, SPINE2, SPINE3
from tamaththul3d.kinematics.mesh_patch import (PartsPatch, PosedPatch, mesh_patch, parts_patch, patch_forward,
                                                 pose_frames)
from tamaththul3d.kinematics.surface import PART_JOINTS, vertex_normals_at
from tamaththul3d.kinematics.surface import vertex_normals as surface_vertex_normals
from tamaththul3d.schemas.hand_depth import CONTACT_CLASSES
from tamaththul3d.settings import opt

from . import contact
from .align import SIDES, convert_hands, read_params, signer_groups
from .base import GeometryOperator, OperatorContext
from .fit.camera import table_camera
from .fit.depth_terms import (ANCHOR_OTHER_WRIST, PENETRATION_HAND_POINTS, PENETRATION_REACH_M,
                              PENETRATION_SURFACE_POINTS, ContactSurfaces, PenetrationSamples, near_parts,
                              seen_over_gap, touching_frames, touching_surfaces)
from .face_align import per_segment_median
from .hand_depth import CONTACT_LANDMARKS, DepthEstimate, hand_depth, head_depth, landmarks_in_frame

if TYPE_CHECKING:
    from .face import FaceConfig


#: The [depth] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class DepthConfig:
    """[depth]: depth from apparent size and contact (operators/depth.py)."""
    enabled: bool = opt(True, "estimate the hands' and head's 3D positions and the hands' contact; off: the "
                              "hand_depth table is NaN and every contact `none`")
    iterations: int = opt(12, "Levenberg-Marquardt iterations of each perspective fit (the synthetic tests "
                              "converge in 5-8 from the estimator's rotation)", min=1, max=100)
    precision_passes: int = opt(2, "refits of each hand with its landmarks weighted by their precision, pixel "
                                   "noise plus articulation error, both measured per signer segment and side from "
                                   "the fit before (operators/hand_depth.py `landmark_precisions`); 0: equal "
                                   "weights. 2: on the synthetic depth corpus (seed 1000) the hand's mean depth "
                                   "bias against the head fell from +1.59 % (0) to +0.59 % (1) and +0.25 % (2), "
                                   "+0.15 % with a third, and its per-frame spread from 4.8 % to 3.6 %",
                           min=0, max=5)
    contact_z_score: float = opt(2.0, "a finger landmark touches the surface it is seen over unless its depth is "
                                      "nearer the camera by more than this many standard deviations of the gap "
                                      "(plus the finger radius); 2: a two-sided 95 % test of a normal gap", min=0)
    finger_radius_m: float = opt(0.008, "radius of a finger (m): from a landmark on the finger's axis to the skin; "
                                        "adult distal finger breadths are 14-18 mm (hand anthropometry; not "
                                        "fitted to any clip). Also the 2D margin around a surface's outline, and "
                                        "in refine's and smooth's arm fits the standard deviation of a touching "
                                        "hand's gap and of a hand vertex's depth inside the head, torso or other "
                                        "hand (how well the meshes model the skin)", min=0, max=0.05)
    size_std: float = opt(0.05, "relative standard deviation of a metric model's size against the person's (hand "
                                "and face): a depth error that no residual shows (landmarks of a larger object fit "
                                "exactly at a nearer depth), added to each depth's std in the contact test as "
                                "size_std x depth. 0.05: the coefficient of variation of adult hand length and face "
                                "breadth in anthropometric surveys (4-6 %); the value not fitted to any clip",
                          min=0, max=0.5)
    resolved_gap_m: float = opt(0.10, "contact is decided only where the depths can tell a touch from a hand this "
                                      "far in front of the surface (m; z-score x gap std + radius must stay within "
                                      "it), else the hand is `none`: 10 cm, the nearest a hand held in front of the "
                                      "face in signing space comes (not fitted to any clip)", min=0)
    hold_touches: bool = opt(True, "a frame between two frames touching the same surface, with the fingers on a "
                                   "surface in the image on every frame between, touches it too (operators/"
                                   "contact.py `held_touches`: the frame-by-frame depth test misses some frames of "
                                   "one held touch)")
    surface_neighbours: int = opt(3, "a surface's depth at a finger landmark's pixel is the inverse-square-distance "
                                     "mean "
                                     "of this many of its fitted points nearest in the image", min=1, max=16)


#: Body-model joints whose vertices make the torso's surface (argmax skinning weight).
TORSO_JOINTS = (PELVIS, SPINE1, SPINE2, SPINE3)


class DepthOperator(GeometryOperator):
    """aligned (+ hands, faces, keypoints) -> hand_depth (module docstring)."""

    name = "depth"
    inputs = ("aligned",)
    optional_inputs = ("hands", "faces", "keypoints")
    output = "hand_depth"
    config_section = "depth"

    def __init__(self, config: DepthConfig, context: OperatorContext | None = None, *,
                 face: "FaceConfig | None" = None):
        super().__init__(config, context)
        from .face import FaceConfig
        self.face = face if face is not None else FaceConfig()

    @classmethod
    def from_run_config(cls, run_config: Any) -> "DepthOperator":
        return cls(run_config.depth, OperatorContext.of(run_config), face=run_config.face)

    def setup(self) -> None:
        """The body model, and what every shard reuses: the torso's mesh patch and the face fit's landmark model
        (left to the first shard with faces where the body model has no face landmark embedding, which then says
        so)."""
        import smplx.lbs  # noqa: F401  (patch_forward's skinning: imported here, not on the first shard)

        from tamaththul3d.kinematics.face_fit import FaceModelError

        super().setup()
        self._heavy_torso_patch = mesh_patch(self._heavy_body_model, torso_vertex_ids(self._heavy_body_model))
        try:
            self._heavy_face_model = face_model_from_body_model(self._heavy_body_model,
                                                                num_expression=self.face.num_expression)
        except FaceModelError:
            self._heavy_face_model = None

    def process(self, inputs: dict[str, pa.Table], frames: Any = None) -> pa.Table:
        from .tables import check_same_keys

        for other in ("hands", "faces", "keypoints"):
            if other in inputs:
                check_same_keys(inputs["aligned"], inputs[other], "aligned", other)
        if inputs["aligned"].num_rows == 0:
            return schemas.empty(self.output)
        return schemas.build_table(self.output, self.compute(inputs))

    def compute(self, inputs: dict[str, pa.Table]) -> dict[str, Any]:
        aligned = inputs["aligned"]
        n = aligned.num_rows
        body_model = self._heavy_body_model
        _, focal, principal = table_camera(aligned)
        cols: dict[str, Any] = {k: aligned.column(k) for k in ("video_id", "frame_index", "timestamp_s")}
        cols["camera_focal_px"] = focal.astype(np.float32)
        hands, head, face_surface = {}, None, None
        if self.config.enabled:
            betas = self._signer_betas(aligned)          # one shape per signer, for the hands and the face
            hands = self._hand_estimates(aligned, inputs.get("hands"), betas, focal, principal)
            head, face_surface = self._head_estimate(aligned, inputs.get("faces"), betas, focal, principal)
        for side in SIDES:
            cols.update(_side_columns(side, hands.get(side), n))
        cols.update(_head_columns(head, n))
        codes = {side: np.zeros(n, np.int8) for side in SIDES}
        gaps = {side: (np.full(n, np.nan), np.full(n, np.nan)) for side in SIDES}
        if hands:
            codes, gaps = self._contacts(aligned, inputs, hands, head, face_surface, focal, principal, body_model)
            if self.config.hold_touches:
                video = aligned.column("video_id").to_numpy(zero_copy_only=False)
                codes = {side: contact.held_touches(codes[side], np.isfinite(gaps[side][0]), video) for side in SIDES}
        for side in SIDES:
            cols[f"{side}_hand_contact"] = [CONTACT_CLASSES[c] for c in codes[side]]
            cols[f"{side}_contact_gap_m"] = gaps[side][0].astype(np.float32)
            cols[f"{side}_contact_gap_std_m"] = gaps[side][1].astype(np.float32)
        return cols

    # -- the three estimates ----------------------------------------------------------------------------------------
    def _hand_estimates(self, aligned: pa.Table, hands: pa.Table | None, betas: np.ndarray, focal: np.ndarray,
                        principal: np.ndarray) -> dict[str, tuple[DepthEstimate, np.ndarray]]:
        """Per side: (the hand's DepthEstimate, its observed landmarks (N, 21, 2) px). betas (N, 10): each frame's
        signer shape (`_signer_betas`)."""
        if hands is None:
            return {}
        from .backends.hand_ik import HandSkeleton, hand_keypoints_fk, hand_skeleton

        body_model = self._heavy_body_model
        converted = convert_hands(hands, body_model.hands_mean_left, body_model.hands_mean_right)
        groups_np = signer_groups(aligned)
        groups = torch.from_numpy(groups_np)
        width = torch.from_numpy(aligned.column("image_width").to_numpy().astype(np.float64))
        height = torch.from_numpy(aligned.column("image_height").to_numpy().astype(np.float64))
        out = {}
        for side in SIDES:
            rest = np.zeros((aligned.num_rows, 21, 3))
            axes = None
            for g in np.unique(groups_np):  # one skeleton per signer segment (its shape), not per frame
                skeleton = hand_skeleton(body_model, side, betas[np.flatnonzero(groups_np == g)[0]])
                rest[groups_np == g] = skeleton.rest_joints.numpy()
                axes = skeleton.flexion_axes
            skeleton = HandSkeleton(side, torch.from_numpy(rest), axes)
            c = converted[side]
            mean = np.asarray(body_model.hands_mean_left if side == "left" else body_model.hands_mean_right,
                              np.float64).reshape(15, 3)
            flat_pose = torch.from_numpy(np.where(c["finite"][:, None, None], c["hand_pose"] + mean, 0.0))
            points = hand_keypoints_fk(torch.zeros(aligned.num_rows, 3, dtype=torch.float64), flat_pose, skeleton)
            wrist = rotvec_to_rotmat(torch.from_numpy(np.where(c["finite"][:, None], c["wrist_rotvecs"], 0.0)))
            lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)
            use = c["present"] & c["finite"]
            lm_t = torch.from_numpy(np.where(use[:, None, None], lm, np.nan))
            in_frame = landmarks_in_frame(lm_t, width, height)
            est = hand_depth(points, wrist, lm_t, in_frame, torch.from_numpy(focal), torch.from_numpy(principal),
                             iterations=self.config.iterations, groups=groups,
                             precision_passes=self.config.precision_passes)
            out[side] = (est, lm_t.numpy())
        return out

    def _signer_betas(self, aligned: pa.Table) -> np.ndarray:
        """(N, 10): the median betas of each frame's signer segment (one shape per signer, as align's face fit)."""
        params = read_params(aligned)
        valid = aligned.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
        return per_segment_median(params["betas"], aligned.column("video_id").to_numpy(zero_copy_only=False), valid,
                                  aligned.column("signer_segment").to_numpy(zero_copy_only=False))

    def _head_estimate(self, aligned: pa.Table, faces: pa.Table | None, betas: np.ndarray, focal: np.ndarray,
                       principal: np.ndarray) -> tuple[DepthEstimate | None, np.ndarray | None]:
        """(the head's DepthEstimate, the face oval's observed pixels (N, 36, 2)); (None, None) without faces.
        betas (N, 10): each frame's signer shape (`_signer_betas`).

        The face is align's fit, read back from the aligned table: its jaw and expression (the face's shape),
        and its weak camera (face_fit_* columns: the head rotation and scale that start the perspective fit)."""
        if faces is None or not self.face.enabled:
            return None, None
        fm = getattr(self, "_heavy_face_model", None) or face_model_from_body_model(
            self._heavy_body_model, num_expression=self.face.num_expression)
        lm = schemas.column_to_numpy(faces, "face_landmarks_3d", np.float64)
        score = faces.column("face_score").to_numpy(zero_copy_only=False).astype(np.float64)
        head_rotvecs = schemas.column_to_numpy(aligned, "face_fit_head_orient", np.float64)
        scale = aligned.column("face_fit_scale").to_numpy(zero_copy_only=False).astype(np.float64)
        transl = schemas.column_to_numpy(aligned, "face_fit_transl_px", np.float64)
        valid = aligned.column("face_valid").to_numpy(zero_copy_only=False).astype(bool)
        valid &= faces.column("face_detected").to_numpy(zero_copy_only=False).astype(bool)
        valid &= np.isfinite(head_rotvecs).all(-1) & np.isfinite(scale) & (scale > 0) & np.isfinite(transl).all(-1)
        observed = torch.from_numpy(mediapipe_to_ibug68(lm))
        inner = torch.from_numpy(np.where(valid, np.clip(score, 0, 1), 0.0)[:, None].repeat(observed.shape[1], 1))
        inner[:, :NUM_CONTOUR] = 0.0          # the contour is the silhouette, which moves with the view
        head_rotmats = rotvec_to_rotmat(torch.from_numpy(np.where(valid[:, None], head_rotvecs, 0.0)))
        # The silhouette the contour traces is the one seen along the head's viewing ray.
        ray = viewing_ray_rotmats(torch.from_numpy(np.where(valid[:, None], transl, 0.0)), torch.from_numpy(focal),
                                  torch.from_numpy(principal))
        views = (contour_view(ray.transpose(-1, -2) @ head_rotmats) if fm.has_contour
                 else torch.zeros(len(valid), dtype=torch.int64))
        jaw = rotvec_to_rotmat(torch.from_numpy(schemas.column_to_numpy(aligned, "jaw_pose", np.float64)))
        expression = torch.from_numpy(schemas.column_to_numpy(aligned, "expression", np.float64))
        local = face_landmarks_local(fm, torch.from_numpy(betas), expression, jaw, views)
        box = schemas.column_to_numpy(faces, "face_box", np.float64)
        size = np.sqrt(np.clip(box[:, 2] - box[:, 0], 0, None) * np.clip(box[:, 3] - box[:, 1], 0, None))
        est = head_depth(local, head_rotmats, observed[..., :2], inner, torch.from_numpy(np.where(valid, scale, 1.0)),
                         torch.from_numpy(np.where(valid[:, None], transl, 0.0)), torch.from_numpy(focal),
                         torch.from_numpy(principal), torch.from_numpy(size), iterations=self.config.iterations)
        oval = schemas.column_to_numpy(faces, "face_landmarks_2d", np.float64)[:, list(contact.FACE_OVAL)]
        return est, np.where(valid[:, None, None], oval, np.nan)

    # -- contact ------------------------------------------------------------------------------------------------------
    def _contacts(self, aligned: pa.Table, inputs: dict[str, pa.Table],
                  hands: dict[str, tuple[DepthEstimate, np.ndarray]], head: DepthEstimate | None,
                  face_oval: np.ndarray | None, focal: np.ndarray, principal: np.ndarray, body_model: Any,
                  ) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Per side: contact codes (N,) int8 and the deciding gap and its std (N,) m (module docstring)."""
        cfg = self.config
        tips = list(CONTACT_LANDMARKS)
        radius = {}
        for side in SIDES:  # the finger's radius in pixels at the hand's depth
            z = hands[side][0].centroid_depth_m.numpy()
            radius[side] = cfg.finger_radius_m * focal.mean(-1) / np.where(np.isfinite(z), z, np.inf)
        torso = self._torso(aligned, inputs.get("keypoints"), head, focal, principal, body_model,
                            {s: (hands[s][1][:, tips], radius[s]) for s in SIDES})
        codes, gaps = {}, {}
        for side in SIDES:
            est, lm = hands[side]
            other_est, other_lm = hands[SIDES[1 - SIDES.index(side)]]
            tip_px = lm[:, tips]                                                        # (N, 20, 2) observed
            tip_z, tip_std = est.points_m[:, tips, 2].numpy(), est.points_ray_std_m[:, tips].numpy()
            r = radius[side]
            no_face = face_oval is None
            # (overlap, surface, slack, whether the surface's metric size is the hand's own: the other hand's is,
            # one shape for both hands).
            surfaces = (
                (None if no_face else contact.polygon_overlap(tip_px, face_oval, r),
                 fitted_surface(head, focal, principal), cfg.finger_radius_m, False),
                (contact.hand_overlap(tip_px, other_lm, r), fitted_surface(other_est, focal, principal),
                 2 * cfg.finger_radius_m, True),
                (None, None, cfg.finger_radius_m, False) if torso is None else
                (contact.polygon_overlap(tip_px, torso[0], r), torso[1], cfg.finger_radius_m, False),
            )
            decided = [finger_contact(overlap, tip_px, tip_z, tip_std, surface, slack, cfg, shared_size)
                       for overlap, surface, slack, shared_size in surfaces]
            codes[side] = contact.contact_class(*(d[0] for d in decided))
            gap, gap_std = np.full(len(tip_z), np.nan), np.full(len(tip_z), np.nan)
            for k in (2, 1, 0):  # the contact's surface; without contact the first surface (in precedence) with a gap
                _, g, s = decided[k]
                pick = (codes[side] == k + 1) | ((codes[side] == contact.NONE) & np.isfinite(g))
                gap, gap_std = np.where(pick, g, gap), np.where(pick, s, gap_std)
            gaps[side] = (gap, gap_std)
        return codes, gaps

    def _torso(self, aligned: pa.Table, keypoints: pa.Table | None, head: DepthEstimate | None, focal: np.ndarray,
               principal: np.ndarray, body_model: Any, tips: dict[str, tuple[np.ndarray, np.ndarray]],
               ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """(the torso outline (N, 4, 2) px, the front torso surface (pixels (N, S, 2), depths (N, S), stds (N, S))),
        or None without keypoints or a head. The mesh is computed only on frames where a finger landmark is on the
        outline, and its surface is NaN elsewhere."""
        if keypoints is None or head is None:
            return None
        outline = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, list(contact.TORSO_OUTLINE)]
        near = np.zeros(len(outline), bool)
        for px, r in tips.values():
            near |= contact.polygon_overlap(px, outline, r).any(-1)
        near &= head.valid.numpy()
        patch = getattr(self, "_heavy_torso_patch", None) or mesh_patch(body_model, torso_vertex_ids(body_model))
        count = len(patch.surface)
        surface = (np.full((len(outline), count, 2), np.nan), np.full((len(outline), count), np.nan),
                   np.full((len(outline), count), np.nan))
        rows = np.flatnonzero(near)
        if rows.size:
            params = {k: v[rows].reshape(len(rows), -1) for k, v in read_params(aligned).items()}
            vertices, joints = patch_forward(body_model, patch, params)
            px, z, std = front_surface(vertices.numpy(), patch.faces, patch.surface, joints[:, HEAD].numpy(),
                                       head.position_m[rows].numpy(), head.ray_std_m[rows].numpy(), focal[rows],
                                       principal[rows])
            surface[0][rows], surface[1][rows], surface[2][rows] = px, z, std
        return outline, surface


def torso_vertex_ids(body_model: Any) -> np.ndarray:
    """(S,) int: the body model's vertices skinned mostly to the torso joints (TORSO_JOINTS)."""
    owner = np.argmax(np.asarray(body_model.lbs_weights), axis=1)
    return np.flatnonzero(np.isin(owner, TORSO_JOINTS))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, V, 3) unit area-weighted vertex normals of meshes (N, V, 3) with triangles (F, 3) (outward for the
    body model's counter-clockwise faces): `kinematics.surface.vertex_normals` on numpy arrays."""
    return surface_vertex_normals(torch.from_numpy(vertices), faces).numpy()


def front_surface(vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray, model_head: np.ndarray,
                  head_position: np.ndarray, head_ray_std: np.ndarray, focal: np.ndarray, principal: np.ndarray,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera-facing part of a body surface, at the depth the face gives the head.

    vertices (N, V, 3) m camera frame (the aligned body), faces (F, 3), ids (S,) the surface's vertices,
    model_head (N, 3) m the body's head joint, head_position (N, 3) m and head_ray_std (N,) m the face's
    estimate, focal, principal (N, 2) px. The body is scaled about the camera centre by k = face depth / body head
    depth (its image does not change); each vertex's std is the head's relative std times its depth. Returns
    (pixels (N, S, 2), depths (N, S) (NaN where the vertex faces away), stds (N, S))."""
    k = head_position[:, 2] / model_head[:, 2]
    v = vertices[:, ids] * k[:, None, None]
    facing = (vertex_normals(vertices, faces)[:, ids] * v).sum(-1) < 0
    px = focal[:, None] * v[..., :2] / v[..., 2:] + principal[:, None]
    z = np.where(facing, v[..., 2], np.nan)
    return px, z, head_ray_std[:, None] / head_position[:, 2:3] * v[..., 2]


def fitted_surface(est: DepthEstimate | None, focal: np.ndarray, principal: np.ndarray,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(pixels (N, K, 2), depths (N, K), ray stds (N, K)) of a fit's points, or None."""
    if est is None:
        return None
    pts = est.points_m.numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        px = focal[:, None] * pts[..., :2] / pts[..., 2:] + principal[:, None]
    return px, pts[..., 2], est.points_ray_std_m.numpy()


def finger_contact(overlap: np.ndarray | None, tip_px: np.ndarray, tip_z: np.ndarray, tip_std: np.ndarray,
           surface: tuple[np.ndarray, np.ndarray, np.ndarray] | None, slack: float, cfg: DepthConfig,
           shared_size: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(touching (N,) bool, the deciding gap (N,) m, its std (N,) m) of the finger landmarks (N, Q) against one surface:
    the touching tip nearest to the surface where one touches, else the overlapping tip nearest to touching.

    The gap's std: both fits' own (along their rays) and the metric sizes' error (`[depth] size_std`). The face
    and the torso have sizes of their own, each off independently of the hand's: size_std x each depth. With
    shared_size (the surface is the other hand: one shape for both hands) one size error scales both depths by
    the same factor, which moves the gap by size_std x the gap, not by either depth."""
    n = len(tip_z)
    if overlap is None or surface is None:
        return np.zeros(n, bool), np.full(n, np.nan), np.full(n, np.nan)
    # Only frames where a landmark overlaps the surface in the image can touch it (nearest_gap is NaN elsewhere).
    rows = overlap.any(-1)
    depth, std = np.full(tip_z.shape, np.nan), np.full(tip_z.shape, np.nan)
    if rows.any():
        depth[rows], std[rows] = contact.surface_depth_at(tip_px[rows], *(a[rows] for a in surface),
                                                          neighbours=cfg.surface_neighbours)
    gap = tip_z - depth
    size = (cfg.size_std * gap) ** 2 if shared_size else (cfg.size_std * tip_z) ** 2 + (cfg.size_std * depth) ** 2
    gap_std = np.sqrt(tip_std ** 2 + std ** 2 + size)
    touch = overlap & contact.touching(gap, gap_std, slack, cfg.contact_z_score, cfg.resolved_gap_m)
    g_touch, s_touch = contact.nearest_gap(touch, gap, gap_std)
    g_any, s_any = contact.nearest_gap(overlap, gap, gap_std)
    touching = touch.any(-1)
    return touching, np.where(touching, g_touch, g_any), np.where(touching, s_touch, s_any)


def _side_columns(side: str, hand: tuple[DepthEstimate, np.ndarray] | None, n: int) -> dict[str, np.ndarray]:
    """The hand_depth columns of one hand (NaN without an estimate); contact columns are set by the caller."""
    p = f"{side}_hand"
    if hand is None:
        nan = lambda *shape: np.full((n, *shape), np.nan, np.float32)  # noqa: E731
        return {f"{p}_position_m": nan(3), f"{p}_position_cov_m2": nan(3, 3), f"{p}_ray_std_m": nan(),
                f"{p}_orient": nan(3), f"{p}_depth_m": nan(), f"{p}_size_px": nan(), f"{p}_reprojection_px": nan()}
    est = hand[0]
    orient = rotmat_to_rotvec(torch.nan_to_num(est.rotmats)).numpy()
    orient[~est.valid.numpy()] = np.nan
    size = est.size_px.numpy()
    return {f"{p}_position_m": est.position_m.numpy().astype(np.float32),
            f"{p}_position_cov_m2": est.position_cov_m2.numpy().astype(np.float32),
            f"{p}_ray_std_m": est.ray_std_m.numpy().astype(np.float32), f"{p}_orient": orient.astype(np.float32),
            f"{p}_depth_m": est.centroid_depth_m.numpy().astype(np.float32),
            f"{p}_size_px": np.where(est.valid.numpy(), size, np.nan).astype(np.float32),
            f"{p}_reprojection_px": est.rms_px.numpy().astype(np.float32)}


def _head_columns(head: DepthEstimate | None, n: int) -> dict[str, np.ndarray]:
    if head is None:
        nan = lambda *shape: np.full((n, *shape), np.nan, np.float32)  # noqa: E731
        return {"head_position_m": nan(3), "head_position_cov_m2": nan(3, 3), "head_ray_std_m": nan(),
                "face_depth_m": nan(), "face_size_px": nan(), "face_reprojection_px": nan()}
    valid = head.valid.numpy()
    return {"head_position_m": head.position_m.numpy().astype(np.float32),
            "head_position_cov_m2": head.position_cov_m2.numpy().astype(np.float32),
            "head_ray_std_m": head.ray_std_m.numpy().astype(np.float32),
            "face_depth_m": head.centroid_depth_m.numpy().astype(np.float32),
            "face_size_px": np.where(valid, head.size_px.numpy(), np.nan).astype(np.float32),
            "face_reprojection_px": head.rms_px.numpy().astype(np.float32)}


#: Apart from each other by this much (m) along x, the frames' points share one KD-tree (`nearest_each_other`): far
#: beyond any distance within a frame (a body is a few metres across), so a point's nearest neighbour and its
#: neighbours within reach are always in its own frame.
FRAME_SPACING_M = 100.0


def nearest_each_other(vertices: np.ndarray, hand_ids: np.ndarray, cand_ids: np.ndarray, cand_on: np.ndarray,
                       max_surface: int, max_hand: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Per frame, the candidate surface vertices within PENETRATION_REACH_M of the hand (the max_surface nearest
    to it), and the hand's vertices nearest those (the max_hand nearest), for every frame at once: one KD-tree over
    all frames' points, the frames FRAME_SPACING_M apart.

    vertices (R, V, 3) m; hand_ids (H,) and cand_ids (C,) vertex indices; cand_on (R, C) bool, the candidates that
    count per frame. Returns (frames (F,) of the R that have a sample, surface ids (F, max_surface), their
    validity (F, max_surface) bool, hand ids (F, max_hand), validity (F, max_hand)), ids padded with 0 where
    invalid, nearest first; None where no frame has a sample."""
    from scipy.spatial import cKDTree

    r = len(vertices)
    shift = np.zeros((r, 1, 3))
    shift[:, 0, 0] = FRAME_SPACING_M * np.arange(r)
    hand = (vertices[:, hand_ids] + shift).reshape(-1, 3)                                   # (R H, 3)
    # A candidate within reach of a hand vertex lies within reach of the ball about the hand's centroid that holds
    # the hand: only those go to the tree (an exact screen, and most of the candidates fail it).
    hand_frames = vertices[:, hand_ids]
    centre = hand_frames.mean(1)                                                           # (R, 3)
    ball = np.linalg.norm(hand_frames - centre[:, None], axis=-1).max(1) + PENETRATION_REACH_M
    cand_on = cand_on & (np.linalg.norm(vertices[:, cand_ids] - centre[:, None], axis=-1) <= ball[:, None])
    c_frame, c_index = np.nonzero(cand_on)
    if not len(c_frame):
        return None
    c_points = vertices[c_frame, cand_ids[c_index]] + shift[c_frame, 0]
    dist = cKDTree(hand).query(c_points, distance_upper_bound=PENETRATION_REACH_M)[0]
    within = np.isfinite(dist)
    if not within.any():
        return None
    s_frame, s_rank, s_order = _nearest_per_frame(c_frame[within], dist[within], max_surface)
    frames, s_row = np.unique(s_frame, return_inverse=True)
    s_ids = np.zeros((len(frames), max_surface), np.int64)
    s_valid = np.zeros((len(frames), max_surface), bool)
    s_ids[s_row, s_rank] = cand_ids[c_index[within]][s_order]
    s_valid[s_row, s_rank] = True
    # The hand's vertices nearest the chosen samples, in the frames that have them.
    samples = vertices[frames[s_row], s_ids[s_row, s_rank]] + shift[frames[s_row], 0]
    h = len(hand_ids)
    h_frame = np.repeat(frames, h)
    h_dist = cKDTree(samples).query(hand.reshape(r, h, 3)[frames].reshape(-1, 3))[0]
    h_frame_row = np.repeat(np.arange(len(frames)), h)
    _, h_rank, h_order = _nearest_per_frame(h_frame, h_dist, max_hand)
    h_ids = np.zeros((len(frames), max_hand), np.int64)
    h_valid = np.zeros((len(frames), max_hand), bool)
    h_ids[h_frame_row[h_order], h_rank] = np.tile(hand_ids, len(frames))[h_order]
    h_valid[h_frame_row[h_order], h_rank] = True
    return frames, s_ids, s_valid, h_ids, h_valid


def _nearest_per_frame(frame: np.ndarray, dist: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of points (frame (M,), dist (M,)), the `keep` nearest of each frame: (their frames, their rank within the
    frame, nearest first, and their indices into the M), in that order."""
    order = np.lexsort((dist, frame))
    f = frame[order]
    start = np.r_[True, f[1:] != f[:-1]]
    first = np.maximum.accumulate(np.where(start, np.arange(len(f)), 0))
    rank = np.arange(len(f)) - first
    kept = rank < keep
    return f[kept], rank[kept], order[kept]


def surface_samples(body_model: Any, params: dict[str, np.ndarray], joints: np.ndarray, hand_depth: pa.Table | None,
                    focal: np.ndarray | None, principal: np.ndarray | None, radius_m: float, z_score: float,
                    ) -> tuple[ContactSurfaces | None, PenetrationSamples | None]:
    """(the contact samples (`touching_surfaces`), the non-penetration samples (`penetration_surfaces`)) of the
    avatar `params`, each None where no frame has one, from one posing of the hands', head's and torso's mesh
    patch (`kinematics.mesh_patch.parts_patch`) on the frames either needs: those the hand_depth table classifies
    as touching and those where a hand's joints come within PENETRATION_REACH_M of a part's (`near_parts`).

    params: SMPL-X parameters in the table layout (N rows, transl (N, 3) m camera frame included; see
    `kinematics.mesh_patch.patch_forward`); joints (N, 55, 3) m camera frame: its posed joints with transl;
    hand_depth: the depth operator's table (N rows in the same order), or None (no contact samples); focal,
    principal (N, 2) px the camera (needed with a hand_depth table); radius_m: `[depth] finger_radius_m` (the
    contact's radius and the penetration depth's std); z_score: `[depth] contact_z_score`."""
    parts = parts_patch(body_model)
    near = near_parts(joints, parts.radius_m, PENETRATION_REACH_M)
    touching = np.zeros(0, np.int64) if hand_depth is None else touching_frames(hand_depth)
    posed = pose_frames(body_model, parts.mesh, params, np.union1d(touching, np.flatnonzero(near.any((1, 2)))))
    transl = np.asarray(params["transl"], np.float64).reshape(len(joints), 3)
    contact = None if hand_depth is None else touching_surfaces(parts, posed, transl, hand_depth, focal, principal,
                                                                radius_m, z_score)
    shift = None
    if contact is not None:
        # A touching hand is searched for where its contact takes it: a hand seen 15 cm in front of the chin ends
        # at the chin, next to the neck and chest, which it was nowhere near where the fit starts.
        shift = contact_shift(contact, joints[:, (L_WRIST, R_WRIST)], transl)
        moved = np.array(joints, np.float64, copy=True)
        for k, side in enumerate(SIDES):
            moved[:, list(PART_JOINTS[f"{side}_hand"])] += shift[:, k, None]
        near_moved = near_parts(moved, parts.radius_m, PENETRATION_REACH_M) & (shift != 0).any((1, 2))[:, None, None]
        return contact, penetration_surfaces(parts, posed, near, transl, radius_m, contact, (shift, near_moved))
    return contact, penetration_surfaces(parts, posed, near, transl, radius_m, contact)


def contact_shift(contact: ContactSurfaces, wrists: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """(N, 2, 3) m: per frame and side, the move of the hand that closes its contact's gap (`seen_over_gap`) along
    the gap's gradient, the hand taken as rigid; 0 where the side touches nothing. wrists (N, 2, 3) m and transl
    (N, 3) m camera frame: the avatar's wrists and root (the contact samples' anchors)."""
    anchor = np.where((contact.anchor == ANCHOR_OTHER_WRIST)[..., None], wrists[:, ::-1], transl[:, None])
    gap, direction = seen_over_gap(torch.from_numpy(wrists[:, :, None] + contact.hand_points),
                                   torch.from_numpy(anchor[:, :, None] + contact.surface_points), contact.radius_m)
    gap, direction = gap.numpy(), direction.numpy()
    norm2 = (direction * direction).sum(-1)
    use = np.isfinite(gap) & np.isfinite(contact.gap_std_m) & (norm2 > 0)
    return np.where(use[..., None], -np.nan_to_num(gap)[..., None] * direction / np.where(use, norm2, 1.0)[..., None],
                    0.0)


def penetration_surfaces(parts: PartsPatch, posed: PosedPatch, near: np.ndarray, transl: np.ndarray, std_m: float,
                         contact: ContactSurfaces | None = None,
                         moved: tuple[np.ndarray, np.ndarray] | None = None) -> PenetrationSamples | None:
    """The non-penetration samples (`PenetrationSamples`) of an avatar: per frame and side the hand's vertices and
    the head's, torso's and other hand's within PENETRATION_REACH_M of each other, on the frames where a hand's
    joints come that near a part's; on contact frames the contact's samples too. None where no frame has a sample.

    parts: the body model's `parts_patch`; posed: it posed on (at least) every frame where near has a part; near
    (N, 2, 3) bool: `near_parts` of the avatar's joints; transl (N, 3) m camera frame: its root translations (the
    head's and torso's samples are offsets from them); std_m: `[depth] finger_radius_m`. moved: (hand_shift
    (N, 2, 3) m, near (N, 2, 3) bool) or None: samples also with each hand moved by hand_shift (`contact_shift`:
    where a contact takes it), on the frames where that near has a part, in the places of the farther half of
    the starting ones. The samples are offsets from what they move with, so a move changes which vertices are
    paired, not the offsets; a fit that stops short of the move still has the nearest pairs of where it started."""
    hp, sp = PENETRATION_HAND_POINTS, PENETRATION_SURFACE_POINTS
    found = _nearest_samples(parts, posed, near, transl, None, hp, sp)
    if moved is not None:
        # Where the moved hand has samples, they take the farther half of the starting ones' places: the same
        # sample budget per frame, so a fit's cost does not grow with the move.
        extra = _nearest_samples(parts, posed, moved[1], transl, moved[0], hp - hp // 2, sp - sp // 2)
        use = np.isfinite(extra[0]).all(-1).any(-1) & np.isfinite(extra[1]).all(-1).any(-1)       # (N, 2)
        for a, b, keep in zip(found, extra, (hp // 2, sp // 2, sp // 2, sp // 2)):
            a[use, keep:] = b[use]
    sets = [found]
    if contact is not None and contact.surface_normals is not None:
        sets.append((contact.hand_points, contact.surface_points, contact.surface_normals,
                     np.broadcast_to((contact.anchor == ANCHOR_OTHER_WRIST)[..., None],
                                     contact.surface_points.shape[:3])))
    samples = PenetrationSamples(*(np.concatenate([part[i] for part in sets], 2) for i in range(4)), float(std_m))
    if not (np.isfinite(samples.hand_points).all(-1).any(-1) & np.isfinite(samples.surface_points).all(-1)
            .any(-1)).any():
        return None
    return samples


def _nearest_samples(parts: PartsPatch, posed: PosedPatch, near: np.ndarray, transl: np.ndarray,
                     hand_shift: np.ndarray | None, hp: int, sp: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(hand (N, 2, hp, 3), surface (N, 2, sp, 3), normals (same), other (N, 2, sp) bool) of
    `penetration_surfaces`, NaN where absent, nearest first: the hp hand and sp part vertices nearest each other
    with each hand moved by hand_shift (N, 2, 3) m (None: where it is)."""
    local = parts.local
    n = len(near)
    hand = np.full((n, 2, hp, 3), np.nan)
    surface, normals = np.full((n, 2, sp, 3), np.nan), np.full((n, 2, sp, 3), np.nan)
    other = np.zeros((n, 2, sp), bool)
    rows = np.flatnonzero(near.any((1, 2)))
    if not rows.size:
        return hand, surface, normals, other
    at = posed.at(rows)
    verts_t, verts, posed_joints = at.vertices, at.vertices.numpy(), at.joints.numpy()
    wrists = posed_joints[:, (L_WRIST, R_WRIST)]                                             # (R, 2, 3)
    search = verts
    if hand_shift is not None:
        search = verts.copy()
        for k, side in enumerate(SIDES):
            search[:, local[f"{side}_hand"]] += hand_shift[rows, k, None]
    for k, side in enumerate(SIDES):  # the two sides; every frame of a side at once
        other_hand = f"{SIDES[1 - k]}_hand"
        part_names = ("head", "torso", other_hand)
        cand = np.concatenate([local[p] for p in part_names])                               # (C,)
        cand_part = np.concatenate([np.full(len(local[p]), j) for j, p in enumerate(part_names)])
        found = nearest_each_other(search, local[f"{side}_hand"], cand, near[rows, k][:, cand_part], sp, hp)
        if found is None:
            continue
        frame, s_ids, s_valid, h_ids, h_valid = found
        at_rows = rows[frame]
        on_other = np.isin(s_ids, local[other_hand]) & s_valid
        anchor = np.where(on_other[..., None], wrists[frame, 1 - k][:, None], transl[at_rows][:, None])
        pick = lambda a, ids: np.take_along_axis(a[frame], ids[..., None], 1)  # noqa: E731
        hand[at_rows, k] = np.where(h_valid[..., None], pick(verts, h_ids) - wrists[frame, k][:, None], np.nan)
        surface[at_rows, k] = np.where(s_valid[..., None], pick(verts, s_ids) - anchor, np.nan)
        nrm = vertex_normals_at(verts_t[frame], parts.mesh.faces, parts.incident, s_ids).numpy()
        normals[at_rows, k] = np.where(s_valid[..., None], nrm, np.nan)
        other[at_rows, k] = on_other
    return hand, surface, normals, other
