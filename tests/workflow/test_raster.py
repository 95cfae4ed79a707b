"""The CPU z-buffer: silhouettes of known shapes (IoU), depth order, the chunked kernel against a naive twin, and
the SMPL-X mesh's silhouette against OpenCV's polygon fill of every projected triangle."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from tamaththul3d.workflow.tools.raster import rasterize, shade, vertex_normals


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def disc_mesh(cx: float, cy: float, r: float, n: int = 256, z: float = 2.0):
    """A triangle fan approximating a disc: (V, 2) screen, (V,) depth, (n, 3) faces (centre = vertex 0)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    screen = np.concatenate([[[cx, cy]], np.stack([cx + r * np.cos(t), cy + r * np.sin(t)], 1)])
    faces = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    return screen, np.full(n + 1, z), faces


def naive_rasterize(screen, depth, faces, width, height):
    """The obvious twin: per triangle, test every pixel centre of the image; keep the nearer (first on ties)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(float)
    zbuf = np.full((height, width), np.inf)
    fbuf = np.full((height, width), -1)
    for f, (i, j, k) in enumerate(faces):
        a, b, c = screen[i], screen[j], screen[k]
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(area) < 1e-12:
            continue
        l0 = ((c[0] - b[0]) * (ys - b[1]) - (c[1] - b[1]) * (xs - b[0])) / area
        l1 = ((a[0] - c[0]) * (ys - c[1]) - (a[1] - c[1]) * (xs - c[0])) / area
        l2 = 1 - l0 - l1
        inside = (l0 >= -1e-6) & (l1 >= -1e-6) & (l2 >= -1e-6)
        z = l0 * depth[i] + l1 * depth[j] + l2 * depth[k]
        better = inside & (z < zbuf)
        zbuf[better], fbuf[better] = z[better], f
    return fbuf, zbuf


@pytest.mark.parametrize("centre,radius", [((160.3, 120.7), 60.0), ((20.0, 30.0), 45.0), ((300.5, 10.2), 80.0)])
def test_disc_silhouette_iou(centre, radius):
    """A disc, also partly outside the image: the covered pixels are the pixel centres inside the circle."""
    screen, depth, faces = disc_mesh(*centre, radius)
    r = rasterize(screen, depth, faces, 320, 240)
    ys, xs = np.mgrid[0:240, 0:320]
    truth = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2 <= radius ** 2
    assert iou(r.mask, truth) > 0.99
    assert np.allclose(r.depth[r.mask], 2.0) and np.isinf(r.depth[~r.mask]).all()
    assert np.allclose(r.bary[r.mask].sum(-1), 1.0, atol=1e-5)


def test_nearer_surface_wins_whatever_the_order():
    """Two overlapping squares at different depths: the overlap shows the nearer one in either face order."""
    sq = lambda x0, y0, s: np.array([[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]], float)
    screen = np.concatenate([sq(20, 20, 60), sq(50, 50, 60)])
    depth = np.array([3.0] * 4 + [2.0] * 4)           # the second square is nearer
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    for order in ([0, 1, 2, 3], [2, 3, 0, 1]):
        r = rasterize(screen, depth, faces[order], 128, 128)
        nearer = {order.index(2), order.index(3)}
        assert set(np.unique(r.face[60:80, 60:80])) <= nearer       # overlap: the near square
        assert set(np.unique(r.face[25:45, 25:45])) <= set(range(4)) - nearer   # far square alone
        assert r.mask.sum() == 61 * 61 * 2 - 31 * 31    # pixel centres of the union, edges included


def test_tilted_plane_depth_is_interpolated():
    """A triangle whose depth rises along x: the buffer holds the plane's depth at each pixel centre."""
    screen = np.array([[10.0, 10.0], [90.0, 10.0], [10.0, 90.0]])
    depth = np.array([1.0, 9.0, 1.0])                  # z = 1 + (u - 10) / 10
    r = rasterize(screen, depth, np.array([[0, 1, 2]]), 100, 100)
    ys, xs = np.nonzero(r.mask)
    np.testing.assert_allclose(r.depth[ys, xs], 1 + (xs - 10) / 10, atol=1e-4)


@pytest.mark.parametrize("max_candidates", [50, 2_000_000])
def test_chunked_kernel_matches_naive_twin(max_candidates):
    """Random overlapping triangles (both windings, some partly off-image, one degenerate): same depth buffer
    as the per-triangle twin, and the same face wherever the nearest surface is unique."""
    rng = np.random.default_rng(3)
    n = 60
    centres = rng.uniform(-10, 90, (n, 1, 2))
    screen = (centres + rng.normal(scale=12, size=(n, 3, 2))).reshape(-1, 2)
    screen[5] = screen[4]  # a degenerate (zero-area) triangle
    screen[3] = screen[4]
    depth = np.repeat(rng.uniform(1, 5, n), 3) + rng.normal(scale=0.2, size=3 * n)
    faces = np.arange(3 * n).reshape(n, 3)
    r = rasterize(screen, depth, faces, 80, 64, max_candidates=max_candidates)
    f_ref, z_ref = naive_rasterize(screen, depth, faces, 80, 64)
    assert (r.mask == (f_ref >= 0)).all()
    np.testing.assert_allclose(r.depth[r.mask], z_ref[r.mask], atol=1e-5)
    assert (r.face == f_ref).mean() > 0.995  # differs only on exact depth ties (shared points)


def test_non_finite_vertices_and_bad_shapes():
    screen, depth, faces = disc_mesh(50, 50, 20, n=16)
    screen[3] = np.nan
    r = rasterize(screen, depth, faces, 100, 100)
    assert 0 < r.mask.sum() < np.pi * 20 ** 2  # the two triangles with the NaN vertex are skipped, not the rest
    with pytest.raises(ValueError, match=r"\(V, 2\)"):
        rasterize(screen[:, :1], depth, faces, 100, 100)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        rasterize(screen, depth, faces[:, :2], 100, 100)


def test_shading_follows_the_normal():
    """A headlight: a surface facing the camera is bright, one seen edge-on is at the ambient level."""
    screen = np.array([[0.0, 0.0], [40.0, 0.0], [0.0, 40.0]])
    faces = np.array([[0, 1, 2]])
    r = rasterize(screen, np.ones(3), faces, 50, 50)
    facing = shade(r, faces, np.tile([0.0, 0.0, -1.0], (3, 1)), np.ones((3, 3)), ambient=0.3)
    edge_on = shade(r, faces, np.tile([1.0, 0.0, 0.0], (3, 1)), np.ones((3, 3)), ambient=0.3)
    assert np.allclose(facing[r.mask], 1.0) and np.allclose(edge_on[r.mask], 0.3)
    assert (facing[~r.mask] == 0).all()
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    n = vertex_normals(v, np.array([[0, 1, 2], [0, 2, 3]]))
    # vertex 1 touches only the z-facing face, vertex 3 only the x-facing one, vertices 0 and 2 both
    np.testing.assert_allclose(n[1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(n[3], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(n[0], [1 / np.sqrt(2), 0, 1 / np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


def test_smplx_mesh_silhouette_matches_polygon_fill(body_model):
    """The posed stand-in SMPL-X mesh (body, hands, face) projected with the release camera: the z-buffer's
    silhouette against the union of every projected triangle filled by OpenCV (an independent rasteriser).

    OpenCV's fill also takes pixels a triangle only touches (its convention), ours takes pixel centres inside:
    so ours lies within OpenCV's, OpenCV's within ours grown by one pixel, and they differ on the boundary only
    (the silhouette of thin fingers has a long boundary, hence IoU ~0.93 rather than ~1)."""
    from bundle_fixtures import IMAGE_H, IMAGE_W, smoothed_table

    from tamaththul3d.workflow.release.export import mesh_vertices, smplx_parameters
    from tamaththul3d.workflow.release.projection import project_rows

    table = smoothed_table("v", 3, seed=5)
    params = smplx_parameters(table)
    uv, depth = project_rows(mesh_vertices(body_model, params), params)
    faces = np.asarray(body_model.faces)
    for i in range(3):
        r = rasterize(uv[i], depth[i], faces, IMAGE_W, IMAGE_H)
        truth = np.zeros((IMAGE_H, IMAGE_W), np.uint8)
        shift = 4  # sub-pixel vertex positions, 1/16 px
        polys = np.round(uv[i][faces] * (1 << shift)).astype(np.int32)
        cv2.fillPoly(truth, list(polys), 1, lineType=cv2.LINE_4, shift=shift)
        truth = truth.astype(bool)
        ours = r.mask
        grown = cv2.dilate(ours.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert ours.sum() > 3000  # the signer is in view
        assert (ours & ~truth).sum() < 0.01 * ours.sum()
        assert (truth & ~grown).sum() < 0.005 * truth.sum()
        assert iou(ours, truth) > 0.9
