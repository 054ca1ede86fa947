"""Camera, crop and depth normalisation: exact round trips, edge cases, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.frontend.camera import PinholeCamera
from estimators.frontend.crop import crop_rgbd, crop_transform
from estimators.frontend.depth import DepthNormalisation
from estimators.frontend.encoding import decode_joints, encode_joints


def random_mask(rng: np.random.Generator, h: int = 424, w: int = 512) -> np.ndarray:
    m = np.zeros((h, w), bool)
    r0, c0 = rng.integers(0, h), rng.integers(0, w)
    r1, c1 = rng.integers(r0, h), rng.integers(c0, w)
    m[r0 : r1 + 1, c0 : c1 + 1] = rng.random((r1 - r0 + 1, c1 - c0 + 1)) < 0.7
    m[r0, c0] = True
    return m


def test_camera_round_trip_and_errors():
    rng = np.random.default_rng(0)
    cam = PinholeCamera()
    p = rng.uniform([-2, -2, 0.5], [2, 2, 8], size=(5, 7, 3))
    uv = cam.project(p)
    assert np.allclose(cam.backproject(uv, p[..., 2]), p, rtol=0, atol=1e-12)
    assert np.allclose(cam.project(np.array([0.0, 0.0, 3.0])), [cam.cx, cam.cy])
    with pytest.raises(ValueError, match="in front"):
        cam.project(np.array([0.0, 0.0, -1.0]))
    with pytest.raises(ValueError, match="focal"):
        PinholeCamera(fx=-1.0)
    with pytest.raises(ValueError, match="shape"):
        cam.backproject(uv, p[..., 2][..., :3])


def test_crop_points_round_trip_random_masks():
    rng = np.random.default_rng(1)
    for _ in range(50):
        mask = random_mask(rng)
        t = crop_transform(mask)
        pts = rng.uniform(-50, 600, size=(30, 2))
        back = t.inverse(t.forward(pts))
        assert np.allclose(back, pts, rtol=0, atol=1e-9)
        # the mask's box maps inside the padded output square
        r0, r1, c0, c1 = t.box
        corners = t.forward(np.array([[c0, r0], [c1, r1]], float))
        assert (corners >= -0.5).all() and (corners <= 255.5).all()


@pytest.mark.parametrize(
    "shape",
    ["row", "column", "pixel", "corner", "full", "right_edge"],
)
def test_crop_edge_masks(shape):
    h, w = 424, 512
    m = np.zeros((h, w), bool)
    if shape == "row":
        m[200, 10:400] = True
    elif shape == "column":
        m[:, 300] = True  # touches top and bottom border
    elif shape == "pixel":
        m[0, w - 1] = True
    elif shape == "corner":
        m[:30, :5] = True
    elif shape == "full":
        m[:] = True
    else:
        m[100:120, w - 3 :] = True
    image = np.random.default_rng(2).random((h, w, 4)).astype(np.float32)
    out = crop_rgbd(image, m)
    assert out.image.shape == (256, 256, 4) and out.mask.shape == (256, 256)
    assert out.mask.any()
    assert np.all(out.image[~out.mask] == 0)
    pts = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [123.4, 56.7]])
    assert np.allclose(out.transform.inverse(out.transform.forward(pts)), pts, rtol=0, atol=1e-9)
    # the square's scale: side pixels of the box become 256*256/293 output pixels
    side = int(out.transform.side)
    assert np.isclose(out.transform.scale * side, 256 * 256 / 293)


def test_crop_empty_mask_is_a_clear_error():
    with pytest.raises(ValueError, match="empty"):
        crop_transform(np.zeros((10, 10), bool))
    masks = np.ones((3, 10, 10), bool)
    masks[1] = False
    with pytest.raises(ValueError, match="image 1"):
        crop_rgbd(np.zeros((3, 10, 10, 4)), masks)
    with pytest.raises(ValueError, match="boolean"):
        crop_transform(np.full((4, 4), 0.5))


def test_crop_image_agrees_with_point_transform():
    """A linear ramp image: a cropped pixel's value is the full-image coordinate its centre maps back to.

    Resampling (bilinear, antialiased when shrinking) keeps a linear ramp up to a sub-pixel ripple;
    a convention error (half a pixel, a wrong scale) would show as a mean offset.
    """
    h, w = 424, 512
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    image = np.stack([uu, vv, uu + vv, np.ones_like(uu)], -1) / 1000.0
    for box in [(50, 330, 100, 200), (10, 110, 20, 500), (200, 215, 250, 262), (0, 424, 0, 512)]:
        m = np.zeros((h, w), bool)
        m[box[0] : box[1], box[2] : box[3]] = True
        out = crop_rgbd(image, m)
        inner = out.mask.copy()  # output pixels well inside the mask
        for axis in (0, 1):
            for shift in range(-12, 13):
                inner &= np.roll(out.mask, shift, axis=axis)
        rows, cols = np.nonzero(inner)
        assert rows.size > 20
        full = out.transform.inverse(np.stack([cols, rows], -1).astype(np.float64))
        got = out.image[rows, cols, :2].astype(np.float64) * 1000.0
        err = (got - full) * out.transform.scale  # in output pixels
        assert np.abs(err.mean(0)).max() < 0.02, box
        assert np.abs(err).max() < 0.25, box


def test_depth_normalisation_values_round_trip_and_flags():
    norm = DepthNormalisation()
    z = np.array([[4.0, 4.0, 6.0, 2.0], [8.0, 7.0, 9.5, 6.5]])
    out = norm.normalise(z)
    assert np.allclose(out.values[0], [127.5, 127.5, 255.0, 0.0])
    assert not out.clipped[0].any() and not out.clipped[1].any()
    rng = np.random.default_rng(3)
    root = rng.uniform(0.01, 8.0, size=(200, 1))
    zz = np.concatenate([root, root + rng.uniform(-2, 2, size=(200, 26))], axis=1)
    n = norm.normalise(zz)
    assert not n.clipped.any() and (n.values >= 0).all() and (n.values <= 255).all()
    back = norm.denormalise(n.values)
    assert np.allclose(back.values, zz, rtol=0, atol=1e-12) and not back.clipped.any()
    # out of range: clipped and flagged, never silently wrong
    bad = norm.normalise(np.array([[9.0, 9.5, 7.5, 12.0]]))
    assert bad.clipped.tolist() == [[True, False, False, True]]
    assert bad.values[0, 0] == 255.0 and bad.values[0, 3] == 255.0
    stray = norm.denormalise(np.array([[100.0, -3.0, 260.0]]))
    assert stray.clipped.tolist() == [[False, True, True]]
    assert np.isclose(stray.values[0, 1], 100 / 255 * 8 - 2) and np.isclose(stray.values[0, 2], 100 / 255 * 8 + 2)
    with pytest.raises(ValueError, match="non-finite"):
        norm.normalise(np.array([[1.0, np.nan]]))


def test_encode_decode_joints_round_trip():
    rng = np.random.default_rng(4)
    cam = PinholeCamera()
    masks = np.stack([random_mask(rng) for _ in range(8)])
    t = crop_transform(masks)
    root = rng.uniform([-1, -1, 1.5], [1, 1, 7.5], size=(8, 1, 3))
    joints = root + rng.uniform(-0.5, 0.5, size=(8, 27, 3))
    enc = encode_joints(joints, t, cam)
    assert not enc.clipped.any()
    dec = decode_joints(enc.joints, t, cam)
    assert np.allclose(dec.joints, joints, rtol=0, atol=1e-9) and not dec.clipped.any()
    with pytest.raises(ValueError, match="shape"):
        encode_joints(joints[:3], t, cam)
