"""skeleton.plot: 3D poses, overlays, animations and credible ellipsoids."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib import animation
from PIL import Image

from skeleton import dogs
from skeleton import plot as splot


@pytest.fixture(scope="module")
def dog():
    sk = dogs.mann_skeleton()
    return sk, sk.rest_positions(), sk.rest_positions(include_end_sites=True)


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def _bone_lines(ax):
    return [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2]


def test_plot_coordinates_are_a_rotation_with_up_vertical():
    P = np.eye(3)
    Q = splot.to_plot_coords(P, up="y")
    assert np.isclose(np.linalg.det(Q), 1.0)  # a proper rotation: nothing mirrored
    np.testing.assert_array_equal(splot.to_plot_coords([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])  # y up -> plot z
    np.testing.assert_array_equal(splot.to_plot_coords([1.0, 2.0, 3.0], up="z"), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="up"):
        splot.to_plot_coords(P, up="x")


def test_plot_pose_draws_one_line_per_bone(dog):
    sk, P, Pe = dog
    ax = splot.plot_pose(P, sk)
    lines = _bone_lines(ax)
    assert len(lines) == sk.num_joints - 1
    # the bone of joint 1 runs from its parent to it, in plot coordinates
    Q = splot.to_plot_coords(P)
    j, p = 1, sk.parents[1]
    ln = lines[0]
    np.testing.assert_allclose(ln.get_data_3d(), np.stack([Q[[p, j], 0], Q[[p, j], 1], Q[[p, j], 2]]))
    ax = splot.plot_pose(Pe, sk)  # with end sites: J + E points
    assert len(_bone_lines(ax)) == sk.num_joints - 1 + sk.num_end_sites
    assert ax.get_zlabel() == "y, up (m)"
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    z0, z1 = ax.get_zlim()
    assert np.allclose([x1 - x0, y1 - y0], z1 - z0)  # equal aspect cube


def test_plot_pose_marks_occluded_and_hides_hidden(dog):
    sk, P, _ = dog
    occ = np.zeros(sk.num_joints, bool)
    occ[[4, 8]] = True
    ax = splot.plot_pose(P, sk, occluded=occ)
    crosses = [c for c in ax.collections if c.get_offsets().shape[0] == 2]
    assert len(crosses) == 1 and np.allclose(crosses[0].get_facecolor()[0][:3], (1, 0, 0))
    hidden = np.zeros(sk.num_joints, bool)
    hidden[8] = True  # LeftHand: a leaf of the joint tree
    ax = splot.plot_pose(P, sk, hidden=hidden)
    assert len(_bone_lines(ax)) == sk.num_joints - 2
    with pytest.raises(ValueError, match="occluded"):
        splot.plot_pose(P, sk, occluded=[True])
    with pytest.raises(ValueError, match=r"\(J, 3\)"):
        splot.plot_pose(P[:, :2], sk)
    with pytest.raises(ValueError, match="no finite point"):
        splot.plot_pose(np.full_like(P, np.nan), sk)
    half = P.copy()
    half[3, 0] = np.nan
    with pytest.raises(ValueError, match="partly-NaN"):
        splot.plot_pose(half, sk)
    missing = P.copy()
    missing[8] = np.nan  # a missing joint (NaN in x, y, z) is left out like a hidden one
    assert len(_bone_lines(splot.plot_pose(missing, sk))) == sk.num_joints - 2
    with pytest.raises(ValueError, match="points"):
        splot.plot_pose(P[:5], sk)


def test_overlay_legend_and_occlusion(dog):
    sk, P, _ = dog
    rng = np.random.default_rng(0)
    occ = np.zeros(sk.num_joints, bool)
    occ[[12]] = True  # RightHand, a leaf
    ax = splot.plot_overlay({"true": P, "noisy": P + 0.01 * rng.standard_normal(P.shape), "fitted": P + 0.002},
                            sk, occluded=occ, title="t")
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:3] == ["true", "noisy", "fitted"] and "occluded" in labels[3]
    noisy = [ln for ln in _bone_lines(ax) if ln.get_color() == "tab:orange"]
    assert len(noisy) == sk.num_joints - 2  # the unobserved joint's bone is not drawn
    with pytest.raises(ValueError, match="same number"):
        splot.plot_overlay({"true": P, "fitted": P[:5]}, sk)
    with pytest.raises(ValueError, match="empty"):
        splot.plot_overlay({}, sk)


def test_animate_writes_a_gif_with_every_frame(dog, tmp_path):
    sk, P, _ = dog
    T = 4
    motion = P[None] + np.linspace(0, 0.3, T)[:, None, None] * np.array([1.0, 0.0, 0.0])
    out = splot.animate({"true": motion, "fitted": motion + 0.01}, sk, tmp_path / "a.gif", fps=10, dpi=30,
                        figsize=(2, 2))
    assert out == tmp_path / "a.gif" and out.stat().st_size > 0
    with Image.open(out) as im:
        assert im.n_frames == T
        frames = []
        for k in range(T):
            im.seek(k)
            frames.append(np.asarray(im.convert("L"), dtype=float))
    assert np.abs(frames[0] - frames[-1]).max() > 0  # the skeleton moved
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]  # no temporary file left behind
    splot.animate(motion, sk.parents, tmp_path / "b.gif", fps=5, dpi=20, figsize=(1.5, 1.5), follow=True)
    assert (tmp_path / "b.gif").stat().st_size > 0


def test_animate_rejects_bad_requests(dog, tmp_path):
    sk, P, _ = dog
    m = np.repeat(P[None], 2, 0)
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        splot.animate(m, sk, tmp_path / "a.avi")
    with pytest.raises(ValueError, match="same"):
        splot.animate({"a": m, "b": m[:1]}, sk, tmp_path / "a.gif")
    with pytest.raises(ValueError, match=r"\(T, J, 3\)"):
        splot.animate(P, sk, tmp_path / "a.gif")
    if not animation.FFMpegWriter.isAvailable():
        with pytest.raises(RuntimeError, match="ffmpeg"):
            splot.animate(m, sk, tmp_path / "a.mp4")
    assert list(tmp_path.iterdir()) == []


def test_joint_covariances_match_numpy():
    rng = np.random.default_rng(1)
    S = rng.standard_normal((500, 4, 3)) * [0.01, 0.02, 0.03]
    mean, cov = splot.joint_covariances(S)
    np.testing.assert_allclose(mean, S.mean(0))
    for j in range(4):
        np.testing.assert_allclose(cov[j], np.cov(S[:, j].T))
    with pytest.raises(ValueError, match="at least 2"):
        splot.joint_covariances(S[:1])


def test_ellipsoid_holds_the_stated_probability():
    assert splot.ellipsoid_radius(0.95) == pytest.approx(2.7955, abs=1e-4)
    rng = np.random.default_rng(2)
    A = rng.standard_normal((3, 3))
    C = A @ A.T * 1e-3 + 1e-5 * np.eye(3)
    m = np.array([0.1, 0.5, -0.2])
    # every surface point lies at the radius in Mahalanobis distance
    E = splot.ellipsoid_surface(m, C, level=0.9, resolution=10).reshape(-1, 3)
    d = np.sqrt(np.einsum("ni,ij,nj->n", E - m, np.linalg.inv(C), E - m))
    np.testing.assert_allclose(d, splot.ellipsoid_radius(0.9), rtol=1e-9)
    # and samples of that Gaussian fall inside with probability 0.9
    x = rng.multivariate_normal(m, C, size=20000)
    inside = np.einsum("ni,ij,nj->n", x - m, np.linalg.inv(C), x - m) <= splot.ellipsoid_radius(0.9) ** 2
    assert abs(inside.mean() - 0.9) < 0.01
    with pytest.raises(ValueError, match="level"):
        splot.ellipsoid_radius(1.0)


def test_plot_ellipsoids(dog):
    sk, P, _ = dog
    J = sk.num_joints
    cov = np.repeat((1e-4 * np.eye(3))[None], J, 0)
    ax = splot.plot_ellipsoids(P, cov, sk, level=0.95, resolution=6)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    assert sum(isinstance(c, Poly3DCollection) for c in ax.collections) == J
    assert any("95% credible" in t.get_text() for t in ax.get_legend().get_texts())
    bad = cov.copy()
    bad[3] = -bad[3]
    with pytest.raises(ValueError, match="joint 3"):
        splot.plot_ellipsoids(P, bad)
    asym = cov.copy()
    asym[0, 0, 1] = 1e-3
    with pytest.raises(ValueError, match="symmetric"):
        splot.plot_ellipsoids(P, asym)
    with pytest.raises(ValueError, match="cov must have shape"):
        splot.plot_ellipsoids(P, cov[:3])


def test_new_axes_only_when_none_given(dog):
    sk, P, _ = dog
    fig = plt.figure()
    ax = fig.add_subplot()
    with pytest.raises(ValueError, match="3D axes"):
        splot.plot_pose(P, sk, ax=ax)
    ax3 = fig.add_subplot(projection="3d")
    assert splot.plot_pose(P, sk, ax=ax3) is ax3


def test_options_objects_draw_what_their_keywords_draw(dog):
    """View, PoseStyle and EllipsoidStyle are the keywords of plot_pose / plot_ellipsoids as objects."""
    sk, P, _ = dog

    def pixels(ax):
        ax.figure.canvas.draw()
        return np.asarray(ax.figure.canvas.buffer_rgba()).copy()

    a = splot.plot_pose(P, sk, color="red", linewidth=1.0, markersize=5, up="z", elev=30.0)
    b = splot.plot_pose(P, sk, style=splot.PoseStyle(color="red", linewidth=1.0, markersize=5),
                        view=splot.View(up="z", elev=30.0))
    assert np.array_equal(pixels(a), pixels(b))
    cov = np.tile(np.eye(3) * 1e-4, (P.shape[0], 1, 1))
    c = splot.plot_ellipsoids(P, cov, magnify=2.0, resolution=6, azim=10.0)
    d = splot.plot_ellipsoids(P, cov, style=splot.EllipsoidStyle(magnify=2.0, resolution=6),
                              view=splot.View(azim=10.0))
    assert np.array_equal(pixels(c), pixels(d))
    with pytest.raises(TypeError, match="unexpected keyword"):
        splot.plot_pose(P, sk, colour="red")
    with pytest.raises(ValueError, match="up must be"):
        splot.View(up="x")
