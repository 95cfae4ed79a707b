"""3D evidence of the fits: the depth operator's hand and head positions as whitened targets along their viewing
rays, and the contact surfaces a touching hand is brought to (docs/depth_and_contact.md, part 2).

Ray targets. The `hand_depth` table's positions p (camera frame, m) were solved with the focal length f_0; under
the fit's own focal length f = k f_0 the point seen at the same pixel lies at D p, D = diag(1, 1, k). A target
enters a fit as the whitened residual along its ray,

    r = (x - D p) . u / s,     u = D p / |D p|,     s^2 = (k ray_std)^2 + (size_std z)^2,

with x the avatar's wrist joint, ray_std the table's standard deviation along the ray and size_std x depth the
error of the metric model's size, which no residual of the depth fit shows (`[depth] size_std`, one source).
Across the ray the table says what the 2D rows already say, so only the component along it counts. Where the
frame has a head estimate the target is taken relative to the head instead (`wrist_targets`): the depth ratio,
which does not depend on the focal length. r is in standard deviations, with no weight of its own; each fit
takes it at the exchange its 2D rows make (one standard deviation costs what one pixel does).

Contact. Where the table classifies a hand as touching (`face`, `hand`, `body`), the hand is brought onto the
surface it is seen over (the head, the other hand, the torso): the residual is the depth gap, along the viewing
ray of the hand's point nearest to touching, between that point and the surface point seen behind it
(`seen_over_gap`), over the SURFACES' standard deviation, `[depth] finger_radius_m`. The depth operator's test
(the gap within `contact_z_score` gap standard deviations plus a finger radius) decides whether the hand
touches; given that it does, the gap is 0 up to how well the two meshes model the skin (a finger's radius),
whatever the decision's evidence weighed. The table's `*_contact_gap_std_m` gates the row and sets its robust
core (`charbonnier`): quadratic while the avatar's gap is within the decision's tolerance, `[depth]
contact_z_score` gap standard deviations plus a finger radius (a gap the evidence could have called a touch),
linear beyond it (a bounded force: a gap that the evidence would have called "in front" means the samples or
the class are wrong, and such a row must not tear the arm off its 2D evidence). Along the ray only, as the
depth evidence it comes from: where the hand is in the image is the 2D rows' to say. The gap is signed, so the
same row pushes the touching point back out where it went in. Both surfaces are sampled by mesh vertices, so
the touch is at gap 0 (the finger's radius is in the mesh; the same radius is the reach across the ray within
which a hand point counts as seen over the surface).

Non-penetration. On every frame, each sampled hand vertex inside the head, the torso or the other hand costs
relu(-d)^2 / sigma^2, d its signed distance from the nearest surface sample along that sample's normal
(`penetration_depths`, the sign test of `kinematics.surface.signed_distances`), sigma = `[depth]
finger_radius_m` (how well the meshes model the skin, as for the contact). The samples
are the hand's vertices and the parts' vertices within PENETRATION_REACH_M of each other on the avatar where the
fit starts (and, on contact frames, the contact's samples and the vertices nearest each other with the hand moved
where the contact takes it: `operators.depth.contact_shift`), found only on the
frames where a hand's joints come within reach of a part's (`near_parts`), so the mesh is posed only there
(`operators.depth.penetration_surfaces`). Both samples come from one posing of the hands', head's and torso's
mesh patch on the frames that need either (`kinematics.mesh_patch`, `operators.depth.surface_samples`).
The samples are offsets from the point they move with in the fits (the hand's from its wrist, whose global
rotation the fits keep; the head's and torso's from the root; the other hand's from its wrist), fixed per frame.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.mesh_patch import PartsPatch, PosedPatch
from tamaththul3d.kinematics.skeleton import L_WRIST, R_WRIST
from tamaththul3d.kinematics.surface import PART_JOINTS, vertex_normals
from tamaththul3d.schemas.hand_depth import CONTACT_CLASSES

from .indices import SIDES
from .temporal import flagged_runs

#: Contact surfaces of `ContactSurfaces.anchor`: what a surface's sample moves with.
ANCHOR_ROOT, ANCHOR_OTHER_WRIST = 0, 1


@dataclass(frozen=True)
class DepthTargets:
    """The depth operator's estimates for the fits, per frame (N) and side (left, right).

    hand_position_m (N, 2, 3) and head_position_m (N, 3) m camera frame at the focal length focal_px (N,) they were
    solved with; hand_ray_std_m (N, 2), head_ray_std_m (N,) m along their rays; NaN where there is no estimate.
    head_offset_m (N, 3) m: the avatar's head joint minus its root translation (camera frame; the arm fit moves the
    head rigidly with the root). size_std: `[depth] size_std`. contact: the touching hands' surfaces, or None;
    weight (N,): a frame's share of the evidence (1; the arm fit's shape pass lets a frame stand for several)."""
    hand_position_m: np.ndarray
    hand_ray_std_m: np.ndarray
    head_position_m: np.ndarray
    head_ray_std_m: np.ndarray
    head_offset_m: np.ndarray
    focal_px: np.ndarray
    size_std: float
    contact: ContactSurfaces | None = None
    weight: np.ndarray | None = None
    penetration: PenetrationSamples | None = None

    def take(self, rows: np.ndarray) -> DepthTargets:
        """The targets of frames `rows` (an index array)."""
        return DepthTargets(self.hand_position_m[rows], self.hand_ray_std_m[rows], self.head_position_m[rows],
                            self.head_ray_std_m[rows], self.head_offset_m[rows], self.focal_px[rows], self.size_std,
                            None if self.contact is None else self.contact.take(rows),
                            None if self.weight is None else self.weight[rows],
                            None if self.penetration is None else self.penetration.take(rows))

    def weighted(self, weight: np.ndarray) -> DepthTargets:
        """The same targets with each frame standing for `weight` (N,) frames."""
        return replace(self, weight=np.asarray(weight, np.float64))

    def without_surfaces(self) -> DepthTargets:
        """The ray targets alone: no contact and no non-penetration rows (the arm fit's shape pass)."""
        return replace(self, contact=None, penetration=None)


@dataclass(frozen=True)
class ContactSurfaces:
    """Per frame and side (N, 2): the touching hand's sample points hand_points (N, 2, P, 3), offsets from its
    own wrist; the touched surface's sample surface_points (N, 2, S, 3), offsets from its anchor (N, 2)
    (ANCHOR_ROOT: head or torso; ANCHOR_OTHER_WRIST: the other hand), and their unit normals surface_normals
    (N, 2, S, 3); gap_std_m (N, 2) the decision's gap standard deviation (finite: the hand touches; NaN: it
    touches nothing); radius_m: the finger radius, the row's standard deviation and reach (`seen_over_gap`);
    tolerance_m (N, 2): the largest gap the decision calls a touch (z-score x gap std + radius), the row's robust
    core. Camera frame, m."""
    hand_points: np.ndarray
    surface_points: np.ndarray
    anchor: np.ndarray
    gap_std_m: np.ndarray
    radius_m: float
    surface_normals: np.ndarray | None = None
    tolerance_m: np.ndarray | None = None

    def take(self, rows: np.ndarray) -> ContactSurfaces:
        return ContactSurfaces(self.hand_points[rows], self.surface_points[rows], self.anchor[rows],
                               self.gap_std_m[rows], self.radius_m,
                               None if self.surface_normals is None else self.surface_normals[rows],
                               None if self.tolerance_m is None else self.tolerance_m[rows])


@dataclass(frozen=True)
class PenetrationSamples:
    """Per frame and side (N, 2): the hand's sample vertices hand_points (N, 2, P, 3), offsets from its own
    wrist; the surfaces it may enter, surface_points (N, 2, S, 3) offsets from their anchor (the root for the
    head and torso, the other wrist where other (N, 2, S) is True) with unit outward normals surface_normals
    (N, 2, S, 3); NaN where absent. std_m: the penetration depth's standard deviation (`[depth]
    finger_radius_m`). Camera frame, m."""
    hand_points: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray
    other: np.ndarray
    std_m: float

    def take(self, rows: np.ndarray) -> PenetrationSamples:
        return PenetrationSamples(self.hand_points[rows], self.surface_points[rows], self.surface_normals[rows],
                                  self.other[rows], self.std_m)


def read_depth_targets(hand_depth: pa.Table, head_offset_m: np.ndarray, size_std: float,
                       contact: ContactSurfaces | None = None,
                       penetration: PenetrationSamples | None = None) -> DepthTargets:
    """`DepthTargets` from a hand_depth table (rows in the fit's order; schemas/hand_depth.py)."""
    col = lambda name: schemas.column_to_numpy(hand_depth, name, np.float64)                   # noqa: E731
    return DepthTargets(np.stack([col(f"{s}_hand_position_m") for s in SIDES], axis=1),
                        np.stack([col(f"{s}_hand_ray_std_m") for s in SIDES], axis=1),
                        col("head_position_m"), col("head_ray_std_m"), np.asarray(head_offset_m, np.float64),
                        col("camera_focal_px")[:, 0], float(size_std), contact, None, penetration)


def touch_episodes(touching: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """(m,) int64: each frame's touch episode, -1 outside any: a maximal run of consecutive frames of one video on
    which a hand touches something (the depth operator's contact classes, its held touches included: operators/
    contact.py `held_touches`).

    touching: (m, 2) bool per frame and side; groups: (m,) int64 video of each frame; frames in video and frame
    order."""
    return torch.from_numpy(flagged_runs(touching.any(-1).numpy(), groups.numpy()))


def contact_codes(hand_depth: pa.Table) -> np.ndarray:
    """(N, 2) int: each side's contact class, an index into CONTACT_CLASSES (0: none)."""
    out = np.zeros((hand_depth.num_rows, 2), np.int64)
    for k, side in enumerate(SIDES):
        names = np.asarray(hand_depth.column(f"{side}_hand_contact").to_numpy(zero_copy_only=False), object)
        for code, name in enumerate(CONTACT_CLASSES):
            out[names == name, k] = code
    return out


def ray_targets(position_m: torch.Tensor, ray_std_m: torch.Tensor, focal0_px: torch.Tensor, focal_px: torch.Tensor,
                size_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (..., 3) m, row (..., 3) 1/m): the table's position D p at the fit's focal length and u / s, so that
    the whitened residual of a point x is (x - target) . row (module docstring). position_m (..., 3), ray_std_m
    (...) at focal0_px (...); focal_px (...) the fit's. Both 0 where the estimate is missing (no term)."""
    k = focal_px / focal0_px
    target = torch.cat((position_m[..., :2], (k * position_m[..., 2])[..., None]), dim=-1)
    std2 = (k * ray_std_m) ** 2 + (size_std * target[..., 2]) ** 2
    ok = torch.isfinite(target).all(-1) & torch.isfinite(std2) & (std2 > 0) & (target[..., 2] > 0)
    target = torch.where(ok[..., None], target, torch.zeros((), dtype=target.dtype))
    norm = torch.linalg.vector_norm(target, dim=-1, keepdim=True).clamp_min(1e-9)
    row = torch.where(ok[..., None], target / norm / torch.sqrt(torch.where(ok, std2, 1.0))[..., None],
                      torch.zeros((), dtype=target.dtype))
    return target, row


def head_depth_targets(head_m: torch.Tensor, head_ray_std_m: torch.Tensor, table_focal_px: torch.Tensor,
                       start_log_depth_per_focal: torch.Tensor, weight: torch.Tensor, groups: torch.Tensor,
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (m,), inverse std (m,)): where the face puts the avatar's head in depth, frame by frame, as
    log(z_head / f) (z_head the head joint's depth, f the fit's focal length); 0 and 0 where a frame has no head
    estimate.

    The face's 2D size says the head's depth at the table's focal length f_t up to its metric size, which is the
    same on every frame of a video: log(z_face / f_t) + log c_v. The size factor c_v is not known (its error is
    `[depth] size_std`); it is the one value per video that puts the targets' weighted mean where the fit starts,
    so the targets move the avatar's head from frame to frame as the face moves, and the video's depth level
    stays the torso's. The standard deviation is the face fit's own, relative (ray_std / depth): the size
    factor, its only other error, is the per-video c_v. Each target is invariant to the focal length: the image
    of a head at depth z under f is the image of the head at k z under k f.
    head_m (m, 3) m and head_ray_std_m (m,) m: the table's head, solved at table_focal_px (m,) px, NaN where
    none; start_log_depth_per_focal (m,): log(z_head / f) of the fit's starting state; weight (m,): a frame's
    share of the evidence; groups (m,) int64: the frames' videos."""
    z = head_m[..., 2]
    ok = torch.isfinite(z) & (z > 0) & torch.isfinite(head_ray_std_m) & (head_ray_std_m > 0) \
        & torch.isfinite(start_log_depth_per_focal) & (weight > 0)
    zero = torch.zeros((), dtype=z.dtype)
    seen = torch.where(ok, torch.log(torch.where(ok, z, 1.0) / table_focal_px), zero)
    inv_std = torch.where(ok, torch.where(ok, z, 1.0) / torch.where(ok, head_ray_std_m, 1.0), zero)
    w = torch.where(ok, weight, zero) * inv_std ** 2
    num_groups = int(groups.max()) + 1 if len(groups) else 0
    total = torch.zeros(num_groups, dtype=z.dtype).index_add_(0, groups, w)
    level = torch.zeros(num_groups, dtype=z.dtype).index_add_(
        0, groups, w * torch.where(ok, start_log_depth_per_focal - seen, zero)) / total.clamp_min(1e-30)
    return torch.where(ok, seen + level[groups], zero), inv_std


def wrist_targets(hand_m: torch.Tensor, hand_ray_std_m: torch.Tensor, head_m: torch.Tensor,
                  head_ray_std_m: torch.Tensor, avatar_head_depth_m: torch.Tensor, focal0_px: torch.Tensor,
                  focal_px: torch.Tensor, size_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(target (..., 3) m, row (..., 3) 1/m): the wrists' ray targets relative to the head where the frame has a
    head estimate, else at the fit's focal length (`ray_targets`).

    Relative to the head: the hand's and the face's depths share the focal length and the scene's scale, so their
    ratio is what the image measures best; the table's hand position scaled about the camera centre by the
    avatar's head depth over the table's head depth, c = z_avatar / z_head (which leaves its pixel where it is),
    is the target, and s^2 = (c ray_std)^2 + (z' head_ray_std / z_head)^2 + 2 (size_std z')^2 (the hand's and the
    face's metric sizes each off by size_std). The avatar's head then keeps the depth its torso's 2D size gives it
    and the arms reach to where the image puts the hands relative to it.
    hand_m (..., 3), hand_ray_std_m (...) at focal0_px; head_m (..., 3), head_ray_std_m (...) the table's head;
    avatar_head_depth_m (...) the avatar's head joint's depth; focal_px (...) the fit's; shapes broadcast."""
    absolute, abs_row = ray_targets(hand_m, hand_ray_std_m, focal0_px, focal_px, size_std)
    z_head = head_m[..., 2]
    scale = avatar_head_depth_m / z_head
    target = scale[..., None] * hand_m
    z = target[..., 2]
    std2 = (scale * hand_ray_std_m) ** 2 + (z * head_ray_std_m / z_head) ** 2 + 2.0 * (size_std * z) ** 2
    ok = (torch.isfinite(target).all(-1) & torch.isfinite(std2) & (std2 > 0) & (z > 0) & (z_head > 0)
          & torch.isfinite(avatar_head_depth_m))
    zero = torch.zeros((), dtype=target.dtype)
    norm = torch.linalg.vector_norm(torch.where(ok[..., None], target, zero), dim=-1, keepdim=True).clamp_min(1e-9)
    row = torch.where(ok[..., None], target / norm / torch.sqrt(torch.where(ok, std2, 1.0))[..., None], abs_row)
    return torch.where(ok[..., None], target, absolute), row


def seen_over_gap(hand: torch.Tensor, surface: torch.Tensor, radius_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(gap (...) m, direction (..., 3)): how far behind the hand's nearest-to-touching point the surface it is
    seen over lies, along that point's viewing ray, and the gap's derivative by that point (minus its ray, plus
    the turn of the ray: the surface point's offset across it over the point's distance).

    hand (..., P, 3), surface (..., S, 3) m camera frame (NaN: absent). Each hand point is seen over the surface
    point nearest its ray; its gap is that surface point's depth along the ray minus its own (> 0: the hand is in
    front). Of the hand points seen over the surface (one within radius_m of their ray; all of them where none
    is), the smallest gap decides: the point that touches first as the hand moves back, and whose penetration
    (gap < 0) the same row undoes. NaN (and a zero direction) where nothing is finite.

    Only the batch rows with a finite hand point and a finite surface point are computed (most frames touch
    nothing)."""
    batch = hand.shape[:-2]
    hand_rows, surface_rows = hand.reshape(-1, *hand.shape[-2:]), surface.reshape(-1, *surface.shape[-2:])
    active = torch.isfinite(hand_rows).all(-1).any(-1) & torch.isfinite(surface_rows).all(-1).any(-1)
    gap = torch.full((hand_rows.shape[0],), float("nan"), dtype=hand.dtype)
    direction = torch.zeros((hand_rows.shape[0], 3), dtype=hand.dtype)
    if bool(active.any()):
        gap[active], direction[active] = _gap_of_rows(hand_rows[active], surface_rows[active], radius_m)
    return gap.reshape(batch), direction.reshape(*batch, 3)


def _gap_of_rows(hand: torch.Tensor, surface: torch.Tensor, radius_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """`seen_over_gap` of rows hand (R, P, 3), surface (R, S, 3): (gap (R,), direction (R, 3))."""
    # Pair quantities by matrix products, without the (..., P, S, 3) differences: along = u . (s - h),
    # |s - h|^2 = |s|^2 + |h|^2 - 2 h . s, lateral^2 = |s - h|^2 - along^2 (clamped at 0 against rounding).
    u = hand / torch.linalg.vector_norm(hand, dim=-1, keepdim=True).clamp_min(1e-9)      # (..., P, 3)
    surface_t = surface.transpose(-1, -2)                                                # (..., 3, S)
    along = u @ surface_t - (u * hand).sum(-1, keepdim=True)                             # (..., P, S)
    dist2 = ((surface * surface).sum(-1)[..., None, :] + (hand * hand).sum(-1, keepdim=True)
             - 2.0 * (hand @ surface_t))
    lateral = torch.sqrt((dist2 - along * along).clamp_min(0.0))
    inf = torch.full((), float("inf"), dtype=hand.dtype)
    lateral = torch.where(torch.isfinite(lateral), lateral, inf)
    near = lateral.argmin(-1, keepdim=True)
    lat = torch.take_along_dim(lateral, near, -1)[..., 0]                               # (..., P)
    gap = torch.take_along_dim(along, near, -1)[..., 0]
    seen = lat <= radius_m
    candidates = torch.where(seen.any(-1, keepdim=True), seen, torch.isfinite(lat))
    score = torch.where(candidates & torch.isfinite(gap), gap, inf)
    best = score.argmin(-1, keepdim=True)
    out = torch.take_along_dim(score, best, -1)[..., 0]
    # d gap / d h for gap = u . (s - h), u = h / |h|: -u + (I - u u^T) (s - h) / |h| (the ray turns with h).
    u_best = torch.take_along_dim(u, best[..., None], -2)[..., 0, :]                      # (R, 3)
    h_best = torch.take_along_dim(hand, best[..., None], -2)[..., 0, :]
    s_best = torch.take_along_dim(surface, torch.take_along_dim(near, best[..., None], -2), -2)[..., 0, :]
    offset = s_best - h_best
    lateral_offset = offset - (offset * u_best).sum(-1, keepdim=True) * u_best
    direction = -u_best + lateral_offset / torch.linalg.vector_norm(h_best, dim=-1, keepdim=True).clamp_min(1e-9)
    out = torch.where(torch.isfinite(out), out, torch.full((), float("nan"), dtype=out.dtype))
    return out, torch.nan_to_num(direction)


#: Sample sizes of a contact (`contact_surfaces`): the hand's vertices seen nearest the touched surface in the
#: image and the touched surface's vertices seen nearest the hand. A cost bound (the pair search is P x S per
#: frame and iteration), not an accuracy one: the pair is re-chosen at every linearisation among them.
CONTACT_HAND_POINTS = 64
CONTACT_SURFACE_POINTS = 128


#: The surface each contact class touches, by its index into `CONTACT_CLASSES`: a part of
#: `kinematics.surface.PART_JOINTS`, or None for the other hand.
CONTACT_PARTS = {CONTACT_CLASSES.index("face"): "head", CONTACT_CLASSES.index("hand"): None,
                 CONTACT_CLASSES.index("body"): "torso"}


def contact_surfaces(vertices: np.ndarray, joints: np.ndarray, transl: np.ndarray, faces: np.ndarray,
                     part_ids: dict[str, np.ndarray], codes: np.ndarray, gap_std_m: np.ndarray, focal: np.ndarray,
                     principal: np.ndarray, wrist_joints: tuple[int, int], radius_m: float) -> ContactSurfaces:
    """The contact samples (`ContactSurfaces`) of frames whose hands touch something.

    vertices (N, V, 3), joints (N, 55, 3) m camera frame: the avatar's mesh (the whole mesh, or a patch of it that
    holds the parts and the triangles touching them: `kinematics.mesh_patch.parts_patch`) and joints; transl (N, 3)
    m camera frame its root translations (included in vertices and joints); faces (F, 3) the mesh's triangles and
    part_ids {head, torso, left_hand, right_hand: (K,) int} the parts' vertices, both as indices into vertices'
    V (`kinematics.surface.part_vertex_ids` for the whole mesh); codes (N, 2) int into CONTACT_CLASSES (none,
    face, hand, body); gap_std_m (N, 2) m the table's gap std; focal, principal (N, 2) px; wrist_joints: the left
    and right wrist joints' indices; radius_m: the finger radius (m). Frames and sides that touch nothing get NaN.
    The touched surface's sample keeps only vertices that face the camera (the side of it the hand is seen over),
    with their unit normals: the CONTACT_SURFACE_POINTS of them seen nearest the hand in the image (nearest
    first), and the hand's sample the CONTACT_HAND_POINTS hand vertices seen nearest them (`nearest_in_image`),
    for every frame of a side and surface at once."""
    n = len(vertices)
    hp, sp = CONTACT_HAND_POINTS, CONTACT_SURFACE_POINTS
    out = ContactSurfaces(np.full((n, 2, hp, 3), np.nan), np.full((n, 2, sp, 3), np.nan),
                          np.zeros((n, 2), np.int64), np.full((n, 2), np.nan), radius_m,
                          np.full((n, 2, sp, 3), np.nan))
    if n == 0:
        return out
    normals = vertex_normals(torch.from_numpy(np.asarray(vertices, np.float64)), faces).numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        pixels = focal[:, None] * vertices[..., :2] / vertices[..., 2:] + principal[:, None]          # (N, V, 2)
    for k, side in enumerate(SIDES):
        hand_ids = part_ids[f"{side}_hand"]
        for code, part in CONTACT_PARTS.items():
            rows = np.flatnonzero((codes[:, k] == code) & np.isfinite(gap_std_m[:, k]))
            if not rows.size:
                continue
            ids = part_ids[f"{SIDES[1 - k]}_hand"] if part is None else part_ids[part]
            v, nrm = vertices[rows][:, ids], normals[rows][:, ids]                                   # (R, C, 3)
            facing = np.ones(v.shape[:2], bool) if part is None else (nrm * v).sum(-1) < 0
            to_hand, to_surface = nearest_in_image(pixels[rows][:, hand_ids], pixels[rows][:, ids], facing)
            # Nearest first, ties in vertex order (stable sorts); the facing vertices before the others.
            s_order = np.lexsort((to_hand, ~facing), axis=-1)[:, :sp]                               # (R, <=S)
            h_order = np.argsort(to_surface, axis=-1, kind="stable")[:, :hp]                        # (R, <=P)
            s_valid = np.arange(s_order.shape[1]) < facing.sum(-1, keepdims=True)
            has = facing.any(-1)
            at, s_order, s_valid, h_order = rows[has], s_order[has], s_valid[has], h_order[has]
            anchor = joints[at, wrist_joints[1 - k]] if part is None else transl[at]                # (R', 3)
            take = lambda a, order: np.take_along_axis(a[has], order[..., None], 1)  # noqa: E731
            out.surface_points[at, k, :s_order.shape[1]] = np.where(s_valid[..., None],
                                                                    take(v, s_order) - anchor[:, None], np.nan)
            out.surface_normals[at, k, :s_order.shape[1]] = np.where(s_valid[..., None], take(nrm, s_order), np.nan)
            hand = vertices[at][:, hand_ids]
            out.hand_points[at, k, :h_order.shape[1]] = (np.take_along_axis(hand, h_order[..., None], 1)
                                                         - joints[at, wrist_joints[k]][:, None])
            out.anchor[at, k] = ANCHOR_ROOT if part is not None else ANCHOR_OTHER_WRIST
            out.gap_std_m[at, k] = gap_std_m[at, k]
    return out


def nearest_in_image(hand_px: np.ndarray, surface_px: np.ndarray, surface_on: np.ndarray,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(to_hand (R, C), to_surface (R, H)) px, per frame: each counted surface point's image distance to the
    nearest finite hand point, and each hand point's to the nearest finite counted surface point; inf for a
    non-finite or uncounted point, or where the frame's other set has none. hand_px (R, H, 2), surface_px (R, C, 2)
    px; surface_on (R, C) bool the surface points that count.

    Every frame at once: one KD-tree per direction over all frames' points, each frame's lifted to its own plane
    (a third coordinate: the frame's index times a spacing, a power of two beyond four times the points' extent),
    so that the neighbours within half the spacing of a point are those of its own frame; a frame's points share
    their third coordinate exactly, so their distances are those of the 2D points, bit for bit. KD-trees, so the
    H x C distances are never formed."""
    from scipy.spatial import cKDTree

    r = len(hand_px)
    hand_ok = np.isfinite(hand_px).all(-1)
    surface_ok = np.isfinite(surface_px).all(-1) & surface_on
    finite = np.concatenate([hand_px[hand_ok], surface_px[surface_ok]])
    to_hand, to_surface = np.full(surface_ok.shape, np.inf), np.full(hand_ok.shape, np.inf)
    if not hand_ok.any() or not surface_ok.any():
        return to_hand, to_surface
    extent = float(np.ptp(finite, axis=0).max())
    spacing = 2.0 ** np.ceil(np.log2(4.0 * extent + 4.0))
    plane = spacing * np.arange(r, dtype=np.float64)

    def lifted(px: np.ndarray, ok: np.ndarray) -> np.ndarray:
        return np.concatenate([px[ok], np.broadcast_to(plane[:, None], ok.shape)[ok][:, None]], -1)

    hand_points, surface_points = lifted(hand_px, hand_ok), lifted(surface_px, surface_ok)
    # Sliding-midpoint trees (not median-balanced): the frames' planes split first, each frame's points then as in
    # a 2D tree of its own.
    tree = lambda points: cKDTree(points, balanced_tree=False)  # noqa: E731
    to_hand[surface_ok] = tree(hand_points).query(surface_points, distance_upper_bound=spacing / 2)[0]
    to_surface[hand_ok] = tree(surface_points).query(hand_points, distance_upper_bound=spacing / 2)[0]
    return to_hand, to_surface


def touching_frames(hand_depth: pa.Table) -> np.ndarray:
    """(T,) int64 sorted: the rows of the hand_depth table where a hand touches something (a contact class other
    than none, with a finite gap std)."""
    codes, gap_std = contact_codes(hand_depth), _gap_stds(hand_depth)
    return np.flatnonzero(((codes > 0) & np.isfinite(gap_std)).any(1))


def _gap_stds(hand_depth: pa.Table) -> np.ndarray:
    """(N, 2) m: each side's `*_contact_gap_std_m`."""
    return np.stack([schemas.column_to_numpy(hand_depth, f"{s}_contact_gap_std_m", np.float64) for s in SIDES], 1)


def touching_surfaces(parts: PartsPatch, posed: PosedPatch, transl: np.ndarray, hand_depth: pa.Table,
                      focal: np.ndarray, principal: np.ndarray, radius_m: float, z_score: float,
                      ) -> ContactSurfaces | None:
    """`contact_surfaces` of an avatar on the frames the hand_depth table classifies as touching
    (`touching_frames`), from its parts' mesh patch posed there. None where no hand touches anything.

    parts: the body model's `kinematics.mesh_patch.parts_patch`; posed: its mesh posed on (at least) the touching
    frames (`kinematics.mesh_patch.pose_frames`); transl (N, 3) m camera frame: the avatar's root translations;
    focal, principal (N, 2) px; radius_m: `[depth] finger_radius_m`; z_score: `[depth] contact_z_score`
    (tolerance_m = z_score x gap std + radius)."""
    codes, gap_std = contact_codes(hand_depth), _gap_stds(hand_depth)
    touching = touching_frames(hand_depth)
    if not touching.size:
        return None
    at = posed.at(touching)
    part = contact_surfaces(at.vertices.numpy(), at.joints.numpy(), transl[touching], parts.mesh.faces, parts.local,
                            codes[touching], gap_std[touching], focal[touching], principal[touching],
                            (L_WRIST, R_WRIST), radius_m)
    n = len(codes)
    full = ContactSurfaces(*(np.full((n,) + a.shape[1:], np.nan) for a in (part.hand_points, part.surface_points)),
                           np.zeros((n, 2), np.int64), np.full((n, 2), np.nan), radius_m,
                           np.full((n,) + part.surface_normals.shape[1:], np.nan))
    for name in ("hand_points", "surface_points", "anchor", "gap_std_m", "surface_normals"):
        getattr(full, name)[touching] = getattr(part, name)
    return replace(full, tolerance_m=z_score * full.gap_std_m + radius_m)


def charbonnier(whitened: torch.Tensor, core: torch.Tensor | float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(cost (...), irls_weight (...)) of whitened residuals r (...) with a Charbonnier core of `core` (...)
    standard deviations: c^2 (sqrt(1 + (r / c)^2) - 1), r^2 / 2 within the core and c |r| beyond it (a bounded
    force), and the iteratively-reweighted least-squares weight 1 / sqrt(1 + (r / c)^2), with which a
    Gauss-Newton step on w r^2 / 2 has this cost's gradient."""
    root = torch.sqrt(1.0 + (whitened / core) ** 2)
    return core * core * (root - 1.0), 1.0 / root


#: Non-penetration samples (`penetration_surfaces`): the parts' vertices within this distance of the hand's
#: vertices (and those of the hand within it of the parts) on the avatar where a fit starts. A cost bound on how
#: far a fit may move a hand into a part that it did not start near (the fits move a hand that touches nothing
#: by millimetres to a few centimetres), not fitted to any clip; contact frames add the contact's samples and
#: those of the hand moved where the contact takes it.
PENETRATION_REACH_M = 0.03
#: Sample sizes per frame and side (`penetration_surfaces`): cost bounds, the hand's and the parts' vertices
#: nearest each other.
PENETRATION_HAND_POINTS = 64
PENETRATION_SURFACE_POINTS = 128


def penetration_depths(hand: torch.Tensor, surface: torch.Tensor, normals: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(depth (..., P) m >= 0, normal (..., P, 3), nearest (..., P) int): how deep each hand point lies inside
    the surface sampled by surface (..., S, 3) with unit outward normals (..., S, 3): minus its offset from its
    nearest surface sample along that sample's normal where that is negative, else 0 (the sign test of
    `kinematics.surface.signed_distances`); the nearest sample's normal (zero where the point is outside, so
    that depth's derivative by the hand point is minus it) and index. hand (..., P, 3) m; NaN points (hand or
    surface) are absent: depth 0. Only the batch rows with a finite hand point and a finite surface point are
    computed."""
    batch = hand.shape[:-2]
    p, s = hand.shape[-2], surface.shape[-2]
    h_rows, s_rows = hand.reshape(-1, p, 3), surface.reshape(-1, s, 3)
    n_rows = normals.reshape(-1, s, 3)
    active = torch.isfinite(h_rows).all(-1).any(-1) & torch.isfinite(s_rows).all(-1).any(-1)
    depth = torch.zeros(h_rows.shape[:2], dtype=hand.dtype)
    normal = torch.zeros(h_rows.shape, dtype=hand.dtype)
    nearest = torch.zeros(h_rows.shape[:2], dtype=torch.int64)
    if bool(active.any()):
        h, sf, nr = h_rows[active], s_rows[active], n_rows[active]
        dist2 = (sf * sf).sum(-1)[:, None, :] + (h * h).sum(-1, keepdim=True) - 2.0 * (h @ sf.transpose(-1, -2))
        dist2 = torch.where(torch.isfinite(dist2), dist2, torch.full((), float("inf"), dtype=hand.dtype))
        near = dist2.argmin(-1)                                                           # (R, P)
        v = torch.take_along_dim(sf, near[..., None], -2)
        n = torch.take_along_dim(nr, near[..., None], -2)
        along = ((h - v) * n).sum(-1)
        inside = torch.isfinite(along) & (along < 0)
        depth[active] = torch.where(inside, -along, torch.zeros((), dtype=hand.dtype))
        normal[active] = torch.where(inside[..., None], n, torch.zeros((), dtype=hand.dtype))
        nearest[active] = near
    return depth.reshape(*batch, p), normal.reshape(*batch, p, 3), nearest.reshape(*batch, p)


def near_parts(joints: np.ndarray, radius: dict[str, float], reach: float) -> np.ndarray:
    """(N, 2, 3) bool: per frame and side (left, right), whether the hand may come within `reach` of the head,
    the torso, the other hand: some joint of the hand within the two parts' radii plus reach of some joint of
    the part (a vertex lies within its part's radius of that part's joints). joints (N, 55, 3) m; radius: per
    part, m (`kinematics.mesh_patch.PartsPatch.radius_m`)."""
    out = np.zeros((len(joints), 2, 3), bool)
    for k, side in enumerate(SIDES):
        own = joints[:, list(PART_JOINTS[f"{side}_hand"])]
        for j, part in enumerate(("head", "torso", f"{SIDES[1 - k]}_hand")):
            other = joints[:, list(PART_JOINTS[part])]
            gap = np.linalg.norm(own[:, :, None] - other[:, None], axis=-1).min((1, 2))
            out[:, k, j] = gap <= radius[f"{side}_hand"] + radius[part] + reach
    return out
