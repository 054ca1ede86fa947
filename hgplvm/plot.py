"""Looking at a trained H-GPLVM: latent-space plots of any node and of the whole tree at once.

Everything here only *reads* model state (latents, kernel hyperparameters, the cached posteriors) and
returns matplotlib objects; nothing is attached to the model classes. matplotlib is imported inside the
functions, so ``import hgplvm`` stays light.

* :func:`plot_latent` -- one node's latent space: the two most relevant dimensions (smallest ARD
  lengthscales), the GP's predictive variance shaded behind the training latents, points coloured by
  label (clip, gait, ...) and each sequence drawn as a line. ``ax=None`` in, ``Axes`` out.
* :func:`plot_tree` -- one latent panel per node laid out as the tree (roots on top, leaves at the
  bottom), like the visualiser of Lawrence and Moore's H-GPLVM toolbox, plus an optional pose panel
  showing what a chosen root latent decodes to. This package knows nothing of skeletons: the caller
  passes ``pose_fn(decoded_columns (D,)) -> joints (J, 3)`` and the ``parents`` array of the joints.
* :func:`plot_objective` -- the training curve from :meth:`hgplvm.HGPLVM.fit`'s states.

Shading
-------
``shade="relative"`` (default) shows the posterior variance of the node's GP function divided by its prior
variance ``k(x, x)``: 0 where the training latents pin the function down, 1 far from all of them. It has
no units and is comparable between nodes, so the tree figure uses one colour bar for every panel.
``"variance"`` shows the posterior variance itself (in the node's standardised target units squared:
leaf columns after the model's centring and scaling, or the children's latent units); ``"precision"``
its inverse. Dimensions that are not plotted are held at the mean of the training latents.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .model import HGPLVM
    from .training import FitState

__all__ = ["relevant_dims", "latent_grid_variance", "plot_latent", "plot_tree", "plot_objective", "LatentStyle",
           "TreeStyle", "PosePanel"]

SHADES = ("relative", "variance", "precision", None)

_SHADE_LABEL = {
    "relative": "posterior / prior variance of the node's GP\n(0 = pinned by data, 1 = unknown)",
    "variance": "posterior variance of the node's GP\n(standardised target units$^2$)",
    "precision": "posterior precision of the node's GP\n(1 / standardised target units$^2$)",
}


# ---------------------------------------------------------------------------------------------- helpers
def _node_name(model: HGPLVM, node: str | None) -> str:
    if node is None:
        return model.spec.roots[0]
    if node not in model.nodes:
        raise ValueError(f"no node named {node!r}; nodes: {list(model.nodes)}")
    return node


def relevant_dims(model: HGPLVM, node: str | None = None, k: int = 2) -> tuple[int, ...]:
    """The ``k`` latent dimensions of ``node`` with the smallest ARD lengthscales (most relevant first).

    A node with fewer than ``k`` dimensions returns all of them. Kernels without lengthscales (linear)
    count as lengthscale 1 for every dimension, which keeps the natural order.
    """
    name = _node_name(model, node)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    ls = model.nodes[name].lengthscale.detach().cpu().numpy()
    order = np.argsort(ls, kind="stable")
    return tuple(int(i) for i in order[: min(k, ls.shape[0])])


def _frame_rows(model: HGPLVM, name: str) -> np.ndarray:
    """Indices into the model's N training frames of the rows of node ``name`` (a root may cover a subset)."""
    rows = model.spec[name].rows
    return np.arange(model.num_frames) if rows is None else np.asarray(rows, dtype=np.int64)


def _per_frame(model: HGPLVM, values: Any, what: str) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.shape[0] != model.num_frames:
        raise ValueError(f"{what} must have one entry per training frame ({model.num_frames}), got shape {arr.shape}")
    return arr


def _is_categorical(labels: np.ndarray) -> bool:
    return labels.dtype.kind not in "fc"


def latent_grid_variance(
    model: HGPLVM,
    node: str | None = None,
    *,
    dims: Sequence[int] | None = None,
    resolution: int = 60,
    margin: float = 0.15,
    shade: str = "relative",
    limits: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shading of :func:`plot_latent` on a regular grid.

    Parameters
    ----------
    dims
        The two plotted dimensions (default :func:`relevant_dims`); other dimensions are held at the mean
        of the node's training latents.
    resolution
        Grid points per axis.
    margin
        Extra room around the training latents, as a fraction of their range.
    shade
        ``"relative"``, ``"variance"`` or ``"precision"`` (see the module docstring).
    limits
        ``((x0, x1), (y0, y1))`` instead of the automatic range.

    Returns
    -------
    gx : (resolution,), gy : (resolution,)
        Grid coordinates along the two dimensions.
    values : (resolution, resolution)
        ``values[i, j]`` at ``(gx[j], gy[i])``.
    """
    name = _node_name(model, node)
    if shade not in ("relative", "variance", "precision"):
        raise ValueError(f"shade must be one of {SHADES[:-1]}, got {shade!r}")
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    n = model.nodes[name]
    X = n.X.detach()
    q = X.shape[1]
    dims = tuple(relevant_dims(model, name, 2) if dims is None else dims)
    if len(dims) != 2 or len(set(dims)) != 2 or not all(0 <= d < q for d in dims):
        raise ValueError(f"dims must be two different dimensions in 0..{q - 1} of node {name!r}, got {dims}")
    Xn = X.cpu().numpy()
    if limits is None:
        lo, hi = Xn[:, list(dims)].min(0), Xn[:, list(dims)].max(0)
        pad = margin * np.maximum(hi - lo, 1e-6)
        limits = ((lo[0] - pad[0], hi[0] + pad[0]), (lo[1] - pad[1], hi[1] + pad[1]))
    gx = np.linspace(*limits[0], resolution)
    gy = np.linspace(*limits[1], resolution)
    GX, GY = np.meshgrid(gx, gy)
    base = X.mean(0)
    grid = base.expand(resolution * resolution, q).clone()
    grid[:, dims[0]] = torch.as_tensor(GX.reshape(-1), dtype=X.dtype, device=X.device)
    grid[:, dims[1]] = torch.as_tensor(GY.reshape(-1), dtype=X.dtype, device=X.device)
    post = model.posteriors()[name]
    with torch.no_grad():
        _, var = n.predict(post, grid, with_var=True)
        assert var is not None
        if shade == "relative":
            prior = n.kernel(grid, diag=True).clamp_min(1e-12)
            vals = (var / prior).clamp(0.0, 1.0)
        elif shade == "variance":
            vals = var
        else:
            vals = 1.0 / var
    return gx, gy, vals.cpu().numpy().reshape(resolution, resolution)


def _category_colours(labels: np.ndarray | None, palette: Mapping[Any, Any] | None = None) -> dict[Any, Any] | None:
    """Label -> colour for categorical labels (first-seen order; ``palette`` overrides), else None.

    Built from the labels of *all* training frames, so that a category keeps its colour in every panel,
    including a root that covers only some of the frames.
    """
    import matplotlib as mpl

    if labels is None or not _is_categorical(labels):
        return None
    cats = list(dict.fromkeys(labels.tolist()))
    pal = mpl.colormaps["tab10" if len(cats) <= 10 else "tab20"]
    out = {c: pal(i % pal.N) for i, c in enumerate(cats)}
    if palette:
        out.update({c: palette[c] for c in cats if c in palette})
    return out


# ---------------------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class LatentStyle:
    """How a latent panel is drawn (:func:`plot_latent`; every panel of :func:`plot_tree`).

    Attributes
    ----------
    shade
        ``"relative"`` (default), ``"variance"``, ``"precision"`` or None; see the module docstring.
    resolution, margin
        Grid of the shading (points per axis) and the room around the latents (fraction of their range).
    trajectories
        Join consecutive training frames of a sequence by a line.
    cmap, shade_cmap
        Colour maps of continuous labels and of the shading.
    colorbar, legend
        Add the shading's colour bar (and the labels' one, when continuous) and the legend of categories.
    point_size
        Marker size of the training latents (the highlight's star is 12 times larger).
    highlight_label
        Legend entry of the highlighted latents.
    """

    shade: str | None = "relative"
    resolution: int = 60
    margin: float = 0.15
    trajectories: bool = True
    cmap: str = "viridis"
    shade_cmap: str = "Greys"
    colorbar: bool = True
    legend: bool = True
    point_size: float = 14.0
    highlight_label: str = "chosen latent"

    def __post_init__(self) -> None:
        if self.shade not in SHADES:
            raise ValueError(f"shade must be one of {SHADES}, got {self.shade!r}")


@dataclass(frozen=True)
class TreeStyle(LatentStyle):
    """:class:`LatentStyle` of the tree figure's panels (a coarser shading grid by default), and the size
    of a panel: ``panel_size`` inches."""

    resolution: int = 40
    panel_size: float = 2.3


@dataclass(frozen=True)
class PosePanel:
    """The pose panel of :func:`plot_tree`: what the chosen root latent decodes to.

    Attributes
    ----------
    pose_fn
        ``pose_fn(columns (D,) in Y's units) -> joints (J, 3)``: turns the decoded data row into joint
        positions (the caller's skeleton code).
    parents
        ``(J,)`` parent index of each joint (-1 for the root) for drawing bones.
    up
        The world's vertical axis, ``"y"`` or ``"z"``, drawn upwards.
    view
        ``(elevation, azimuth)`` of the camera in degrees (matplotlib's convention; the default looks at
        the side of a skeleton facing world +x, slightly from the front).
    title
        Default: the root and its latent.
    """

    pose_fn: Callable[[np.ndarray], np.ndarray]
    parents: Any
    up: str = "y"
    view: tuple[float, float] = (12.0, 30.0)
    title: str | None = None

    def __post_init__(self) -> None:
        if self.parents is None:
            raise ValueError("pose_fn needs the joints' parents array (parents=...) to draw bones")
        if self.up not in ("y", "z"):
            raise ValueError(f"up must be 'y' or 'z', got {self.up!r}")


def _with_fields(cls: Any, given: Any, fields: dict[str, Any], func: str) -> Any:
    """``given`` (default ``cls()``) with ``fields`` replaced: the options may come as one object or as
    keywords."""
    bad = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
    if bad:
        raise TypeError(f"{func}() got unexpected keyword arguments {bad}")
    if given is None:
        return cls(**fields)
    if not isinstance(given, cls):
        raise ValueError(f"{func}: style must be a {cls.__name__}, got {type(given).__name__}")
    return dataclasses.replace(given, **fields) if fields else given


# ---------------------------------------------------------------------------------------------- one node
def plot_latent(
    model: HGPLVM,
    node: str | None = None,
    *,
    ax: Axes | None = None,
    dims: Sequence[int] | None = None,
    labels: Any = None,
    label_name: str | None = None,
    palette: Mapping[Any, Any] | None = None,
    sequences: Any = None,
    highlight: Any = None,
    title: str | None = None,
    style: LatentStyle | None = None,
    **style_fields: Any,
) -> Axes:
    """Plot one node's latent space.

    Parameters
    ----------
    model
        A trained :class:`~hgplvm.HGPLVM`.
    node
        Node name (default: the first root).
    ax
        Axes to draw into (a new figure when None).
    dims
        The two dimensions to show (default: the two with the smallest ARD lengthscales). A node with one
        latent dimension is drawn as that dimension against the frame index.
    labels
        ``(N,)`` per training frame: integers or strings are categories (one colour each, with a legend);
        floats are continuous values (a colour bar named ``label_name``). For a root covering a subset of
        the frames (``rows``), only its frames are drawn.
    label_name
        Legend title / colour-bar label for ``labels``.
    palette
        Category -> matplotlib colour for categorical labels (others get tab10 colours).
    sequences
        ``(N,)`` sequence ids; consecutive training frames of the same sequence are joined by a line.
        Default: the model's ``sequences`` (one sequence unless given when the model was built).
    highlight
        ``(k, q)`` latent points of this node to mark with a star (e.g. a decoded or fitted latent).
    title
        Default: the node's name and its latent dimension.
    style
        How the panel is drawn (:class:`LatentStyle`: shading, colour maps, colour bar, legend, sizes).
    **style_fields
        :class:`LatentStyle` fields as keywords (``shade="variance"``, ``point_size=6``, ...), replacing
        those of ``style``.

    Returns
    -------
    matplotlib.axes.Axes
    """
    import matplotlib.pyplot as plt

    name = _node_name(model, node)
    st: LatentStyle = _with_fields(LatentStyle, style, style_fields, "plot_latent")
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4.2))
    n = model.nodes[name]
    X = n.X.detach().cpu().numpy()
    q = X.shape[1]
    lab, cat_map, seq = _panel_labels(model, name, labels, palette, sequences)
    shown: tuple[int, ...] = (0, 0)  # the dimensions drawn on x and y (q = 1: the latent on x)
    if q == 1:
        xy, axis_labels, im = _shade_1d(ax, model, name, X[:, 0], st)
    else:
        shown = tuple(relevant_dims(model, name, 2) if dims is None else dims)
        if len(shown) != 2 or len(set(shown)) != 2 or not all(0 <= d < q for d in shown):
            raise ValueError(f"dims must be two different dimensions in 0..{q - 1} of node {name!r}, got {shown}")
        xy, axis_labels, im = _shade_2d(ax, model, name, X, shown, st)
    x, y = xy
    if st.trajectories:
        _draw_trajectories(ax, x, y, seq, lab, cat_map)
    _draw_latents(ax, x, y, lab, cat_map, st, label_name)
    if highlight is not None:
        h = np.asarray(highlight.detach().cpu() if isinstance(highlight, torch.Tensor) else highlight,
                       dtype=np.float64).reshape(-1, q)
        hx = h[:, shown[0]]
        hy = np.full(h.shape[0], -0.5 + 0.0) if q == 1 else h[:, shown[1]]
        ax.scatter(hx, hy, s=st.point_size * 12, marker="*", color="red", edgecolors="black", linewidths=0.6,
                   zorder=3, label=st.highlight_label)
    if st.shade is not None and st.colorbar:
        cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label(_SHADE_LABEL[st.shade], fontsize=8)
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.set_title(title if title is not None else f"{name} (q = {q})")
    if st.legend and (cat_map is not None or highlight is not None):
        ax.legend(title=label_name if cat_map is not None else None, fontsize=7, title_fontsize=7,
                  loc="best", framealpha=0.8)
    return ax


def _panel_labels(model: HGPLVM, name: str, labels: Any, palette: Mapping[Any, Any] | None,
                  sequences: Any) -> tuple[np.ndarray | None, dict[Any, Any] | None, np.ndarray]:
    """The labels of the node's frames, the colours of the categories among them (None: not categorical)
    and the sequence ids of its frames."""
    rows = _frame_rows(model, name)
    lab = _per_frame(model, labels, "labels")
    cat_map = _category_colours(lab, palette)
    lab = None if lab is None else lab[rows]
    if cat_map is not None:
        assert lab is not None
        cat_map = {c: col for c, col in cat_map.items() if c in set(lab.tolist())}
    seq = _per_frame(model, sequences, "sequences")
    if seq is None:
        seq = model.sequences.detach().cpu().numpy()
    return lab, cat_map, seq[rows]


def _shade_1d(ax: Any, model: HGPLVM, name: str, x: np.ndarray,
              st: LatentStyle) -> tuple[tuple[np.ndarray, np.ndarray], tuple[str, str], Any]:
    """A one-dimensional node: its latent against the frame index, shaded along the latent axis."""
    n = model.nodes[name]
    ls = n.lengthscale.detach().cpu().numpy()
    y = np.arange(x.shape[0], dtype=np.float64)
    axis_labels = (f"latent dim 0 (lengthscale {ls[0]:.2g})", "training frame (order in the node)")
    im = None
    if st.shade is not None:
        lo, hi = x.min(), x.max()
        pad = st.margin * max(hi - lo, 1e-6)
        g = np.linspace(lo - pad, hi + pad, st.resolution)
        post = model.posteriors()[name]
        with torch.no_grad():
            gt = torch.as_tensor(g[:, None], dtype=n.X.dtype, device=n.X.device)
            _, var = n.predict(post, gt, with_var=True)
            assert var is not None
            if st.shade == "relative":
                v = (var / n.kernel(gt, diag=True).clamp_min(1e-12)).clamp(0, 1)
            else:
                v = var if st.shade == "variance" else 1.0 / var
        vals = v.cpu().numpy()[None, :]
        im = ax.imshow(np.repeat(vals, 2, 0), extent=(g[0], g[-1], y[0] - 0.5, y[-1] + 0.5), origin="lower",
                       aspect="auto", cmap=st.shade_cmap, vmin=0 if st.shade == "relative" else None,
                       vmax=1 if st.shade == "relative" else None, interpolation="bilinear", zorder=0)
    return (x, y), axis_labels, im


def _shade_2d(ax: Any, model: HGPLVM, name: str, X: np.ndarray, dims: tuple[int, ...],
              st: LatentStyle) -> tuple[tuple[np.ndarray, np.ndarray], tuple[str, str], Any]:
    """Two latent dimensions of a node, shaded on a grid."""
    ls = model.nodes[name].lengthscale.detach().cpu().numpy()
    x, y = X[:, dims[0]], X[:, dims[1]]
    axis_labels = (f"latent dim {dims[0]} (lengthscale {ls[dims[0]]:.2g})",
                   f"latent dim {dims[1]} (lengthscale {ls[dims[1]]:.2g})")
    im = None
    if st.shade is not None:
        gx, gy, vals = latent_grid_variance(model, name, dims=dims, resolution=st.resolution, margin=st.margin,
                                            shade=st.shade)
        im = ax.imshow(vals, extent=(gx[0], gx[-1], gy[0], gy[-1]), origin="lower", aspect="auto",
                       cmap=st.shade_cmap, vmin=0 if st.shade == "relative" else None,
                       vmax=1 if st.shade == "relative" else None, interpolation="bilinear", zorder=0)
    return (x, y), axis_labels, im


def _draw_trajectories(ax: Any, x: np.ndarray, y: np.ndarray, seq: np.ndarray, lab: np.ndarray | None,
                       cat_map: dict[Any, Any] | None) -> None:
    """Lines through consecutive training frames of each sequence (in a category's colour when the line
    stays in one category)."""
    for s in dict.fromkeys(seq.tolist()):
        idx = np.flatnonzero(seq == s)
        # break the line where frames of a sequence are not consecutive in the training order
        breaks = np.flatnonzero(np.diff(idx) != 1) + 1
        for part in np.split(idx, breaks):
            if part.size < 2:
                continue
            c = "0.35"
            if cat_map is not None and lab is not None and len(set(lab[part].tolist())) == 1:
                c = cat_map[lab[part[0]]]
            ax.plot(x[part], y[part], "-", color=c, lw=0.8, alpha=0.6, zorder=1)


def _draw_latents(ax: Any, x: np.ndarray, y: np.ndarray, lab: np.ndarray | None, cat_map: dict[Any, Any] | None,
                  st: LatentStyle, label_name: str | None) -> None:
    """The training latents, coloured by category or by a continuous label (with its colour bar)."""
    if cat_map is not None:
        assert lab is not None
        for cat, col in cat_map.items():
            m = lab == cat
            ax.scatter(x[m], y[m], s=st.point_size, color=col, edgecolors="white", linewidths=0.3,
                       label=str(cat), zorder=2)
        return
    sc = ax.scatter(x, y, s=st.point_size, c="C0" if lab is None else lab.astype(np.float64),
                    cmap=st.cmap if lab is not None else None,
                    edgecolors="white", linewidths=0.3, zorder=2,
                    label="training latents" if lab is None else None)
    if lab is not None and st.colorbar:
        cb = ax.figure.colorbar(sc, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label(label_name or "label")


# ---------------------------------------------------------------------------------------------- the tree
def _tree_layout(model: HGPLVM) -> dict[str, tuple[float, int]]:
    """(x slot, level) of every node: roots at level 0, a node one level below its deepest parent,
    leaves on the bottom level; x of an internal node = mean of its children's, then spread apart."""
    spec = model.spec
    level: dict[str, int] = {}
    for name in spec.top_down():
        ps = spec.parents(name)
        level[name] = 0 if not ps else max(level[p] for p in ps) + 1
    bottom = max(level.values())
    for leaf in spec.leaves:
        level[leaf] = bottom
    xs: dict[str, float] = {}
    slot = 0

    def visit(name: str) -> None:
        nonlocal slot
        if name in xs:
            return
        ns = spec[name]
        if ns.is_leaf:
            xs[name] = float(slot)
            slot += 1
            return
        for c in ns.children:
            visit(c)
        xs[name] = float(np.mean([xs[c] for c in ns.children]))

    for r in spec.roots:
        visit(r)
    # spread nodes of one level at least one slot apart (e.g. two roots over the same children)
    for lv in range(bottom + 1):
        names = sorted((n for n in level if level[n] == lv), key=lambda n: xs[n])
        for a, b in zip(names, names[1:], strict=False):
            if xs[b] < xs[a] + 1:
                xs[b] = xs[a] + 1
    return {n: (xs[n], level[n]) for n in level}


def _draw_pose(ax: Any, joints: np.ndarray, parents: np.ndarray, up: str, view: tuple[float, float]) -> None:
    """Bones of one pose on a 3D axes, world ``up`` axis vertical (a proper rotation of the axes)."""
    perm = {"y": (2, 0, 1), "z": (0, 1, 2)}[up]
    P = joints[:, perm]
    for j, p in enumerate(parents):
        if p >= 0:
            ax.plot(*[np.array([P[p, k], P[j, k]]) for k in range(3)], color="0.25", lw=2)
    ax.scatter(P[:, 0], P[:, 1], P[:, 2], s=8, color="k", depthshade=False)
    centre = (P.max(0) + P.min(0)) / 2
    # equal metres on every axis, the box shaped like the pose (a long dog fills a wide panel)
    half = np.maximum((P.max(0) - P.min(0)) / 2, 0.15 * float((P.max(0) - P.min(0)).max()) / 2 + 1e-3) * 1.05
    for k, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        setter(centre[k] - half[k], centre[k] + half[k])
    ax.set_box_aspect(tuple(half / half.max()))
    from matplotlib.ticker import MaxNLocator

    for axis, n in zip((ax.xaxis, ax.yaxis, ax.zaxis), 2 + np.round(2 * half / half.max()).astype(int), strict=True):
        axis.set_major_locator(MaxNLocator(int(n)))
    names = {"y": ("z (m)", "x (m)", "y, up (m)"), "z": ("x (m)", "y (m)", "z, up (m)")}[up]
    ax.set_xlabel(names[0], fontsize=8, labelpad=0)
    ax.set_ylabel(names[1], fontsize=8, labelpad=0)
    ax.zaxis.set_rotate_label(False)  # upright, not turned with the axis (it read upside down)
    ax.set_zlabel(names[2], fontsize=8, labelpad=2, rotation=90)
    ax.tick_params(labelsize=7, pad=0)
    ax.view_init(elev=view[0], azim=view[1])


def _pose_room(fig: Any, axes: Mapping[str, Any], model: HGPLVM, x_lo: float, x_hi: float, top: float,
               max_h: float) -> tuple[float, float, float]:
    """``(x0, width, height)`` in inches of the largest pose panel right of ``x_lo`` and below ``top`` that
    no tree edge crosses (the edges would otherwise be hidden behind it)."""
    W, H = fig.get_size_inches()
    segs = []
    for name in model.spec.names:
        for c in model.spec[name].children:
            pa, ca = axes[name].get_position(), axes[c].get_position()
            segs.append(np.array([[(pa.x0 + pa.width / 2) * W, (1 - pa.y0) * H + 0.34],
                                  [(ca.x0 + ca.width / 2) * W, (1 - ca.y1) * H - 0.24]]))
    t = np.linspace(0, 1, 200)[:, None]
    pts = np.concatenate([s[0] + t * (s[1] - s[0]) for s in segs]) if segs else np.zeros((0, 2))
    best = (x_lo, x_hi - x_lo, min(max_h, x_hi - x_lo) * 0.5)
    for x0 in np.linspace(x_lo, x_hi - 1.0, 12):
        for h in np.linspace(max_h, 1.0, 16):
            inside = (pts[:, 0] >= x0 - 0.1) & (pts[:, 1] <= top + h + 0.1)
            if not inside.any():
                w = x_hi - x0
                if min(w, h) > min(best[1], best[2]):
                    best = (float(x0), float(w), float(h))
                break
    return best


_POSE_KEYWORDS = {"pose_fn": "pose_fn", "parents": "parents", "up": "up", "pose_view": "view", "pose_title": "title"}


def plot_tree(
    model: HGPLVM,
    *,
    labels: Any = None,
    label_name: str | None = None,
    palette: Mapping[Any, Any] | None = None,
    sequences: Any = None,
    root: str | None = None,
    root_latent: Any = None,
    pose: PosePanel | None = None,
    style: TreeStyle | None = None,
    titles: Mapping[str, str] | None = None,
    suptitle: str | None = None,
    **keywords: Any,
) -> Figure:
    """The whole tree at once: one latent panel per node, laid out as the tree, and a pose panel.

    Parameters
    ----------
    model
        A trained :class:`~hgplvm.HGPLVM`.
    labels, label_name, palette, sequences
        As in :func:`plot_latent` (one legend for the whole figure).
    root
        The root to decode from (needed when the model has several roots).
    root_latent
        ``(q_root,)`` latent of ``root`` to decode; its decoded latent in every node below is marked with a
        red star. Default: the root's training latent nearest the mean of its training latents.
    pose
        The pose panel (:class:`PosePanel`: the caller's ``pose_fn`` from a decoded data row to joints, the
        joints' parents, the up axis, the view). Without it there is no pose panel.
    style
        How the panels are drawn and their size (:class:`TreeStyle`); one colour bar serves every panel
        when ``shade="relative"``.
    titles
        Node name -> panel title (default: the name and q).
    suptitle
        The figure's title.
    **keywords
        :class:`TreeStyle` fields (``shade=``, ``resolution=``, ``panel_size=``, ...), and the pose panel's
        fields as ``pose_fn=``, ``parents=``, ``up=``, ``pose_view=``, ``pose_title=`` (instead of ``pose``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    pose = _pose_panel(pose, {k: keywords.pop(k) for k in _POSE_KEYWORDS if k in keywords})
    st: TreeStyle = _with_fields(TreeStyle, style, keywords, "plot_tree")
    layout = _tree_layout(model)
    grid = _TreeGrid.of(layout, st.panel_size, pose is not None)
    fig = plt.figure(figsize=(grid.W, grid.H))
    if root is not None and root not in model.spec.roots:
        raise ValueError(f"{root!r} is not a root; roots: {list(model.spec.roots)}")
    rname = root if root is not None else model.spec.roots[0]
    if root_latent is None:  # the training latent nearest the mean of the root's latents
        Xr = model.nodes[rname].X.detach()
        root_latent = Xr[int(((Xr - Xr.mean(0)) ** 2).sum(1).argmin())]
    rl = torch.as_tensor(np.asarray(root_latent.detach().cpu() if isinstance(root_latent, torch.Tensor)
                                    else root_latent, dtype=np.float64),
                         dtype=model.dtype, device=model.device).reshape(1, -1)
    with torch.no_grad():
        dec = model.decode(rl, root=rname)
    marks = {k: v.detach().cpu().numpy() for k, v in dec.latents.items()}
    lab = _per_frame(model, labels, "labels")
    axes = _tree_panels(fig, model, layout, grid, st, lab, palette, sequences, marks, titles)
    lx = _tree_legend(fig, grid, lab, palette, label_name, rname)
    if st.shade is not None:
        _tree_colorbar(fig, grid, st, lx)
    if pose is not None:
        joints = _decoded_joints(pose, dec.mean[0].detach().cpu().numpy())
        pax = _pose_axes(fig, axes, model, grid)
        _draw_pose(pax, joints, np.asarray(pose.parents, dtype=np.int64).reshape(-1), pose.up, pose.view)
        lat_txt = ", ".join(f"{v:.2f}" for v in rl[0].tolist())
        pax.set_title(pose.title or f"pose decoded from\n{rname} latent ({lat_txt})", fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10, y=1 - 0.15 / grid.H)
    return fig


def _pose_panel(pose: PosePanel | None, given: dict[str, Any]) -> PosePanel | None:
    """``pose``, or the pose panel of the keywords ``pose_fn``, ``parents``, ``up``, ``pose_view``,
    ``pose_title`` (None without ``pose_fn``)."""
    if pose is not None:
        if given:
            raise ValueError(f"give the pose panel as pose=PosePanel(...) or as keywords {sorted(given)}, not both")
        if not isinstance(pose, PosePanel):
            raise ValueError(f"pose must be a PosePanel, got {type(pose).__name__}")
        return pose
    fields = {_POSE_KEYWORDS[k]: v for k, v in given.items()}
    if fields.get("up", "y") not in ("y", "z"):
        raise ValueError(f"up must be 'y' or 'z', got {fields['up']!r}")
    if fields.get("pose_fn") is None:
        return None
    return PosePanel(**{"parents": None, **fields})


@dataclass(frozen=True)
class _TreeGrid:
    """The tree figure's geometry in inches: cells of the latent panels, pads, and where the pose panel and
    the legend go (in the empty room beside the internal nodes, or in extra columns)."""

    n_cols: int
    n_rows: int
    cell_w: float
    cell_h: float
    inner: tuple[float, ...]
    left_free: float
    pose_inside: bool
    legend_inside: bool
    pose_extra: float
    W: float
    H: float
    top_pad: float = 0.7
    bottom_pad: float = 0.35
    side_pad: float = 0.35

    @classmethod
    def of(cls, layout: Mapping[str, tuple[float, int]], panel_size: float, with_pose: bool) -> _TreeGrid:
        n_cols = int(round(max(x for x, _ in layout.values()))) + 1
        n_rows = max(lv for _, lv in layout.values()) + 1
        cell_w, cell_h = panel_size, panel_size * 1.05
        top_pad, bottom_pad, side_pad = 0.7, 0.35, 0.35
        # empty room beside the internal nodes (in slots) takes the pose panel (right) and the legend (left)
        inner = tuple(x for x, lv in layout.values() if lv < n_rows - 1)
        right_free = (n_cols - 1) - max(inner) if inner else 0.0
        left_free = min(inner) if inner else 0.0
        pose_inside = with_pose and right_free >= 1.5
        legend_inside = left_free >= 1.5
        pose_extra = 2.0 if (with_pose and not pose_inside) else 0.0
        legend_extra = 0.0 if legend_inside else 0.9
        W = side_pad * 2 + (n_cols + pose_extra + legend_extra) * cell_w
        H = top_pad + n_rows * cell_h + bottom_pad
        return cls(n_cols, n_rows, cell_w, cell_h, inner, left_free, pose_inside, legend_inside, pose_extra, W, H,
                   top_pad, bottom_pad, side_pad)

    @property
    def upper_h(self) -> float:
        """Inches of the levels above the leaves."""
        return (self.n_rows - 1) * self.cell_h


def _tree_panels(fig: Any, model: HGPLVM, layout: Mapping[str, tuple[float, int]], grid: _TreeGrid,
                 st: TreeStyle, lab: np.ndarray | None, palette: Mapping[Any, Any] | None, sequences: Any,
                 marks: Mapping[str, np.ndarray], titles: Mapping[str, str] | None) -> dict[str, Any]:
    """One latent panel per node at its place in the tree, and the edges parent -> child."""
    from matplotlib.lines import Line2D

    W, H = grid.W, grid.H
    panel = dataclasses.replace(LatentStyle(**{f.name: getattr(st, f.name) for f in dataclasses.fields(LatentStyle)}),
                                colorbar=False, legend=False, point_size=6)
    axes: dict[str, Any] = {}
    w_frac, h_frac = 0.64 * grid.cell_w / W, 0.60 * grid.cell_h / H
    for name, (x, lv) in layout.items():
        cx = (grid.side_pad + (x + 0.5) * grid.cell_w) / W
        cy = 1 - (grid.top_pad + (lv + 0.5) * grid.cell_h) / H
        ax = fig.add_axes((cx - w_frac / 2, cy - h_frac / 2, w_frac, h_frac))
        q = model.nodes[name].latent_dim
        plot_latent(model, name, ax=ax, labels=lab, palette=palette, sequences=sequences, style=panel,
                    highlight=marks.get(name), title=(titles or {}).get(name, f"{name} (q={q})"))
        ax.title.set_fontsize(9)
        ax.xaxis.label.set_fontsize(7)
        ax.yaxis.label.set_fontsize(7)
        ax.tick_params(labelsize=7)
        axes[name] = ax
    # edges parent -> child in figure coordinates
    for name in model.spec.names:
        for c in model.spec[name].children:
            pa, ca = axes[name].get_position(), axes[c].get_position()
            fig.add_artist(Line2D([pa.x0 + pa.width / 2, ca.x0 + ca.width / 2],
                                  [pa.y0 - 0.34 / H, ca.y1 + 0.24 / H],
                                  transform=fig.transFigure, color="0.55", lw=1.0, zorder=0))
    return axes


def _tree_legend(fig: Any, grid: _TreeGrid, lab: np.ndarray | None, palette: Mapping[Any, Any] | None,
                 label_name: str | None, rname: str) -> float:
    """The figure's legend (categories and the decoded star), left of the tree or in the right-hand strip;
    returns its left edge (figure fraction)."""
    from matplotlib.lines import Line2D

    handles, names_ = [], []
    if lab is not None and _is_categorical(lab):
        for cat, col in (_category_colours(lab, palette) or {}).items():
            handles.append(Line2D([], [], marker="o", ls="-", color=col, markersize=5, lw=0.8))
            names_.append(str(cat))
    handles.append(Line2D([], [], marker="*", ls="", color="red", markeredgecolor="k", markersize=10))
    names_.append(f"decoded from {rname}")
    if grid.legend_inside:
        lx, ly = grid.side_pad / grid.W, 1 - grid.top_pad / grid.H
    else:
        lx, ly = (grid.side_pad + (grid.n_cols + grid.pose_extra) * grid.cell_w) / grid.W, 1 - grid.top_pad / grid.H
    fig.legend(handles, names_, loc="upper left", bbox_to_anchor=(lx, ly), fontsize=7,
               title=label_name, title_fontsize=7, frameon=False)
    return lx


def _tree_colorbar(fig: Any, grid: _TreeGrid, st: TreeStyle, lx: float) -> None:
    """One colour bar of the shading for every panel (below the legend)."""
    import matplotlib as mpl

    W, H = grid.W, grid.H
    if grid.legend_inside:
        cw = min(grid.left_free * grid.cell_w - 0.5, 2.4)
        cax = fig.add_axes((grid.side_pad / W + 0.1 / W, 1 - (grid.top_pad + max(grid.upper_h - 0.9, 1.6)) / H,
                            cw / W, 0.12 / H))
        orient = "horizontal"
    else:
        cax = fig.add_axes((lx + 0.15 / W, grid.bottom_pad / H + 0.05, 0.12 / W, min(0.35, 2.0 / H)))
        orient = "vertical"
    if st.shade == "relative":
        norm = mpl.colors.Normalize(0, 1)
        cb = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=st.shade_cmap), cax=cax, orientation=orient)
        cb.set_label("shading: posterior / prior variance\nof each node's GP (0 = pinned by data, 1 = unknown)",
                     fontsize=7)
    else:
        cb = fig.colorbar(mpl.cm.ScalarMappable(cmap=st.shade_cmap), cax=cax, orientation=orient)
        cb.set_label(f"shading: {st.shade} (own scale per panel)", fontsize=6)
    cb.ax.tick_params(labelsize=7)


def _decoded_joints(pose: PosePanel, cols: np.ndarray) -> np.ndarray:
    par = np.asarray(pose.parents, dtype=np.int64).reshape(-1)
    joints = np.asarray(pose.pose_fn(cols), dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != 3 or joints.shape[0] != par.shape[0]:
        raise ValueError(f"pose_fn must return ({par.shape[0]}, 3) joints to match parents, got {joints.shape}")
    return joints


def _pose_axes(fig: Any, axes: Mapping[str, Any], model: HGPLVM, grid: _TreeGrid) -> Any:
    """The pose panel's 3D axes: in the room right of the internal nodes, or in the extra columns."""
    if grid.pose_inside:
        x0, pw_in, ph_in = _pose_room(fig, axes, model, grid.side_pad + (max(grid.inner) + 0.8) * grid.cell_w,
                                      grid.side_pad + grid.n_cols * grid.cell_w, grid.top_pad,
                                      max(grid.upper_h - 0.3, 0.6 * grid.cell_h))
    else:
        x0 = grid.side_pad + grid.n_cols * grid.cell_w
        pw_in, ph_in = grid.pose_extra * grid.cell_w, min(grid.H - grid.top_pad - grid.bottom_pad,
                                                          grid.pose_extra * grid.cell_w)
    return fig.add_axes((x0 / grid.W, 1 - (grid.top_pad + ph_in) / grid.H, pw_in / grid.W, ph_in / grid.H),
                        projection="3d")


# ---------------------------------------------------------------------------------------------- training
def plot_objective(states: Sequence[FitState], *, ax: Axes | None = None, per_frame: bool = True,
                   label: str | None = None) -> Axes:
    """The training curve: log joint per frame (or total) against the optimiser step."""
    import matplotlib.pyplot as plt

    if not states:
        raise ValueError("no training states to plot (fit returned an empty list)")
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.2))
    steps = [s.step for s in states]
    vals = [s.per_frame if per_frame else s.objective for s in states]
    ax.plot(steps, vals, "-", lw=1.5, label=label)
    ax.set_xlabel("optimiser step (L-BFGS iteration)")
    ax.set_ylabel("log joint per frame (nats)" if per_frame else "log joint, total over frames (nats)")
    ax.set_title(f"training: stopped with '{states[-1].status}'")
    ax.grid(alpha=0.3)
    if label:
        ax.legend(fontsize=8)
    return ax
