"""Rotation representations, mirroring, distances, cameras and Procrustes alignment, in torch.

Every function is pure, vectorised over any leading batch shape `...`, keeps the dtype (float32 or float64) and
device of its inputs, and is differentiable. Conventions (docs/contracts.md):
- rotation vectors (axis-angle) in radians, any norm (norms above pi wrap);
- quaternions (x, y, z, w), scalar LAST, as in roma; functions that return one pick the sign with w >= 0;
- 6D = the first two COLUMNS of the rotation matrix, flattened as (R00, R01, R10, R11, R20, R21);
- mirror about the YZ plane with M = diag(-1, 1, 1);
- camera frame = OpenCV axes (x right, y down, z forward), metres; image coordinates in pixels.

Each kernel has a slow, obvious numpy/scipy twin `<name>_naive` in `kinematics/naive.py` that the tests compare to.
"""
from __future__ import annotations

import roma
import torch

__all__ = [
    "cross_rows",
    "geodesic_distance",
    "geodesic_interpolate",
    "is_rotation_matrix",
    "mirror_points",
    "mirror_rotmat",
    "mirror_rotvec",
    "procrustes",
    "project_perspective",
    "project_weak_perspective",
    "projection_twist_angle",
    "quat_continuous",
    "quat_to_rotmat",
    "quat_to_rotvec",
    "rotmat_to_6d",
    "rotmat_to_quat",
    "rotmat_to_rotvec",
    "rotvec_to_quat",
    "rotvec_to_rotmat",
    "sixd_to_rotmat",
    "swing_twist",
    "twist_angle",
    "viewing_ray_rotmats",
]


def _check(name: str, value: object, trailing: tuple[int, ...]) -> torch.Tensor:
    """Raise a TypeError/ValueError that says how to fix `value` unless it is a float tensor of shape (..., *trailing)."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"'{name}' must be a torch.Tensor, got {type(value).__name__}; "
                        f"convert it with torch.as_tensor(x, dtype=torch.float32)")
    if not value.is_floating_point():
        raise TypeError(f"'{name}' must be a floating-point tensor (float32 or float64), got {value.dtype}; "
                        f"cast it with .float() or .double()")
    k = len(trailing)
    if value.ndim < k or tuple(value.shape[value.ndim - k:]) != trailing:
        want = ", ".join(["..."] + [str(n) for n in trailing])
        raise ValueError(f"'{name}' must have shape ({want}), got {tuple(value.shape)}")
    return value


def _sqrt_eps(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).eps ** 0.5


# ---------------------------------------------------------------------------------------------------------------
# Conversions
# ---------------------------------------------------------------------------------------------------------------

def rotvec_to_rotmat(rotvecs: torch.Tensor) -> torch.Tensor:
    """Rotation vectors to rotation matrices (Rodrigues).

    rotvecs: (..., 3) float, radians, any norm (norms above pi wrap). Returns (..., 3, 3).

    R = cos(t) I + (sin(t)/t) [v]x + ((1 - cos t)/t^2) v v^T with t = |v|. With h = sinc(t/2) and c = cos(t/2):
    sin(t)/t = h c, (1 - cos t)/t^2 = h^2/2 and cos t = 1 - t^2 h^2/2, so one sin and one cos per vector, and h
    uses a Taylor branch near 0: the matrix and its gradient are exact and finite at the zero vector without a
    separate small-angle formula.

    Layout: components are computed as contiguous planes with the batch axes reversed (the batch's first axis
    innermost) and the result is a view of them; several times faster on CPU than a row-major stack, and exactly
    the layout kinematics.fk works in, so rotvecs -> rotmats -> forward_kinematics copies nothing. The result
    is therefore not row-major contiguous: use .reshape (not .view) or .contiguous() when that matters.
    """
    _check("rotvecs", rotvecs, (3,))
    x, y, z = rotvecs.permute(*range(rotvecs.ndim - 1, -1, -1)).contiguous().unbind(0)
    angles_sq = x * x + y * y + z * z
    # sqrt has an infinite derivative at 0; the clamp keeps it finite and only moves |v| < sqrt(tiny) (1e-19 in float32).
    half_angles = 0.5 * torch.sqrt(angles_sq.clamp_min(torch.finfo(rotvecs.dtype).tiny))
    small = half_angles < _taylor_threshold(rotvecs.dtype)
    half_sq = half_angles * half_angles
    half_sinc = torch.where(small, 1.0 - half_sq / 6.0 + half_sq * half_sq / 120.0,
                            torch.sin(half_angles) / torch.where(small, torch.ones_like(half_angles), half_angles))
    sin_coef = half_sinc * torch.cos(half_angles)
    outer_coef = 0.5 * half_sinc * half_sinc
    cos_t = 1.0 - angles_sq * outer_coef
    sx, sy, sz = sin_coef * x, sin_coef * y, sin_coef * z
    bx, by, bz = outer_coef * x, outer_coef * y, outer_coef * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    rotmats = torch.stack((
        cos_t + bx * x, bxy - sz, bxz + sy,
        bxy + sz, cos_t + by * y, byz - sx,
        bxz - sy, byz + sx, cos_t + bz * z,
    ), dim=0)
    # (9, *reversed batch) -> (*batch, 9) -> (*batch, 3, 3), a view.
    return rotmats.permute(*range(rotmats.ndim - 1, 0, -1), 0).unflatten(-1, (3, 3))


def cross_rows(vectors: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """vector x row for each of R rows: vectors (..., 3), rows (..., R, 3) -> (..., R, 3).

    The Jacobians of the rotation fits: d(row . (delta x lever)) / d delta = lever x row, and a point p turned about
    a joint by a small global rotation delta moves by delta x (p - joint). Written out by components: several times
    faster than torch.linalg.cross on these small trailing axes (the tests compare it with torch.linalg.cross)."""
    v0, v1, v2 = (vectors[..., None, k] for k in range(3))
    r0, r1, r2 = rows.unbind(-1)
    return torch.stack((v1 * r2 - v2 * r1, v2 * r0 - v0 * r2, v0 * r1 - v1 * r0), dim=-1)


def so3_right_jacobian(rotvecs: torch.Tensor) -> torch.Tensor:
    """The right Jacobian of SO(3) at rotation vectors (..., 3) radians: (..., 3, 3) with
    exp(v + d) = exp(v) exp(J_r(v) d) to first order in d.

    J_r(v) = I - ((1 - cos t) / t^2) [v]x + ((t - sin t) / t^3) [v]x^2, t = |v| (Barfoot, "State Estimation for
    Robotics", eq. 7.77 with the sign of the right Jacobian); the coefficients use their Taylor series near 0 (1/2 -
    t^2/24 and 1/6 - t^2/120), so J_r(0) = I exactly. An additive step d on a rotation vector thus turns the
    rotation by J_r(v) d in its own (child) frame: the chain rule of a Gauss-Newton step on rotation vectors.
    """
    _check("rotvecs", rotvecs, (3,))
    t2 = (rotvecs * rotvecs).sum(-1)
    t = torch.sqrt(t2.clamp_min(torch.finfo(rotvecs.dtype).tiny))
    small = t < 10.0 * _taylor_threshold(rotvecs.dtype)
    safe_t = torch.where(small, torch.ones_like(t), t)
    a = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(safe_t)) / safe_t ** 2)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (safe_t - torch.sin(safe_t)) / safe_t ** 3)
    x, y, z = rotvecs.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)
    eye = torch.eye(3, dtype=rotvecs.dtype, device=rotvecs.device)
    return eye - a[..., None, None] * skew + b[..., None, None] * (skew @ skew)


def _taylor_threshold(dtype: torch.dtype) -> float:
    # Below this, 1 - x^2/6 + x^4/120 is exact to rounding (next term x^6/5040) and the closed form's derivative
    # starts to lose digits (roma's choice, 2 eps^(1/6): ~0.14 in float32, ~5e-3 in float64).
    return 2.0 * torch.finfo(dtype).eps ** (1 / 6)


def rotmat_to_quat(rotmats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices to unit quaternions (x, y, z, w) with w >= 0.

    rotmats: (..., 3, 3) float rotation matrices. Returns (..., 4). Uses Markley's variant of Shepperd's method
    (roma), which is accurate for every angle and returns a unit quaternion even for slightly non-orthonormal input.
    """
    _check("rotmats", rotmats, (3, 3))
    quats = roma.rotmat_to_unitquat(rotmats)
    return _positive_w(quats)


def _positive_w(quats: torch.Tensor) -> torch.Tensor:
    # q and -q are the same rotation; a fixed hemisphere makes outputs deterministic and comparable.
    sign = torch.where(quats[..., 3:] < 0, -1.0, 1.0).to(quats.dtype)
    return quats * sign


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Quaternions (x, y, z, w) to rotation matrices.

    quats: (..., 4) float, any non-zero norm (normalised here, since upstream estimators emit nearly-unit values).
    Returns (..., 3, 3). q and -q give the same matrix.
    """
    _check("quats", quats, (4,))
    return roma.unitquat_to_rotmat(roma.quat_normalize(quats))


def rotvec_to_quat(rotvecs: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3), radians, to unit quaternions (..., 4) (x, y, z, w) with w >= 0."""
    _check("rotvecs", rotvecs, (3,))
    # roma gives w = cos(|v|/2), negative for |v| > pi; flip to the w >= 0 hemisphere like rotmat_to_quat.
    return _positive_w(roma.rotvec_to_unitquat(rotvecs))


def quat_to_rotvec(quats: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4) (x, y, z, w), any non-zero norm, to rotation vectors (..., 3) with norm <= pi."""
    _check("quats", quats, (4,))
    return roma.unitquat_to_rotvec(roma.quat_normalize(quats), shortest_arc=True)


def rotmat_to_rotvec(rotmats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3), radians, norm in [0, pi].

    Goes through the quaternion (Markley + atan2), which stays accurate near 0 and near pi, unlike the
    acos-of-trace formula.
    """
    _check("rotmats", rotmats, (3, 3))
    return roma.unitquat_to_rotvec(roma.rotmat_to_unitquat(rotmats), shortest_arc=True)


def rotmat_to_6d(rotmats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) to the 6D representation (..., 6) = first two columns, (R00, R01, R10, R11, R20, R21)."""
    _check("rotmats", rotmats, (3, 3))
    return rotmats[..., :, :2].reshape(*rotmats.shape[:-2], 6)


def sixd_to_rotmat(sixd: torch.Tensor, epsilon: float = 1e-12) -> torch.Tensor:
    """6D representation (..., 6) to rotation matrices (..., 3, 3) by Gram-Schmidt of the two columns.

    The first column is normalised, the second is made orthogonal to it and normalised, the third is their cross
    product. `epsilon` clamps the norms so that a degenerate input (zero or colinear columns) gives finite values
    instead of NaN; such an output is not a rotation (check with `is_rotation_matrix` if the input is untrusted).
    """
    _check("sixd", sixd, (6,))
    return roma.special_gramschmidt(sixd.unflatten(-1, (3, 2)), epsilon=epsilon)


def quat_continuous(quats: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Flip quaternion signs so that consecutive quaternions along `dim` have a non-negative dot product.

    quats: (..., 4) float (x, y, z, w); `dim` indexes a batch axis (typically time), not the last one.
    Returns the same rotations, sign-continuous along `dim` (the first element keeps its sign), so that they
    can be smoothed or interpolated componentwise. Vectorised: the sign of element t is the parity of the
    number of negative dot products before it.
    """
    _check("quats", quats, (4,))
    ndim = quats.ndim
    if not -ndim <= dim < ndim - 1 or dim == -1:
        raise ValueError(f"dim={dim} must index a batch axis of quats with shape {tuple(quats.shape)} "
                         f"(one of {list(range(ndim - 1))}), not the quaternion axis")
    dim = dim % ndim
    length = quats.shape[dim]
    if length < 2:
        return quats
    dots = (quats.narrow(dim, 1, length - 1) * quats.narrow(dim, 0, length - 1)).sum(-1)
    flips = torch.cumsum((dots < 0).to(torch.int64), dim=dim) % 2
    flips = torch.cat((torch.zeros_like(flips.narrow(dim, 0, 1)), flips), dim=dim)
    sign = (1 - 2 * flips).to(quats.dtype)
    return quats * sign.unsqueeze(-1)


# ---------------------------------------------------------------------------------------------------------------
# Swing-twist
# ---------------------------------------------------------------------------------------------------------------

def _twist_parts(rotmats: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(projection v.f (...,1), w (...,1), unit axis f (...,3)) of the w >= 0 quaternion of `rotmats`."""
    _check("rotmats", rotmats, (3, 3))
    _check("axis", axis, (3,))
    axis_norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    if bool((axis_norm < _sqrt_eps(axis.dtype)).any()):
        raise ValueError("'axis' contains a zero-length vector; the twist axis must be a non-zero direction "
                         "(e.g. the unit rest-pose elbow->wrist direction in the elbow frame)")
    unit_axis = axis / axis_norm
    quats = rotmat_to_quat(rotmats)
    projection = (quats[..., :3] * unit_axis).sum(-1, keepdim=True)
    return projection, quats[..., 3:], unit_axis


def swing_twist(rotmats: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split rotations into swing and twist: rotmats == swing @ twist, twist a rotation about `axis`.

    rotmats: (..., 3, 3) float rotation matrices (e.g. an elbow's local rotation).
    axis: (..., 3) float, broadcastable to rotmats' batch shape, the twist direction in the rotation's own
        (child, local) frame, e.g. the rest-pose elbow->wrist direction; normalised here.
    Returns (swing_rotmats, twist_rotmats), both (..., 3, 3). With q = (v, w) the quaternion of R and f the unit
    axis, twist = normalize((v.f) f, w) and swing = R twist^T; the swing's axis is orthogonal to f.
    When (v.f, w) ~ 0 (a swing of 180 degrees) the twist is undefined: the identity twist is returned, with
    finite values and gradients.
    """
    projection, w, unit_axis = _twist_parts(rotmats, axis)
    twist_vectors = projection * unit_axis
    twist_quats = torch.cat((twist_vectors, w.expand(*twist_vectors.shape[:-1], 1)), dim=-1)
    norm = torch.linalg.vector_norm(twist_quats, dim=-1, keepdim=True)
    singular = norm < _sqrt_eps(rotmats.dtype)
    identity = torch.zeros_like(twist_quats)
    identity[..., 3] = 1.0
    # Safe denominator in the unused branch keeps the gradient finite (torch.where would propagate 0/0).
    twist_quats = torch.where(singular, identity, twist_quats / torch.where(singular, torch.ones_like(norm), norm))
    twist_rotmats = roma.unitquat_to_rotmat(twist_quats)
    swing_rotmats = rotmats @ twist_rotmats.transpose(-1, -2)
    return swing_rotmats, twist_rotmats


def twist_angle(rotmats: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Signed twist angle of rotations about `axis`, radians in (-pi, pi] (right-hand rule about the unit axis).

    rotmats: (..., 3, 3); axis: (..., 3), local frame, as in `swing_twist`. Returns (...). The twist of
    `swing_twist` is the rotation by exactly this angle about the axis; 0 in the singular (180-degree swing) case.
    """
    projection, w, _ = _twist_parts(rotmats, axis)
    projection, w = torch.broadcast_tensors(projection, w)
    singular = torch.hypot(projection, w) < _sqrt_eps(rotmats.dtype)
    # atan2(0, 0) has a NaN gradient: feed (0, 1) in the singular branch.
    angle = 2.0 * torch.atan2(torch.where(singular, torch.zeros_like(projection), projection),
                              torch.where(singular, torch.ones_like(w), w))
    # w >= 0 gives an angle in [-pi, pi]; -pi and pi are the same rotation, report pi.
    angle = torch.where(angle <= -torch.pi, angle + 2.0 * torch.pi, angle)
    return angle[..., 0]


def projection_twist_angle(rotmats: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Twist angle of rotations about `axis` by AXIS-ANGLE PROJECTION, radians in [-pi, pi].

    rotmats: (..., 3, 3); axis: (..., 3) in the rotation's own (local) frame, normalised here. Returns (...) the
    signed length of the rotation vector's component along the unit axis, log(R) . f (the Tamaththul3D paper's
    Eq. 5). It equals `twist_angle` (the quaternion swing-twist) only when the rotation is a pure twist or the swing
    is small: for R = swing(60 deg, axis orthogonal to f) @ twist(90 deg about f) the projection gives 80.9 deg
    where the quaternion twist gives 90 deg, because a rotation vector's direction mixes swing and twist.
    """
    _check("rotmats", rotmats, (3, 3))
    _check("axis", axis, (3,))
    axis_norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    if bool((axis_norm < _sqrt_eps(axis.dtype)).any()):
        raise ValueError("'axis' contains a zero-length vector; the twist axis must be a non-zero direction")
    return (rotmat_to_rotvec(rotmats) * (axis / axis_norm)).sum(-1)


def geodesic_interpolate(rotmats_a: torch.Tensor, rotmats_b: torch.Tensor, fraction: torch.Tensor) -> torch.Tensor:
    """Rotations on the SO(3) geodesic from `rotmats_a` to `rotmats_b` (slerp), one fraction per element.

    rotmats_a, rotmats_b: (..., 3, 3) rotation matrices; fraction: (...) float, 0 gives a, 1 gives b (values
    outside [0, 1] extrapolate). Returns (..., 3, 3) = a exp(fraction log(a^T b)), the shortest arc (angle <= pi),
    i.e. quaternion slerp on the short side; never a linear blend of rotation vectors. (roma.unitquat_slerp takes
    an outer product of steps and batch; here each element has its own fraction.)
    """
    _check("rotmats_a", rotmats_a, (3, 3))
    _check("rotmats_b", rotmats_b, (3, 3))
    delta = rotmat_to_rotvec(rotmats_a.transpose(-1, -2) @ rotmats_b)
    return rotmats_a @ rotvec_to_rotmat(delta * fraction[..., None].to(delta.dtype))


# ---------------------------------------------------------------------------------------------------------------
# Mirroring about the YZ plane, M = diag(-1, 1, 1)
# ---------------------------------------------------------------------------------------------------------------

def _unit_vectors(v: torch.Tensor) -> torch.Tensor:
    """v / |v| along the last axis; zero vectors stay zero (masked out by the callers)."""
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-12)


def _rowdot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


# ---- rotations between directions, frames from directions (the closed-form IK's kernels) ----------------------

def rotvec_between(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """The minimal rotation (rotation vector, radians) taking direction `src` onto direction `dst`.

    src, dst: (..., 3) float, non-zero (normalised here). Opposite directions get a 180-degree rotation about an
    axis orthogonal to src (the choice is arbitrary there).
    """
    a, b = _unit_vectors(src), _unit_vectors(dst)
    cross = torch.linalg.cross(a, b)
    sin, cos = torch.linalg.vector_norm(cross, dim=-1), _rowdot(a, b)
    angle = torch.atan2(sin, cos)
    # Antiparallel: any axis orthogonal to a; cross a with the basis vector it is least aligned with.
    basis = torch.eye(3, dtype=a.dtype, device=a.device)[torch.argmin(a.abs(), dim=-1)]
    fallback = _unit_vectors(torch.linalg.cross(a, basis))
    axis = torch.where((sin < 1e-9)[..., None], fallback, cross / sin.clamp_min(1e-12)[..., None])
    return axis * angle[..., None]


def rotmat_between(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """`rotvec_between` as rotation matrices (..., 3, 3)."""
    return rotvec_to_rotmat(rotvec_between(src, dst))


def frame_from(primary: torch.Tensor, secondary: torch.Tensor) -> torch.Tensor:
    """Orthonormal right-handed frame (..., 3, 3) whose COLUMNS are x = primary, y = secondary made orthogonal to x,
    z = x cross y. primary, secondary: (..., 3), not parallel."""
    x = _unit_vectors(primary)
    y = _unit_vectors(secondary - _rowdot(secondary, x)[..., None] * x)
    return torch.stack([x, y, torch.linalg.cross(x, y)], dim=-1)


def frame_from_xz(x_dir: torch.Tensor, z_dir: torch.Tensor) -> torch.Tensor:
    """Frame (..., 3, 3) with columns x = x_dir, z = z_dir made orthogonal to x, y = z cross x."""
    x = _unit_vectors(x_dir)
    z = _unit_vectors(z_dir - _rowdot(z_dir, x)[..., None] * x)
    return torch.stack([x, torch.linalg.cross(z, x), z], dim=-1)


def fractional_rotation(rotmats: torch.Tensor, fraction: float) -> torch.Tensor:
    """The rotation about the same axis by `fraction` of the angle (rotmats (..., 3, 3))."""
    return rotvec_to_rotmat(rotmat_to_rotvec(rotmats) * fraction)


def signed_angle(a: torch.Tensor, b: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Angle (radians) rotating a onto b about the unit `axis` (a, b orthogonal to it), right-hand rule."""
    return torch.atan2(_rowdot(axis, torch.linalg.cross(a, b)), _rowdot(a, b))


def mirror_rotvec(rotvecs: torch.Tensor) -> torch.Tensor:
    """Mirror rotation vectors (..., 3) about the YZ plane: (x, y, z) -> (x, -y, -z) (== mirror_rotmat in axis-angle)."""
    _check("rotvecs", rotvecs, (3,))
    return rotvecs * rotvecs.new_tensor((1.0, -1.0, -1.0))


def mirror_rotmat(rotmats: torch.Tensor) -> torch.Tensor:
    """Mirror rotation matrices (..., 3, 3) about the YZ plane: R -> M R M with M = diag(-1, 1, 1).

    (M R M)_ij = m_i m_j R_ij, so this is a sign pattern, not two matmuls.
    """
    _check("rotmats", rotmats, (3, 3))
    signs = rotmats.new_tensor((-1.0, 1.0, 1.0))
    return rotmats * (signs[:, None] * signs[None, :])


def mirror_points(points: torch.Tensor) -> torch.Tensor:
    """Mirror points (..., 3), metres, about the YZ plane: (x, y, z) -> (-x, y, z)."""
    _check("points", points, (3,))
    return points * points.new_tensor((-1.0, 1.0, 1.0))


# ---------------------------------------------------------------------------------------------------------------
# Distances, checks
# ---------------------------------------------------------------------------------------------------------------

def geodesic_distance(rotmats_a: torch.Tensor, rotmats_b: torch.Tensor) -> torch.Tensor:
    """Angle of the relative rotation R_a^T R_b, radians in [0, pi].

    rotmats_a, rotmats_b: (..., 3, 3), broadcastable. Returns (...). Uses atan2(sin, cos) with sin from the
    skew part and cos from the trace, which is accurate near 0 and near pi, where acos(trace) loses half the
    digits and has an infinite derivative. The gradient is finite everywhere (0 at the identity, a subgradient).
    """
    _check("rotmats_a", rotmats_a, (3, 3))
    _check("rotmats_b", rotmats_b, (3, 3))
    relative = rotmats_a.transpose(-1, -2) @ rotmats_b
    skew = torch.stack((relative[..., 2, 1] - relative[..., 1, 2],
                        relative[..., 0, 2] - relative[..., 2, 0],
                        relative[..., 1, 0] - relative[..., 0, 1]), dim=-1)
    sin_angle = 0.5 * torch.linalg.vector_norm(skew, dim=-1)
    cos_angle = 0.5 * (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    return torch.atan2(sin_angle, cos_angle)


def is_rotation_matrix(rotmats: torch.Tensor, tol: float = 1e-4) -> torch.Tensor:
    """Which matrices are proper rotations: |R R^T - I|_F <= tol, det(R) > 0, and all entries finite.

    rotmats: (..., 3, 3) float. Returns a bool tensor (...). `tol` is absolute (Frobenius); 1e-4 accepts
    float32 rotations that went through an estimator's network export, and rejects reflections, scaled
    matrices and NaN.
    """
    _check("rotmats", rotmats, (3, 3))
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    error = torch.linalg.matrix_norm(rotmats @ rotmats.transpose(-1, -2) - eye)
    # NaN compares False, so non-finite matrices are rejected by both tests.
    return (error <= tol) & (torch.linalg.det(rotmats) > 0)


# ---------------------------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------------------------

def project_weak_perspective(points: torch.Tensor, cam: torch.Tensor) -> torch.Tensor:
    """Weak-perspective projection: u = s x + tx, v = s y + ty.

    points: (..., N, 3) float, metres, camera frame (translation already applied); z is ignored.
    cam: (..., 3) float = (s px/m, tx px, ty px), broadcastable to points' batch shape.
    Returns (..., N, 2) pixels.
    """
    _check("points", points, (3,))
    _check("cam", cam, (3,))
    if points.ndim < 2:
        raise ValueError(f"'points' must have shape (..., N, 3), got {tuple(points.shape)}; add a points axis")
    return cam[..., None, :1] * points[..., :2] + cam[..., None, 1:]


def project_perspective(points: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor,
                        min_depth: float = 1e-4) -> torch.Tensor:
    """Pinhole projection: u = fx x / z + cx, v = fy y / z + cy.

    points: (..., N, 3) float, metres, camera frame (z forward). focal: (..., 2) (fx, fy) px; principal: (..., 2)
    (cx, cy) px; both broadcastable to points' batch shape. z is clamped to `min_depth` metres so that points
    at or behind the camera give large finite pixels instead of inf/NaN (their gradient w.r.t. z is then 0).
    Returns (..., N, 2) pixels.
    """
    _check("points", points, (3,))
    _check("focal", focal, (2,))
    _check("principal", principal, (2,))
    if points.ndim < 2:
        raise ValueError(f"'points' must have shape (..., N, 3), got {tuple(points.shape)}; add a points axis")
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0 metres, got {min_depth}")
    depth = points[..., 2:].clamp_min(min_depth)
    return focal[..., None, :] * points[..., :2] / depth + principal[..., None, :]



def viewing_ray_rotmats(pixels: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor) -> torch.Tensor:
    """The minimal rotation (..., 3, 3) taking the optical axis (0, 0, 1) onto the viewing ray of `pixels`.

    pixels: (..., 2) px; focal (fx, fy), principal (cx, cy): (..., 2) px of the pinhole, broadcastable. The ray
    is ((u - cx) / fx, (v - cy) / fy, 1), camera frame (OpenCV axes).

    Why: a small object off the optical axis is seen, to first order, as a weak-perspective (orthographic) camera
    looking ALONG ITS RAY would see it. A weak-perspective fit of its orientation therefore returns the rotation
    relative to that ray, R_fit = R_ray^T R; the camera-frame rotation is R = R_ray R_fit. Without it a face 8
    degrees above the optical axis comes out pitched by 8 degrees (CLIFF, Li et al. 2022, makes the same point for
    crop-based body estimators).
    """
    _check("pixels", pixels, (2,))
    _check("focal", focal, (2,))
    _check("principal", principal, (2,))
    xy = (pixels - principal) / focal
    ray = torch.cat([xy, torch.ones_like(xy[..., :1])], -1)
    axis = torch.zeros_like(ray)
    axis[..., 2] = 1.0
    return rotmat_between(axis, ray)

# ---------------------------------------------------------------------------------------------------------------
# Procrustes
# ---------------------------------------------------------------------------------------------------------------

def procrustes(src: torch.Tensor, dst: torch.Tensor, scale: bool = True, weights: torch.Tensor | None = None,
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Similarity (or rigid) transform that best maps `src` onto `dst` in least squares (Umeyama 1991).

    src, dst: (..., N, 3) float, corresponding points (e.g. metres), broadcastable batch shapes.
    scale: estimate a scale s (PA-MPJPE / PA-MPVPE); if False s = 1 (Kabsch).
    weights: optional (..., N) non-negative per-point weights (e.g. confidences); uniform if None.
    Returns (aligned_src (..., N, 3) = s R src + t, R (..., 3, 3) a proper rotation, t (..., 3), s (...)).
    Minimises sum_i w_i |s R src_i + t - dst_i|^2. Reflections are excluded (det R = +1) by the sign
    correction of the batched SVD (roma.special_procrustes).
    """
    _check("src", src, (3,))
    _check("dst", dst, (3,))
    if src.ndim < 2 or dst.ndim < 2 or src.shape[-2] != dst.shape[-2]:
        raise ValueError(f"'src' and 'dst' must be (..., N, 3) with the same N, got {tuple(src.shape)} and "
                         f"{tuple(dst.shape)}")
    src, dst = torch.broadcast_tensors(src, dst)
    num_points = src.shape[-2]
    if weights is None:
        weights = src.new_full(src.shape[:-1], 1.0 / num_points)
    else:
        _check("weights", weights, ())
        if weights.ndim < 1 or weights.shape[-1] != num_points:
            raise ValueError(f"'weights' must have shape (..., N={num_points}), got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise ValueError("'weights' must be non-negative")
        weights = torch.broadcast_to(weights, src.shape[:-1])
        total = weights.sum(-1, keepdim=True)
        if bool((total <= 0).any()):
            raise ValueError("'weights' sum to 0 for some example; give at least one point a positive weight")
        weights = weights / total
    src_mean = torch.einsum("...n,...nc->...c", weights, src)
    dst_mean = torch.einsum("...n,...nc->...c", weights, dst)
    src_centered = src - src_mean[..., None, :]
    dst_centered = dst - dst_mean[..., None, :]
    # Cross-covariance M[..., i, j] = sum_n w[n] dst[n, i] src[n, j]; R maximises tr(R^T M).
    covariance = torch.einsum("...n,...ni,...nj->...ij", weights, dst_centered, src_centered)
    rotmats = roma.special_procrustes(covariance, method="svd")
    if scale:
        # Umeyama eq. 42: s = tr(D S) / var(src), and tr(D S) = tr(R^T M) for R = U S V^T.
        src_variance = torch.einsum("...n,...nc,...nc->...", weights, src_centered, src_centered)
        scales = (rotmats * covariance).sum((-2, -1)) / src_variance.clamp_min(torch.finfo(src.dtype).tiny)
    else:
        scales = src.new_ones(src.shape[:-2])
    translations = dst_mean - scales[..., None] * (rotmats @ src_mean[..., None])[..., 0]
    aligned_src = scales[..., None, None] * (src @ rotmats.transpose(-1, -2)) + translations[..., None, :]
    return aligned_src, rotmats, translations, scales
