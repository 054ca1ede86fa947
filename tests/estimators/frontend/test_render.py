"""The ellipsoid renderer: analytic depths, culling, chunking, views, and a real MANN dog."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.frontend import render as render_module
from estimators.frontend.camera import PinholeCamera
from estimators.frontend.render import (
    BodyModel,
    look_at,
    random_views,
    render,
    views_inside,
    world_to_camera,
)
from tests.conftest import require_data

SMALL = PinholeCamera(fx=100.0, fy=100.0, cx=32.0, cy=32.0, width=64, height=64)


def sphere_body(radius: float) -> BodyModel:
    return BodyModel(np.array([0]), np.array([0]), np.array([radius]), np.array([[0.5, 0.5, 0.5]]))


def test_sphere_depth_and_silhouette_are_analytic():
    out = render(np.array([[[0.0, 0.0, 2.0]]]), sphere_body(0.5), SMALL)
    assert np.isclose(out.depth[0, 32, 32], 1.5, atol=1e-5)
    # the silhouette is the disc of angular radius asin(r / d)
    radius_px = 100.0 * np.tan(np.arcsin(0.25))
    assert abs(out.mask[0].sum() / (np.pi * radius_px**2) - 1) < 0.03
    # depth at an off-centre pixel: nearest root of |z d - c| = r
    d = np.array([(40 - 32) / 100.0, (30 - 32) / 100.0, 1.0])
    c = np.array([0, 0, 2.0])
    a, b, cc = d @ d, d @ c, c @ c - 0.25
    assert np.isclose(out.depth[0, 30, 40], (b - np.sqrt(b * b - a * cc)) / a, atol=1e-5)
    assert (out.depth[0][~out.mask[0]] == 0).all() and (out.colour[0][~out.mask[0]] == 0).all()


def test_bone_ellipsoid_and_nearest_surface():
    # a bone along x at depth 3 and a sphere in front of part of it
    points = np.array([[[-0.5, 0.0, 3.0], [0.5, 0.0, 3.0], [0.2, 0.0, 2.0]]])
    body = BodyModel(np.array([0, 2]), np.array([1, 2]), np.array([0.1, 0.1]), np.ones((2, 3)) * 0.5, overhang=0.0)
    out = render(points, body, SMALL)
    assert np.isclose(out.depth[0, 32, 32], 2.9, atol=1e-5)  # bone's near surface on the axis
    # the sphere's centre projects to u = 32 + 100 * 0.2 / 2 = 42; nearest root of |z d - c| = r
    d, c = np.array([0.1, 0.0, 1.0]), np.array([0.2, 0.0, 2.0])
    a, b, cc = d @ d, d @ c, c @ c - 0.01
    assert np.isclose(out.depth[0, 32, 42], (b - np.sqrt(b * b - a * cc)) / a, atol=1e-5)
    assert out.depth[0, 32, 42] < 2.0
    # the bone's long semi-axis is 0.5 m: its tip at x = 0.5 m projects to u = 32 + 100 / 6
    row = out.mask[0, 32]
    assert row[32 + 16] and not row[32 + 18]


def test_culling_and_chunking_do_not_change_the_image(monkeypatch):
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.6, -0.6, 2.0], [0.6, 0.6, 3.0], size=(5, 6, 3))
    body = BodyModel.from_parents([-1, 0, 1, 2, 1, 4], radius=0.05)
    a = render(pts, body, SMALL, chunk=2)
    b = render(pts, body, SMALL, chunk=5)
    full = np.tile(np.array([[0, SMALL.height - 1, 0, SMALL.width - 1]]), (5, 1))
    monkeypatch.setattr(render_module, "_boxes", lambda centre, bound, camera: full[: centre.shape[0]])
    c = render(pts, body, SMALL, chunk=3)
    for x, y in [(a, b), (a, c)]:
        assert np.array_equal(x.mask, y.mask)
        assert np.allclose(x.depth, y.depth, atol=1e-6) and np.allclose(x.colour, y.colour, atol=1e-6)


def test_bad_inputs_are_clear_errors():
    body = sphere_body(0.1)
    with pytest.raises(ValueError, match="non-finite"):
        render(np.array([[[0.0, np.nan, 2.0]]]), body, SMALL)
    with pytest.raises(ValueError, match="shape"):
        render(np.zeros((2, 3)), body, SMALL)
    with pytest.raises(ValueError, match="radii"):
        BodyModel(np.array([0]), np.array([0]), np.array([-1.0]), np.zeros((1, 3)))


def test_look_at_and_random_views():
    rng = np.random.default_rng(1)
    targets = rng.normal(size=(50, 3))
    rot, eye = random_views(targets, rng, distance=(2.0, 3.0), target_jitter=0.0, roll_deg=0.0)
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0)
    cam = world_to_camera(targets[:, None], rot, eye)[:, 0]
    assert np.allclose(cam[:, :2], 0, atol=1e-12)  # the target lies on the optical axis
    assert ((cam[:, 2] >= 2.0) & (cam[:, 2] <= 3.0)).all()
    # y points down: a point above the target has negative camera y
    above = world_to_camera((targets + [0, 0.1, 0])[:, None], rot, eye)[:, 0]
    assert (above[:, 1] < 0).all()
    r = look_at(np.array([0.0, 0.0, -2.0]), np.zeros(3))
    assert np.allclose(r[2], [0, 0, 1])
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.array([0.0, 2.0, 0.0]), np.zeros(3))
    pts = np.array([[[0.0, 0.0, 2.0]], [[5.0, 0.0, 2.0]], [[0.0, 0.0, -1.0]]])
    assert views_inside(pts, SMALL).tolist() == [True, False, False]


def test_real_mann_pose_renders_as_a_dog(tmp_path):
    from PIL import Image

    from estimators.frontend.synthetic import SyntheticRGBD, mann_poses

    clip = require_data("mann-dog", "test") / "D1_001_KAN01_001.bvh"
    pool = mann_poses(clip, step=200)
    data = SyntheticRGBD(pool)
    frames = data.render(pose_index=[0, 1, 2], seed=5)
    cam = data.camera
    for i in range(3):
        mask = frames.mask[i]
        assert 500 < mask.sum() < 0.5 * mask.size
        uv = np.rint(cam.project(frames.joints[i])).astype(int)
        assert cam.contains(uv).all()
        # every joint lies inside the body: its pixel is on the silhouette, behind the visible surface
        grown = mask | np.roll(mask, 1, 0) | np.roll(mask, -1, 0) | np.roll(mask, 1, 1) | np.roll(mask, -1, 1)
        assert grown[uv[:, 1], uv[:, 0]].all()
        on = mask[uv[:, 1], uv[:, 0]]
        assert (frames.rgbd[i, uv[on, 1], uv[on, 0], 3] <= frames.joints[i, on, 2] + 1e-3).all()
        assert np.isfinite(frames.rgbd[i]).all()
    picture = np.concatenate([(frames.rgbd[i, ..., :3] * 255).astype(np.uint8) for i in range(3)], axis=1)
    path = tmp_path / "mann_dog.png"
    Image.fromarray(picture).save(path)
    assert path.stat().st_size > 1000
