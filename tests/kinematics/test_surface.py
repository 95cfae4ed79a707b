"""kinematics.surface against slow twins and synthetic ground truth: spheres at known distances, a vertex pushed a
known depth inside, and convex regions against scipy's Delaunay point location."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull, Delaunay

from tamaththul3d.kinematics.surface import (
    PART_JOINTS, REGION_DIRECTIONS, in_convex_region, part_vertex_ids, signed_distances, vertex_normals,
)


def sphere_mesh(n: int = 400, radius: float = 1.0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3), faces (F, 3)): a Fibonacci-sphere triangulation, faces counter-clockwise from outside."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5 ** 0.5) * k
    unit = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    faces = ConvexHull(unit).simplices.copy()
    normal = np.cross(unit[faces[:, 1]] - unit[faces[:, 0]], unit[faces[:, 2]] - unit[faces[:, 0]])
    flip = (normal * unit[faces].mean(1)).sum(-1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return radius * unit + np.asarray(centre), faces


def naive_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    out = np.zeros_like(vertices)
    for a, b, c in faces:
        n = np.cross(vertices[b] - vertices[a], vertices[c] - vertices[a])
        for v in (a, b, c):
            out[v] += n
    length = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(length > 0, out / np.where(length > 0, length, 1.0), 0.0)


def naive_signed_distances(points: np.ndarray, surface: np.ndarray, normals: np.ndarray) -> np.ndarray:
    out = np.zeros(len(points))
    for i, p in enumerate(points):
        best = min(range(len(surface)), key=lambda j: np.linalg.norm(p - surface[j]))
        along = float(np.dot(p - surface[best], normals[best]))
        out[i] = along if along < 0 else float(np.linalg.norm(p - surface[best]))
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vertex_normals_match_naive_and_point_out_of_a_sphere(dtype):
    rng = np.random.default_rng(0)
    vertices, faces = sphere_mesh(200)
    batch = vertices[None] * rng.uniform(0.5, 2.0, (3, 1, 1)) + rng.normal(0, 0.01, (3,) + vertices.shape)
    fast = vertex_normals(torch.from_numpy(batch).to(dtype), faces).double().numpy()
    for b in range(3):
        np.testing.assert_allclose(fast[b], naive_vertex_normals(batch[b], faces), atol=1e-5)
    radial = (fast[0] * vertices).sum(-1) / np.linalg.norm(vertices, axis=-1)
    assert radial.min() > 0.95


def test_signed_distances_match_naive_on_random_points():
    rng = np.random.default_rng(1)
    surface, faces = sphere_mesh(150, 0.1)
    normals = naive_vertex_normals(surface, faces)
    points = rng.normal(0, 0.1, (2, 3, 40, 3))
    fast = signed_distances(points, surface, normals)
    assert fast.shape == (2, 3, 40)
    for index in np.ndindex(2, 3):
        np.testing.assert_allclose(fast[index], naive_signed_distances(points[index], surface, normals), atol=1e-12)


def test_sphere_at_known_gap_and_vertex_pushed_known_depth_inside():
    head, head_faces = sphere_mesh(2000, 0.09)                 # ~4 mm vertex spacing, as the stand-in's head
    head_normals = naive_vertex_normals(head, head_faces)
    rng = np.random.default_rng(2)
    for gap in (0.005, 0.03, 0.2):
        hand, _ = sphere_mesh(300, 0.04, centre=(0.0, 0.0, 0.09 + gap + 0.04))
        d = signed_distances(hand, head, head_normals).min()
        assert gap <= d + 1e-9 < gap + 0.003, (gap, d)          # discretisation: above, by < the vertex spacing
    for depth in rng.uniform(0.002, 0.02, 4):
        hand, _ = sphere_mesh(300, 0.04, centre=(0.0, 0.0, 0.09 + 0.001 + 0.04))
        direction = hand[np.argmin(hand[:, 2])] / np.linalg.norm(hand[np.argmin(hand[:, 2])])
        pushed = hand.copy()
        pushed[np.argmin(hand[:, 2])] = (0.09 - depth) * direction
        d = signed_distances(pushed, head, head_normals).min()
        assert d == pytest.approx(-depth, abs=0.5e-3), (depth, d)


def test_in_convex_region_matches_delaunay_away_from_the_boundary():
    rng = np.random.default_rng(3)
    region = rng.normal(0, 50.0, (6, 30, 2)) + 200.0
    region[0, :5] = np.nan                                     # NaN region points are left out
    points = rng.normal(200.0, 80.0, (6, 100, 2))
    points[1, :3] = np.nan                                     # NaN points are outside
    inside = in_convex_region(points, region)
    for f in range(6):
        r = region[f][np.isfinite(region[f]).all(-1)]
        hull = ConvexHull(r)
        # distance to the hull boundary: max over facets of (n . p + c); the support polygon reaches at most
        # L sin(pi / K) beyond an edge of length L
        margin = (points[f] @ hull.equations[:, :2].T + hull.equations[:, 2]).max(-1)
        edges = np.linalg.norm(r[hull.simplices[:, 0]] - r[hull.simplices[:, 1]], axis=-1)
        clear = np.isfinite(margin) & (np.abs(margin) > edges.max() * np.sin(np.pi / REGION_DIRECTIONS))
        expected = Delaunay(r).find_simplex(np.nan_to_num(points[f])) >= 0
        np.testing.assert_array_equal(inside[f][clear], expected[clear])
        assert 5 < clear.sum() and 0 < expected[clear].sum() < clear.sum()
    assert not inside[1, :3].any()
    assert not in_convex_region(points[:1], np.full((1, 2, 2), 1.0)).any()   # fewer than 3 region points


def test_part_vertex_ids_of_the_standin(tmp_path):
    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.kinematics.standin import write_standin_model

    model = load_body_model(write_standin_model(tmp_path))
    parts = part_vertex_ids(model)
    assert set(parts) == set(PART_JOINTS)
    np.testing.assert_array_equal(parts["left_hand"], np.sort(model.hand_vertex_ids["left"]))
    owner = model.lbs_weights.argmax(-1)
    for name in ("head", "torso"):
        assert np.isin(owner[parts[name]], PART_JOINTS[name]).all() and len(parts[name]) > 500
    assert not np.intersect1d(parts["head"], parts["torso"]).size
    assert not np.intersect1d(parts["left_hand"], parts["head"]).size


def test_vertex_normals_at_some_vertices_are_the_whole_mesh_normals_there():
    """`vertex_normals_at` against its slow twin, `vertex_normals` of the whole mesh, on a random closed mesh
    (the convex hull of points on a sphere, jittered per frame) in a batch of frames, at random vertices (repeats
    included)."""
    from tamaththul3d.kinematics.surface import incident_faces, vertex_normals, vertex_normals_at

    rng = np.random.default_rng(7)
    points = rng.normal(size=(80, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    faces = ConvexHull(points).simplices
    verts = torch.from_numpy(points[None] * rng.uniform(0.8, 1.2, (3, len(points), 1)))
    ids = rng.integers(0, len(points), (3, 17))
    incident = incident_faces(faces, len(points))
    assert (incident >= 0).sum() == 3 * len(faces)
    want = torch.take_along_dim(vertex_normals(verts, faces), torch.from_numpy(ids)[..., None], 1)
    torch.testing.assert_close(vertex_normals_at(verts, faces, incident, ids), want)
