"""hgplvm.plot: latent-space plots read model state and draw what they say they draw."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgba

from hgplvm import HGPLVM, TreeSpec
from hgplvm import plot as hplot


def _data(n: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, n)
    Y = np.c_[np.sin(t), np.cos(t), 0.5 * np.sin(2 * t), np.cos(t + 1), np.sin(t + 2), 0.3 * np.cos(2 * t)]
    return Y + 0.03 * rng.standard_normal(Y.shape)


def _spec(q_root: int = 3, rows: bool = False) -> TreeSpec:
    nodes = [
        {"name": "upper", "columns": [[0, 3]], "latent_dim": 2},
        {"name": "lower", "columns": [[3, 6]], "latent_dim": 1},
    ]
    if rows:
        nodes += [
            {"name": "a", "children": ["upper", "lower"], "latent_dim": 2, "rows": [[0, 20]]},
            {"name": "b", "children": ["upper", "lower"], "latent_dim": 2, "rows": [[20, 40]]},
        ]
    else:
        nodes.append({"name": "root", "children": ["upper", "lower"], "latent_dim": q_root})
    return TreeSpec.from_dict({"nodes": nodes})


@pytest.fixture(scope="module")
def model() -> HGPLVM:
    torch.manual_seed(0)
    m = HGPLVM(_spec(), _data(), sequences=np.repeat([0, 1], 20))
    m.fit(max_iter=5)
    return m


@pytest.fixture(scope="module")
def two_roots() -> HGPLVM:
    m = HGPLVM(_spec(rows=True), _data())
    m.fit(max_iter=3)
    return m


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def _set_lengthscale(model: HGPLVM, name: str, values) -> None:
    k = model.nodes[name].kernel.base_kernel
    k.lengthscale = torch.as_tensor([values], dtype=torch.float64)


def _points(ax) -> np.ndarray:
    """All scatter points drawn on an axes (offsets of its PathCollections)."""
    offs = [c.get_offsets() for c in ax.collections if len(c.get_offsets())]
    return np.concatenate(offs) if offs else np.zeros((0, 2))


def test_relevant_dims_are_the_smallest_lengthscales(model):
    saved = model.nodes["root"].kernel.base_kernel.lengthscale.detach().clone()
    try:
        _set_lengthscale(model, "root", [3.0, 0.5, 1.0])
        assert hplot.relevant_dims(model, "root") == (1, 2)
        assert hplot.relevant_dims(model, "root", k=1) == (1,)
        assert hplot.relevant_dims(model, "lower", k=2) == (0,)  # q = 1 gives what it has
        ax = hplot.plot_latent(model, "root", shade=None)
        assert "latent dim 1" in ax.get_xlabel() and "latent dim 2" in ax.get_ylabel()
        np.testing.assert_allclose(_points(ax), model.nodes["root"].X.detach().numpy()[:, [1, 2]])
    finally:
        model.nodes["root"].kernel.base_kernel.lengthscale = saved


def test_relative_variance_is_small_at_data_and_one_far_away(model):
    X = model.nodes["upper"].X.detach().numpy()
    gx, gy, v = hplot.latent_grid_variance(model, "upper", dims=(0, 1), resolution=30)
    assert v.shape == (30, 30) and gx.shape == gy.shape == (30,)
    assert np.all((v >= 0) & (v <= 1))
    # near a training latent (grid cell containing it) the relative variance is much lower than the max
    i, j = np.abs(gy - X[0, 1]).argmin(), np.abs(gx - X[0, 0]).argmin()
    assert v[i, j] < 0.5
    _, _, far = hplot.latent_grid_variance(model, "upper", dims=(0, 1), resolution=5,
                                           limits=((40.0, 50.0), (40.0, 50.0)))
    np.testing.assert_allclose(far, 1.0, atol=1e-6)
    _, _, var = hplot.latent_grid_variance(model, "upper", dims=(0, 1), resolution=5, shade="variance",
                                           limits=((40.0, 50.0), (40.0, 50.0)))
    np.testing.assert_allclose(var, float(model.nodes["upper"].outputscale.detach()), rtol=1e-6)
    _, _, prec = hplot.latent_grid_variance(model, "upper", dims=(0, 1), resolution=5, shade="precision",
                                            limits=((40.0, 50.0), (40.0, 50.0)))
    np.testing.assert_allclose(prec, 1 / var, rtol=1e-9)


def test_plot_latent_categories_colours_and_trajectories(model):
    labels = np.array(["walk"] * 20 + ["trot"] * 20)
    ax = hplot.plot_latent(model, "root", labels=labels, label_name="gait",
                           palette={"trot": "tab:red"}, resolution=10)
    assert ax.get_legend() is not None
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["walk", "trot"] and ax.get_legend().get_title().get_text() == "gait"
    cols = {c.get_label(): c.get_facecolor()[0] for c in ax.collections if c.get_label() in ("walk", "trot")}
    np.testing.assert_allclose(cols["trot"], to_rgba("tab:red"))
    assert len(_points(ax)) == 40
    # two sequences -> two trajectories, each through its 20 points
    lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 1]
    assert sorted(len(ln.get_xdata()) for ln in lines) == [20, 20]
    # a shading image and its colour bar
    assert len(ax.images) == 1 and len(ax.figure.axes) == 2


def test_plot_latent_continuous_labels_and_highlight(model):
    ax = hplot.plot_latent(model, "upper", labels=np.linspace(0, 1, 40), label_name="time (s)",
                           highlight=np.zeros((1, 2)), trajectories=False, shade="precision", resolution=8)
    assert ax.get_lines() == []
    # labels colour bar, shading colour bar
    labels = [a.get_ylabel() for a in ax.figure.axes[1:]]
    assert "time (s)" in labels and any("precision" in lb for lb in labels)
    stars = [c for c in ax.collections if c.get_label() == "chosen latent"]
    assert len(stars) == 1 and np.allclose(stars[0].get_offsets(), [[0.0, 0.0]])


def test_plot_latent_one_dimensional_node(model):
    ax = hplot.plot_latent(model, "lower", resolution=12)
    pts = _points(ax)
    np.testing.assert_allclose(pts[:, 0], model.nodes["lower"].X.detach().numpy()[:, 0])
    assert "frame" in ax.get_ylabel()


def test_plot_latent_root_with_rows_draws_only_its_frames(two_roots):
    labels = np.array(["a"] * 20 + ["b"] * 20)
    ax = hplot.plot_latent(two_roots, "b", labels=labels, palette={"a": "red", "b": "blue"}, shade=None)
    pts = _points(ax)
    assert len(pts) == 20
    np.testing.assert_allclose(pts, two_roots.nodes["b"].X.detach().numpy())
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["b"]
    np.testing.assert_allclose(ax.collections[0].get_facecolor()[0], to_rgba("blue"))


def test_plot_latent_rejects_bad_input(model):
    with pytest.raises(ValueError, match="one entry per training frame"):
        hplot.plot_latent(model, "root", labels=np.zeros(3))
    with pytest.raises(ValueError, match="dims"):
        hplot.plot_latent(model, "root", dims=(0, 0))
    with pytest.raises(ValueError, match="dims"):
        hplot.plot_latent(model, "root", dims=(0, 7))
    with pytest.raises(ValueError, match="shade"):
        hplot.plot_latent(model, "root", shade="fancy")
    with pytest.raises(ValueError, match="no node"):
        hplot.plot_latent(model, "nope")


def test_plot_tree_lays_out_every_node_and_decodes_the_pose(model):
    calls = []
    parents = np.array([-1, 0, 1])

    def pose_fn(cols):
        calls.append(np.array(cols))
        return np.c_[cols[:3], np.zeros(3), np.arange(3.0)]

    latent = model.nodes["root"].X.detach()[7]
    fig = hplot.plot_tree(model, labels=np.array(["x"] * 40), root_latent=latent, pose_fn=pose_fn,
                          parents=parents, resolution=8)
    titles = {ax.get_title() for ax in fig.axes}
    assert {"root (q=3)", "upper (q=2)", "lower (q=1)"} <= titles
    assert sum(getattr(ax, "name", "") == "3d" for ax in fig.axes) == 1
    with torch.no_grad():
        dec = model.decode(latent[None])
    assert len(calls) == 1
    np.testing.assert_allclose(calls[0], dec.mean[0].numpy())
    # the red star in a child's panel is that child's decoded latent
    ax = next(a for a in fig.axes if a.get_title() == "upper (q=2)")
    star = next(c for c in ax.collections if c.get_label() == "chosen latent")
    dims = hplot.relevant_dims(model, "upper")
    np.testing.assert_allclose(star.get_offsets()[0], dec.latents["upper"][0].numpy()[list(dims)])
    # the root panel sits above its children
    pos = {a.get_title(): a.get_position() for a in fig.axes if a.get_title()}
    assert pos["root (q=3)"].y0 > pos["upper (q=2)"].y1


def test_plot_tree_two_roots_side_by_side(two_roots):
    fig = hplot.plot_tree(two_roots, root="b", resolution=6)
    pos = {a.get_title(): a.get_position() for a in fig.axes if a.get_title()}
    a, b = pos["a (q=2)"], pos["b (q=2)"]
    assert abs(a.y0 - b.y0) < 1e-9 and (a.x1 <= b.x0 or b.x1 <= a.x0)  # same level, not overlapping
    with pytest.raises(ValueError, match="not a root"):
        hplot.plot_tree(two_roots, root="upper")
    with pytest.raises(ValueError, match="parents"):
        hplot.plot_tree(two_roots, pose_fn=lambda c: np.zeros((3, 3)))
    with pytest.raises(ValueError, match="pose_fn must return"):
        hplot.plot_tree(two_roots, pose_fn=lambda c: np.zeros((2, 3)), parents=[-1, 0, 1], resolution=4)


def test_plot_objective_draws_the_states(model):
    m = HGPLVM(_spec(), _data())
    states = m.fit(max_iter=4)
    ax = hplot.plot_objective(states)
    (line,) = ax.get_lines()
    np.testing.assert_allclose(line.get_ydata(), [s.per_frame for s in states])
    ax = hplot.plot_objective(states, per_frame=False)
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), [s.objective for s in states])
    with pytest.raises(ValueError, match="no training states"):
        hplot.plot_objective([])


def test_plotting_leaves_the_model_unchanged(model):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    hplot.plot_latent(model, "root", resolution=6)
    hplot.plot_tree(model, resolution=6)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_style_and_pose_objects_draw_what_their_keywords_draw(model):
    """The options objects (LatentStyle, TreeStyle, PosePanel) and the keywords are two spellings of one figure."""
    def pixels(fig):
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    a = hplot.plot_latent(model, "root", shade="variance", point_size=30, trajectories=False)
    b = hplot.plot_latent(model, "root", style=hplot.LatentStyle(shade="variance", point_size=30, trajectories=False))
    assert np.array_equal(pixels(a.figure), pixels(b.figure))
    parents = np.array([-1, 0, 1])

    def pose_fn(cols):
        return np.c_[cols[:3], cols[3:6], np.arange(3.0)]

    f1 = hplot.plot_tree(model, pose_fn=pose_fn, parents=parents, up="z", resolution=8, panel_size=1.8)
    f2 = hplot.plot_tree(model, pose=hplot.PosePanel(pose_fn, parents, up="z"),
                         style=hplot.TreeStyle(resolution=8, panel_size=1.8))
    assert np.array_equal(pixels(f1), pixels(f2))
    with pytest.raises(ValueError, match="not both"):
        hplot.plot_tree(model, pose=hplot.PosePanel(pose_fn, parents), up="y")
    with pytest.raises(ValueError, match="parents"):
        hplot.PosePanel(pose_fn, None)
    with pytest.raises(TypeError, match="unexpected keyword"):
        hplot.plot_latent(model, "root", colour="red")
