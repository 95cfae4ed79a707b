"""kinematics.rotations against its numpy/scipy twins (kinematics.naive) and against its own properties."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tamaththul3d.kinematics import naive
from tamaththul3d.kinematics import rotations as rot

SHAPES = [(), (5,), (2, 3, 4)]
DTYPES = [torch.float32, torch.float64]
# Absolute tolerances for values of order 1 (matrix entries, quaternions, radians, unit points).
ATOL = {torch.float32: 2e-5, torch.float64: 1e-11}


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rotvecs(shape, dtype, seed=0, min_angle=0.0, max_angle=math.pi - 0.05) -> torch.Tensor:
    """Uniform directions, angles uniform in [min_angle, max_angle] (default: away from the pi ambiguity)."""
    g = generator(seed)
    directions = torch.randn(*shape, 3, generator=g, dtype=torch.float64)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    angles = min_angle + (max_angle - min_angle) * torch.rand(*shape, 1, generator=g, dtype=torch.float64)
    return (directions * angles).to(dtype)


def random_rotmats(shape, dtype, seed=0) -> torch.Tensor:
    return torch.as_tensor(naive.rotvec_to_rotmat_naive(random_rotvecs(shape, torch.float64, seed)), dtype=dtype)


def close(actual: torch.Tensor, expected, dtype, scale: float = 1.0) -> None:
    expected = torch.as_tensor(np.asarray(expected), dtype=torch.float64)
    assert actual.dtype == dtype
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    torch.testing.assert_close(actual.double(), expected, atol=ATOL[dtype] * scale, rtol=0)


# ------------------------------------------------------------------------------------------------------------
# Conversions against scipy
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_conversions_match_naive(shape, dtype):
    rotvecs = random_rotvecs(shape, dtype, seed=1)
    rotmats = rot.rotvec_to_rotmat(rotvecs)
    close(rotmats, naive.rotvec_to_rotmat_naive(rotvecs), dtype)
    close(rot.rotmat_to_rotvec(rotmats), naive.rotmat_to_rotvec_naive(rotmats), dtype, scale=5)
    quats = rot.rotvec_to_quat(rotvecs)
    close(quats, naive.rotvec_to_quat_naive(rotvecs), dtype)
    close(rot.quat_to_rotvec(quats), naive.quat_to_rotvec_naive(quats), dtype, scale=5)
    close(rot.quat_to_rotmat(quats), naive.quat_to_rotmat_naive(quats), dtype)
    close(rot.rotmat_to_quat(rotmats), naive.rotmat_to_quat_naive(rotmats), dtype)
    close(rot.rotmat_to_6d(rotmats), naive.rotmat_to_6d_naive(rotmats), dtype)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_sixd_to_rotmat_is_gram_schmidt(shape, dtype):
    # Perturbed, non-orthonormal 6D input, as a smoother or a network would produce.
    sixd = rot.rotmat_to_6d(random_rotmats(shape, dtype, seed=2))
    sixd = sixd + 0.2 * torch.randn(sixd.shape, generator=generator(3), dtype=torch.float64).to(dtype)
    rotmats = rot.sixd_to_rotmat(sixd)
    close(rotmats, naive.sixd_to_rotmat_naive(sixd), dtype, scale=5)
    assert bool(rot.is_rotation_matrix(rotmats).all())


@pytest.mark.parametrize("dtype", DTYPES)
def test_tiny_angles(dtype):
    rotvecs = random_rotvecs((50,), torch.float64, seed=4, min_angle=1e-8, max_angle=1e-8).to(dtype)
    rotmats = rot.rotvec_to_rotmat(rotvecs)
    close(rotmats, naive.rotvec_to_rotmat_naive(rotvecs), dtype)
    # The rotation vector survives the round trip with a small RELATIVE error, i.e. the matrix keeps 1e-8 rad.
    for recovered in (rot.rotmat_to_rotvec(rotmats), rot.quat_to_rotvec(rot.rotvec_to_quat(rotvecs)),
                      rot.quat_to_rotvec(rot.rotmat_to_quat(rotmats))):
        relative = (recovered - rotvecs).norm(dim=-1) / rotvecs.norm(dim=-1)
        assert float(relative.max()) < 1e-5
    zero = torch.zeros(3, dtype=dtype)
    torch.testing.assert_close(rot.rotvec_to_rotmat(zero), torch.eye(3, dtype=dtype), atol=0, rtol=0)
    assert float(rot.rotmat_to_rotvec(torch.eye(3, dtype=dtype)).abs().max()) == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_near_pi_and_wrapping(dtype):
    eps = 1e-6 if dtype == torch.float64 else 1e-3
    near_pi = random_rotvecs((20,), torch.float64, seed=5, min_angle=math.pi - eps, max_angle=math.pi).to(dtype)
    beyond = random_rotvecs((20,), torch.float64, seed=6, min_angle=math.pi + 0.1, max_angle=4 * math.pi).to(dtype)
    for rotvecs in (near_pi, beyond):
        rotmats = rot.rotvec_to_rotmat(rotvecs)
        close(rotmats, naive.rotvec_to_rotmat_naive(rotvecs), dtype, scale=10)
        close(rot.rotvec_to_quat(rotvecs), naive.rotvec_to_quat_naive(rotvecs), dtype, scale=10)
        # Back to axis-angle: the shortest vector (norm <= pi) of the same rotation.
        for recovered in (rot.rotmat_to_rotvec(rotmats), rot.quat_to_rotvec(rot.rotvec_to_quat(rotvecs))):
            assert float(recovered.norm(dim=-1).max()) <= math.pi + 1e-6
            close(rot.rotvec_to_rotmat(recovered), rotmats.double(), dtype, scale=10)
    # Large angles wrap onto the same shortest vector: v and v + 2 pi v/|v| are the same rotation.
    rotvecs = random_rotvecs((20,), torch.float64, seed=7).to(dtype)
    wrapped = rotvecs + 2 * math.pi * rotvecs / rotvecs.norm(dim=-1, keepdim=True)
    close(rot.rotmat_to_rotvec(rot.rotvec_to_rotmat(wrapped)), rotvecs.double(), dtype, scale=50)


@pytest.mark.parametrize("dtype", DTYPES)
def test_exactly_pi_round_trip_up_to_sign(dtype):
    axes = torch.eye(3, dtype=dtype)
    rotvecs = torch.cat([math.pi * axes, -math.pi * axes, math.pi * torch.nn.functional.normalize(
        torch.ones(1, 3, dtype=dtype))])
    recovered = rot.rotmat_to_rotvec(rot.rotvec_to_rotmat(rotvecs))
    error = torch.minimum((recovered - rotvecs).norm(dim=-1), (recovered + rotvecs).norm(dim=-1))
    assert float(error.max()) < (1e-3 if dtype == torch.float32 else 1e-8)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_sign_and_norm_do_not_matter(dtype):
    quats = rot.rotvec_to_quat(random_rotvecs((2, 7), dtype, seed=8))
    rotmats = rot.quat_to_rotmat(quats)
    close(rot.quat_to_rotmat(-quats), rotmats.double(), dtype)
    close(rot.quat_to_rotmat(3.0 * quats), rotmats.double(), dtype)
    close(rot.quat_to_rotvec(-quats), rot.quat_to_rotvec(quats).double(), dtype, scale=5)
    # Outputs are in the w >= 0 hemisphere.
    assert bool((rot.rotmat_to_quat(rotmats)[..., 3] >= 0).all())
    assert bool((rot.rotvec_to_quat(random_rotvecs((30,), dtype, 9, math.pi + 0.1, 2 * math.pi))[..., 3] >= 0).all())


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_round_trips(shape, dtype):
    rotvecs = random_rotvecs(shape, dtype, seed=10)
    rotmats = rot.rotvec_to_rotmat(rotvecs)
    close(rot.rotmat_to_rotvec(rotmats), rotvecs.double(), dtype, scale=5)
    close(rot.quat_to_rotvec(rot.rotvec_to_quat(rotvecs)), rotvecs.double(), dtype, scale=5)
    close(rot.quat_to_rotmat(rot.rotmat_to_quat(rotmats)), rotmats.double(), dtype)
    close(rot.sixd_to_rotmat(rot.rotmat_to_6d(rotmats)), rotmats.double(), dtype)


# ------------------------------------------------------------------------------------------------------------
# Quaternion continuity
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dim", [0, 1, -2])
@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_continuous(dim, dtype):
    # A smooth trajectory (T=40 along axis 0, 3 tracks along axis 1) with random sign flips.
    t = torch.linspace(0, 3, 40, dtype=torch.float64)[:, None, None]
    rotvecs = (t * torch.tensor([[0.3, 1.0, -0.5], [1.2, 0.1, 0.4], [0.0, 0.0, 2.0]], dtype=torch.float64))
    quats = rot.rotvec_to_quat(rotvecs)
    signs = torch.where(torch.rand(40, 3, 1, generator=generator(11)) < 0.5, -1.0, 1.0).double()
    flipped = (quats * signs).to(dtype)
    if dim == 1:
        flipped = flipped.transpose(0, 1)
    continuous = rot.quat_continuous(flipped, dim=dim)
    close(continuous, naive.quat_continuous_naive(flipped, dim=dim), dtype)
    time_axis = dim % 3
    n = continuous.shape[time_axis]
    dots = (continuous.narrow(time_axis, 1, n - 1) * continuous.narrow(time_axis, 0, n - 1)).sum(-1)
    assert bool((dots >= 0).all())
    close(rot.quat_to_rotmat(continuous), rot.quat_to_rotmat(flipped).double(), dtype)


def test_quat_continuous_rejects_quaternion_axis():
    with pytest.raises(ValueError, match="batch axis"):
        rot.quat_continuous(torch.zeros(5, 4), dim=1)
    single = torch.tensor([[0.0, 0.0, 0.0, -1.0]])
    assert torch.equal(rot.quat_continuous(single), single)


# ------------------------------------------------------------------------------------------------------------
# Swing-twist
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_swing_twist(shape, dtype):
    rotmats = random_rotmats(shape, dtype, seed=12)
    axis = torch.nn.functional.normalize(torch.randn(*shape, 3, generator=generator(13), dtype=torch.float64), dim=-1)
    axis = (axis * 2.5).to(dtype)  # not unit: swing_twist normalises
    swing, twist = rot.swing_twist(rotmats, axis)
    expected_swing, expected_twist = naive.swing_twist_naive(rotmats, axis)
    close(swing, expected_swing, dtype, scale=5)
    close(twist, expected_twist, dtype, scale=5)
    close(swing @ twist, rotmats.double(), dtype, scale=5)
    unit = torch.nn.functional.normalize(axis.double(), dim=-1)
    # The twist is a rotation about f (its rotation vector is parallel to f, and it leaves f fixed) ...
    twist_rotvecs = rot.rotmat_to_rotvec(twist).double()
    assert float(torch.linalg.cross(twist_rotvecs, unit).norm(dim=-1).max()) < ATOL[dtype] * 10
    close((twist @ axis[..., None])[..., 0], axis.double(), dtype, scale=10)
    # ... and the swing's axis is orthogonal to f.
    swing_quats = rot.rotmat_to_quat(swing).double()
    assert float((swing_quats[..., :3] * unit).sum(-1).abs().max()) < ATOL[dtype] * 10
    # twist_angle is the signed angle of that twist.
    angles = rot.twist_angle(rotmats, axis)
    close(angles, naive.twist_angle_naive(rotmats, axis), dtype, scale=10)
    close(rot.rotvec_to_rotmat(angles[..., None] * unit.to(dtype)), twist.double(), dtype, scale=10)
    assert bool((angles > -math.pi).all()) and bool((angles <= math.pi).all())


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_projection_twist_angle_matches_naive_and_differs_from_quaternion_twist(shape, dtype):
    rotmats = random_rotmats(shape, dtype, seed=21)
    axis = (torch.nn.functional.normalize(torch.randn(*shape, 3, generator=generator(22), dtype=torch.float64),
                                          dim=-1) * 0.7).to(dtype)
    close(rot.projection_twist_angle(rotmats, axis), naive.projection_twist_angle_naive(rotmats, axis), dtype, 10)
    # The example: 60 deg swing (about an axis orthogonal to f) then 90 deg twist about f.
    f = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    r = (rot.rotvec_to_rotmat(torch.tensor([math.radians(60), 0.0, 0.0], dtype=dtype))
         @ rot.rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.radians(90)], dtype=dtype)))
    assert math.degrees(float(rot.twist_angle(r, f))) == pytest.approx(90.0, abs=1e-3)
    assert math.degrees(float(rot.projection_twist_angle(r, f))) == pytest.approx(80.928, abs=1e-2)
    # A pure twist: both agree.
    pure = rot.rotvec_to_rotmat(torch.tensor([0.0, 0.0, 1.1], dtype=dtype))
    assert float(rot.projection_twist_angle(pure, f)) == pytest.approx(1.1, abs=1e-5)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_interpolate_matches_scipy_slerp(shape, dtype):
    a, b = random_rotmats(shape, dtype, seed=31), random_rotmats(shape, dtype, seed=32)
    fraction = torch.rand(shape, generator=generator(33), dtype=torch.float64).to(dtype)
    out = rot.geodesic_interpolate(a, b, fraction)
    close(out, naive.geodesic_interpolate_naive(a, b, fraction), dtype, scale=20)
    close(rot.geodesic_interpolate(a, b, torch.zeros(shape, dtype=dtype)), a.double(), dtype, scale=10)
    close(rot.geodesic_interpolate(a, b, torch.ones(shape, dtype=dtype)), b.double(), dtype, scale=10)
    # On the geodesic: the distances from both ends add up to the distance between them.
    d = rot.geodesic_distance(a, out) + rot.geodesic_distance(out, b)
    close(d, rot.geodesic_distance(a, b).double(), dtype, scale=100)


@pytest.mark.parametrize("dtype", DTYPES)
def test_swing_twist_of_pure_twist_and_pure_swing(dtype):
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=dtype)
    angles = torch.tensor([-2.0, -0.3, 0.0, 0.7, 3.0], dtype=dtype)
    pure_twist = rot.rotvec_to_rotmat(angles[:, None] * axis)
    swing, twist = rot.swing_twist(pure_twist, axis)
    close(twist, pure_twist.double(), dtype)
    close(swing, torch.eye(3, dtype=torch.float64).expand(5, 3, 3), dtype)
    close(rot.twist_angle(pure_twist, axis), angles.double(), dtype, scale=5)
    pure_swing = rot.rotvec_to_rotmat(torch.tensor([[0.4, 0.0, -1.1]], dtype=dtype))
    swing, twist = rot.swing_twist(pure_swing, axis)
    close(twist, torch.eye(3, dtype=torch.float64)[None], dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_swing_twist_singular_180_degree_swing(dtype):
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    rotvecs = torch.tensor([[math.pi, 0.0, 0.0], [0.0, -math.pi, 0.0]], dtype=dtype, requires_grad=True)
    rotmats = rot.rotvec_to_rotmat(rotvecs)
    swing, twist = rot.swing_twist(rotmats, axis)
    close(twist, torch.eye(3, dtype=torch.float64).expand(2, 3, 3), dtype)
    close(swing, rotmats.detach().double(), dtype)
    angle = rot.twist_angle(rotmats, axis)
    assert float(angle.detach().abs().max()) == 0.0
    (swing.sum() + twist.sum() + angle.sum()).backward()
    assert bool(torch.isfinite(rotvecs.grad).all())


def test_swing_twist_rejects_zero_axis():
    with pytest.raises(ValueError, match="zero-length"):
        rot.swing_twist(torch.eye(3), torch.zeros(3))


# ------------------------------------------------------------------------------------------------------------
# Mirroring
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_mirror(shape, dtype):
    rotvecs = random_rotvecs(shape, dtype, seed=14)
    rotmats = rot.rotvec_to_rotmat(rotvecs)
    points = torch.randn(*shape, 3, generator=generator(15), dtype=torch.float64).to(dtype)
    close(rot.mirror_rotvec(rotvecs), naive.mirror_rotvec_naive(rotvecs), dtype, scale=5)
    close(rot.mirror_rotmat(rotmats), naive.mirror_rotmat_naive(rotmats), dtype)
    close(rot.mirror_points(points), naive.mirror_points_naive(points), dtype)
    # Involutions.
    assert torch.equal(rot.mirror_rotvec(rot.mirror_rotvec(rotvecs)), rotvecs)
    assert torch.equal(rot.mirror_rotmat(rot.mirror_rotmat(rotmats)), rotmats)
    assert torch.equal(rot.mirror_points(rot.mirror_points(points)), points)
    # The axis-angle shortcut is the matrix definition, and mirroring commutes with rotating a point.
    close(rot.rotvec_to_rotmat(rot.mirror_rotvec(rotvecs)), rot.mirror_rotmat(rotmats).double(), dtype)
    rotated = (rotmats @ points[..., None])[..., 0]
    close((rot.mirror_rotmat(rotmats) @ rot.mirror_points(points)[..., None])[..., 0],
          rot.mirror_points(rotated).double(), dtype, scale=5)


# ------------------------------------------------------------------------------------------------------------
# Geodesic distance, rotation check
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_distance_matches_naive(shape, dtype):
    a, b = random_rotmats(shape, dtype, seed=16), random_rotmats(shape, dtype, seed=17)
    close(rot.geodesic_distance(a, b), naive.geodesic_distance_naive(a, b), dtype, scale=5)
    # Broadcasting against a single rotation.
    close(rot.geodesic_distance(a, b[..., :1, :, :] if shape else b), naive.geodesic_distance_naive(
        a, b[..., :1, :, :] if shape else b), dtype, scale=5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_distance_accurate_near_0_and_pi(dtype):
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64), dim=0)
    angles = torch.tensor([1e-7, 1e-4, math.pi - 1e-4, math.pi - 1e-6, math.pi], dtype=torch.float64)
    rotmats = rot.rotvec_to_rotmat((angles[:, None] * axis).to(dtype))
    distance = rot.geodesic_distance(torch.eye(3, dtype=dtype), rotmats)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(distance.double(), angles, atol=tol, rtol=1e-4 if dtype == torch.float32 else 1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_is_rotation_matrix(dtype):
    rotmats = random_rotmats((4, 5), dtype, seed=18)
    assert rot.is_rotation_matrix(rotmats).shape == (4, 5)
    assert bool(rot.is_rotation_matrix(rotmats).all())
    bad = torch.stack([rot.mirror_points(torch.eye(3, dtype=dtype)),      # reflection, det -1
                       1.01 * torch.eye(3, dtype=dtype),                    # scaled
                       torch.full((3, 3), float("nan"), dtype=dtype),      # NaN
                       torch.zeros(3, 3, dtype=dtype)])
    assert not bool(rot.is_rotation_matrix(bad).any())


# ------------------------------------------------------------------------------------------------------------
# Cameras
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_projections_match_naive(shape, dtype):
    g = generator(19)
    points = (torch.randn(*shape, 6, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 4.0],
              dtype=torch.float64)).to(dtype)
    cam = (torch.rand(*shape, 3, generator=g, dtype=torch.float64) * torch.tensor([300.0, 50.0, 50.0],
           dtype=torch.float64)).to(dtype)
    focal = (1000.0 + 100 * torch.rand(*shape, 2, generator=g, dtype=torch.float64)).to(dtype)
    principal = (300.0 + 10 * torch.rand(*shape, 2, generator=g, dtype=torch.float64)).to(dtype)
    close(rot.project_weak_perspective(points, cam), naive.project_weak_perspective_naive(points, cam), dtype,
          scale=1e3)
    close(rot.project_perspective(points, focal, principal),
          naive.project_perspective_naive(points, focal, principal), dtype, scale=1e3)


def test_perspective_clamps_depth():
    points = torch.tensor([[[0.1, 0.2, 0.0], [0.1, 0.2, -1.0], [0.1, 0.2, 2.0]]], requires_grad=True)
    uv = rot.project_perspective(points, torch.tensor([1000.0, 1000.0]), torch.tensor([320.0, 240.0]))
    assert bool(torch.isfinite(uv).all())
    torch.testing.assert_close(uv[0, 2], torch.tensor([320.0 + 50.0, 240.0 + 100.0]))
    uv.sum().backward()
    assert bool(torch.isfinite(points.grad).all())
    with pytest.raises(ValueError, match="min_depth"):
        rot.project_perspective(points, torch.ones(2), torch.ones(2), min_depth=0.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_viewing_ray_rotation_takes_the_optical_axis_onto_the_pixels_ray(dtype):
    g = generator(23)
    pixels = (torch.rand(3, 4, 2, generator=g, dtype=torch.float64) * torch.tensor([1920.0, 1080.0])).to(dtype)
    focal = (900.0 + 400.0 * torch.rand(3, 4, 2, generator=g, dtype=torch.float64)).to(dtype)
    principal = torch.tensor([960.0, 540.0], dtype=dtype)
    ray = rot.viewing_ray_rotmats(pixels, focal, principal)
    assert ray.dtype == dtype and ray.shape == (3, 4, 3, 3)
    assert bool(rot.is_rotation_matrix(ray).all())
    # the rotated optical axis, at any depth, projects onto the pixel
    axis_points = (ray[..., :, 2] * 2.5)[..., None, :]
    close(rot.project_perspective(axis_points, focal, principal)[..., 0, :], pixels.double(), dtype, scale=1e3)
    # minimal: no turn about the ray itself, i.e. the rotation axis is orthogonal to the optical axis
    close(rot.rotmat_to_rotvec(ray)[..., 2], np.zeros((3, 4)), dtype)
    close(rot.viewing_ray_rotmats(principal.expand(2, 2), focal[0, :2], principal), np.broadcast_to(np.eye(3),
          (2, 3, 3)), dtype)


def test_weak_fit_of_an_off_axis_object_is_its_rotation_relative_to_the_ray():
    """Why `viewing_ray_rotmats` exists: an object seen off the optical axis through a pinhole, fitted with a weak
    (orthographic) camera, gives R_ray^T R, not R. 15-25 degrees off axis (a head or hand near the edge of a phone's
    frame), the weak fit alone is off by about the ray's angle; R_ray R_fit is as close to R as the same fit of the
    same object on the optical axis is (what is left there is the pinhole's distortion of a 10 cm object at 1.5 m)."""
    g = generator(29)
    n = 64
    model = torch.randn(n, 30, 3, generator=g, dtype=torch.float64) * torch.tensor([0.07, 0.09, 0.05])  # a face
    true = rot.rotvec_to_rotmat(0.4 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    focal = torch.tensor([1000.0, 1000.0], dtype=torch.float64)
    principal = torch.tensor([640.0, 360.0], dtype=torch.float64)

    def weak_fit(centre):
        """The weak camera's rotation: the affine camera of least squares, then its nearest scaled rotation rows
        (exact on data that a weak camera made)."""
        pixels = rot.project_perspective(torch.einsum("nij,nkj->nki", true, model) + centre[:, None], focal, principal)
        centred = pixels - pixels.mean(1, keepdim=True)
        m = model - model.mean(1, keepdim=True)
        affine = centred.transpose(1, 2) @ m @ torch.linalg.inv(m.transpose(1, 2) @ m)          # (n, 2, 3)
        u, _, vt = torch.linalg.svd(affine, full_matrices=False)
        rows = u @ vt
        return torch.cat([rows, torch.linalg.cross(rows[:, 0], rows[:, 1])[:, None]], 1)

    angle = math.radians(15.0) + math.radians(10.0) * torch.rand(n, generator=g, dtype=torch.float64)
    heading = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    centre = torch.stack([torch.tan(angle) * torch.cos(heading), torch.tan(angle) * torch.sin(heading),
                          torch.ones(n, dtype=torch.float64)], -1) * 1.5
    on_axis = torch.linalg.vector_norm(centre, dim=-1)[:, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    fit = weak_fit(centre)
    ray = rot.viewing_ray_rotmats(rot.project_perspective(centre[:, None], focal, principal)[:, 0], focal, principal)
    error = lambda r: torch.rad2deg(rot.geodesic_distance(r, true))  # noqa: E731
    assert error(fit).mean() > 12.0, error(fit).mean()
    left = (error(ray @ fit) - error(weak_fit(on_axis))).abs()          # degrees, frame by frame
    assert left.mean() < 0.5 and left.max() < 1.5, (left.mean(), left.max())

# ------------------------------------------------------------------------------------------------------------
# Procrustes
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_recovers_known_similarity(shape, dtype):
    g = generator(20)
    src = torch.randn(*shape, 30, 3, generator=g, dtype=torch.float64)
    true_r = random_rotmats(shape, torch.float64, seed=21)
    true_t = torch.randn(*shape, 3, generator=g, dtype=torch.float64)
    true_s = 0.5 + torch.rand(shape, generator=g, dtype=torch.float64)
    dst = true_s[..., None, None] * (src @ true_r.transpose(-1, -2)) + true_t[..., None, :]
    aligned, r, t, s = rot.procrustes(src.to(dtype), dst.to(dtype))
    close(r, true_r, dtype, scale=10)
    close(t, true_t, dtype, scale=10)
    close(s, true_s, dtype, scale=10)
    close(aligned, dst, dtype, scale=20)
    # Without scale: a rigid transform is recovered with s == 1.
    rigid_dst = src @ true_r.transpose(-1, -2) + true_t[..., None, :]
    aligned, r, t, s = rot.procrustes(src.to(dtype), rigid_dst.to(dtype), scale=False)
    close(r, true_r, dtype, scale=10)
    assert bool((s == 1).all())


@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_matches_naive_with_noise_weights_and_reflection(dtype):
    g = generator(22)
    src = torch.randn(4, 25, 3, generator=g, dtype=torch.float64)
    dst = src @ random_rotmats((4,), torch.float64, 23).transpose(-1, -2) + 0.1 * torch.randn(
        4, 25, 3, generator=g, dtype=torch.float64)
    dst[1] = rot.mirror_points(dst[1])  # the best orthogonal map is a reflection: R must stay proper
    weights = torch.rand(4, 25, generator=g, dtype=torch.float64)
    for scale in (True, False):
        for w in (None, weights):
            result = rot.procrustes(src.to(dtype), dst.to(dtype), scale=scale,
                                    weights=None if w is None else w.to(dtype))
            expected = naive.procrustes_naive(src, dst, scale=scale, weights=w)
            for actual, want in zip(result, expected):
                close(actual, want, dtype, scale=50)
            assert bool((torch.linalg.det(result[1]) > 0).all())
    # Zero weight on corrupted points: the transform of the clean points is still exact.
    clean = src[0] @ random_rotmats((), torch.float64, 24).T
    corrupted = clean.clone()
    corrupted[:5] += 10.0
    w = torch.ones(25, dtype=torch.float64)
    w[:5] = 0
    aligned, *_ = rot.procrustes(src[0].to(dtype), corrupted.to(dtype), weights=w.to(dtype))
    close(aligned[5:], clean[5:], dtype, scale=20)


def test_procrustes_rejects_bad_weights():
    src = torch.randn(5, 3)
    with pytest.raises(ValueError, match="sum to 0"):
        rot.procrustes(src, src, weights=torch.zeros(5))
    with pytest.raises(ValueError, match="non-negative"):
        rot.procrustes(src, src, weights=-torch.ones(5))
    with pytest.raises(ValueError, match="same N"):
        rot.procrustes(src, torch.randn(6, 3))


# ------------------------------------------------------------------------------------------------------------
# Gradients
# ------------------------------------------------------------------------------------------------------------

def test_rotvec_to_rotmat_gradients_at_zero():
    zero = torch.zeros(3, dtype=torch.float64)
    jacobian = torch.autograd.functional.jacobian(rot.rotvec_to_rotmat, zero)
    # dR/dv_k at v = 0 is the k-th generator [e_k]x.
    generators = torch.zeros(3, 3, 3, dtype=torch.float64)
    generators[2, 1, 0], generators[1, 2, 0] = 1, -1
    generators[0, 2, 1], generators[2, 0, 1] = 1, -1
    generators[1, 0, 2], generators[0, 1, 2] = 1, -1
    torch.testing.assert_close(jacobian, generators)
    for point in (zero, torch.full((3,), 1e-9, dtype=torch.float64), random_rotvecs((), torch.float64, 25)):
        assert torch.autograd.gradcheck(rot.rotvec_to_rotmat, (point.clone().requires_grad_(),))
    for dtype in DTYPES:
        rotvecs = torch.zeros(4, 3, dtype=dtype, requires_grad=True)
        rot.rotvec_to_rotmat(rotvecs).square().sum().backward()
        assert bool(torch.isfinite(rotvecs.grad).all())


@pytest.mark.parametrize("dtype", DTYPES)
def test_geodesic_loss_gradient_finite_at_identity_and_pi(dtype):
    target = torch.eye(3, dtype=dtype)
    for rotvecs in (torch.zeros(2, 3, dtype=dtype), torch.tensor([[math.pi, 0, 0]], dtype=dtype)):
        rotvecs.requires_grad_(True)
        loss = rot.geodesic_distance(rot.rotvec_to_rotmat(rotvecs), target).sum()
        loss.backward()
        assert bool(torch.isfinite(rotvecs.grad).all())
    # Away from the identity the gradient of the distance is the unit rotation direction.
    rotvecs = torch.tensor([0.3, -0.4, 0.5], dtype=torch.float64, requires_grad=True)
    rot.geodesic_distance(rot.rotvec_to_rotmat(rotvecs), torch.eye(3, dtype=torch.float64)).backward()
    torch.testing.assert_close(rotvecs.grad, rotvecs.detach() / rotvecs.detach().norm())


def test_gradcheck_float64_kernels():
    rotvecs = random_rotvecs((3,), torch.float64, 26).requires_grad_()
    axis = torch.tensor([0.2, 0.9, -0.1], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda v: rot.rotmat_to_rotvec(rot.rotvec_to_rotmat(v)), (rotvecs,))
    assert torch.autograd.gradcheck(lambda v: rot.swing_twist(rot.rotvec_to_rotmat(v), axis), (rotvecs,))
    assert torch.autograd.gradcheck(lambda v: rot.twist_angle(rot.rotvec_to_rotmat(v), axis), (rotvecs,))
    points = torch.randn(2, 6, 3, generator=generator(27), dtype=torch.float64)
    dst = points @ rot.rotvec_to_rotmat(rotvecs.detach()[:2]).transpose(-1, -2) + 0.05 * torch.randn(
        2, 6, 3, generator=generator(28), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: rot.procrustes(p, dst)[0], (points.requires_grad_(),))


# ------------------------------------------------------------------------------------------------------------
# Input validation
# ------------------------------------------------------------------------------------------------------------

def test_errors_say_what_is_wrong():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        rot.rotvec_to_rotmat(torch.zeros(5, 4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rot.rotmat_to_rotvec(torch.zeros(3, 4))
    with pytest.raises(TypeError, match="torch.as_tensor"):
        rot.rotvec_to_rotmat(np.zeros(3))
    with pytest.raises(TypeError, match="floating-point"):
        rot.rotvec_to_quat(torch.zeros(3, dtype=torch.int64))


def test_dtype_and_layout_preserved():
    for dtype in DTYPES:
        rotvecs = random_rotvecs((2, 3), dtype, 29)
        for out in (rot.rotvec_to_rotmat(rotvecs), rot.rotvec_to_quat(rotvecs), rot.mirror_rotvec(rotvecs)):
            assert out.dtype == dtype
    # rotvec_to_rotmat returns a strided view; it must behave like any tensor.
    rotmats = rot.rotvec_to_rotmat(random_rotvecs((4, 5), torch.float32, 30))
    torch.testing.assert_close(rotmats.reshape(20, 9), rotmats.contiguous().view(20, 9))


# ---- rotations between directions and frames from directions (the closed-form IK's kernels) ------------------

def test_direction_kernels_match_their_naive_twins():
    from tamaththul3d.kinematics import naive
    from tamaththul3d.kinematics.rotations import (fractional_rotation, frame_from, frame_from_xz, rotmat_between,
                                                   rotvec_to_rotmat,
                                                   rotvec_between, signed_angle)
    g = torch.Generator().manual_seed(11)
    src, dst = torch.randn(4, 5, 3, generator=g, dtype=torch.float64), torch.randn(4, 5, 3, generator=g,
                                                                                    dtype=torch.float64)
    dst[0, 0] = -2.5 * src[0, 0]  # opposite directions: a half turn about an axis orthogonal to src
    got = rotvec_between(src, dst)
    np.testing.assert_allclose(got.numpy(), naive.rotvec_between_naive(src.numpy(), dst.numpy()), atol=1e-9)
    unit = lambda v: v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)  # noqa: E731
    turned = (rotmat_between(src, dst) @ unit(src)[..., None])[..., 0]
    np.testing.assert_allclose(turned.numpy(), unit(dst).numpy(), atol=1e-9)  # src lands on dst
    dst[0, 0] = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)  # frames need non-parallel directions
    np.testing.assert_allclose(frame_from(src, dst).numpy(), naive.frame_from_naive(src.numpy(), dst.numpy()),
                               atol=1e-12)
    np.testing.assert_allclose(frame_from_xz(src, dst).numpy(), naive.frame_from_xz_naive(src.numpy(), dst.numpy()),
                               atol=1e-12)
    frames = frame_from(src, dst)
    assert torch.allclose(torch.linalg.det(frames), torch.ones(4, 5, dtype=torch.float64))  # right-handed
    rot = rotvec_to_rotmat(torch.randn(4, 5, 3, generator=g, dtype=torch.float64))
    np.testing.assert_allclose(fractional_rotation(rot, 0.3).numpy(), naive.fractional_rotation_naive(rot.numpy(), 0.3),
                               atol=1e-9)
    axis = unit(torch.randn(4, 5, 3, generator=g, dtype=torch.float64))
    a = unit(torch.linalg.cross(axis, src))           # orthogonal to the axis, as the kernel requires
    b = unit(torch.linalg.cross(axis, dst))
    np.testing.assert_allclose(signed_angle(a, b, axis).numpy(), naive.signed_angle_naive(a.numpy(), b.numpy(),
                                                                                          axis.numpy()), atol=1e-9)
    # float32 keeps its dtype
    assert rotvec_between(src.float(), dst.float()).dtype == torch.float32


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cross_rows_equals_torch_cross_for_each_row(dtype):
    """The component-wise vector x row of the rotation fits' Jacobians, against torch.linalg.cross broadcast over
    the rows, on any batch shape."""
    gen = torch.Generator().manual_seed(0)
    vectors = torch.randn(4, 2, 3, generator=gen, dtype=dtype)
    rows = torch.randn(4, 2, 7, 3, generator=gen, dtype=dtype)
    expected = torch.linalg.cross(vectors[..., None, :].expand_as(rows), rows, dim=-1)
    torch.testing.assert_close(rot.cross_rows(vectors, rows), expected)
    assert rot.cross_rows(vectors[0, 0], rows[0, 0]).shape == (7, 3)
