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

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .model import HGPLVM
    from .training import FitState

__all__ = ["relevant_dims", "latent_grid_variance", "plot_latent", "plot_tree", "plot_objective"]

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
    trajectories: bool = True,
    shade: str | None = "relative",
    resolution: int = 60,
    margin: float = 0.15,
    cmap: str = "viridis",
    shade_cmap: str = "Greys",
    colorbar: bool = True,
    legend: bool = True,
    title: str | None = None,
    point_size: float = 14.0,
    highlight: Any = None,
    highlight_label: str = "chosen latent",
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
    trajectories
        Draw those lines.
    shade
        ``"relative"`` (default), ``"variance"``, ``"precision"`` or None; see the module docstring.
    resolution, margin
        Grid of the shading (points per axis) and the room around the latents (fraction of their range).
    cmap, shade_cmap
        Colour maps of continuous labels and of the shading.
    colorbar, legend
        Add the shading's colour bar (and the labels' one, when continuous) and the legend of categories.
    title
        Default: the node's name and its latent dimension.
    highlight
        ``(k, q)`` latent points of this node to mark with a star (e.g. a decoded or fitted latent).

    Returns
    -------
    matplotlib.axes.Axes
    """
    import matplotlib.pyplot as plt

    name = _node_name(model, node)
    if shade not in SHADES:
        raise ValueError(f"shade must be one of {SHADES}, got {shade!r}")
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4.2))
    n = model.nodes[name]
    X = n.X.detach().cpu().numpy()
    q = X.shape[1]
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
    seq = seq[rows]
    ls = n.lengthscale.detach().cpu().numpy()

    if q == 1:
        x = X[:, 0]
        y = np.arange(x.shape[0], dtype=np.float64)
        xlabel = f"latent dim 0 (lengthscale {ls[0]:.2g})"
        ylabel = "training frame (order in the node)"
        if shade is not None:
            lo, hi = x.min(), x.max()
            pad = margin * max(hi - lo, 1e-6)
            g = np.linspace(lo - pad, hi + pad, resolution)
            post = model.posteriors()[name]
            with torch.no_grad():
                gt = torch.as_tensor(g[:, None], dtype=n.X.dtype, device=n.X.device)
                _, var = n.predict(post, gt, with_var=True)
                assert var is not None
                if shade == "relative":
                    v = (var / n.kernel(gt, diag=True).clamp_min(1e-12)).clamp(0, 1)
                else:
                    v = var if shade == "variance" else 1.0 / var
            v = v.cpu().numpy()[None, :]
            im = ax.imshow(np.repeat(v, 2, 0), extent=(g[0], g[-1], y[0] - 0.5, y[-1] + 0.5), origin="lower",
                           aspect="auto", cmap=shade_cmap, vmin=0 if shade == "relative" else None,
                           vmax=1 if shade == "relative" else None, interpolation="bilinear", zorder=0)
    else:
        dims = tuple(relevant_dims(model, name, 2) if dims is None else dims)
        if len(dims) != 2 or len(set(dims)) != 2 or not all(0 <= d < q for d in dims):
            raise ValueError(f"dims must be two different dimensions in 0..{q - 1} of node {name!r}, got {dims}")
        x, y = X[:, dims[0]], X[:, dims[1]]
        xlabel = f"latent dim {dims[0]} (lengthscale {ls[dims[0]]:.2g})"
        ylabel = f"latent dim {dims[1]} (lengthscale {ls[dims[1]]:.2g})"
        if shade is not None:
            gx, gy, vals = latent_grid_variance(model, name, dims=dims, resolution=resolution, margin=margin,
                                                shade=shade)
            im = ax.imshow(vals, extent=(gx[0], gx[-1], gy[0], gy[-1]), origin="lower", aspect="auto",
                           cmap=shade_cmap, vmin=0 if shade == "relative" else None,
                           vmax=1 if shade == "relative" else None, interpolation="bilinear", zorder=0)

    if trajectories:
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
    if cat_map is not None:
        assert lab is not None
        for cat, col in cat_map.items():
            m = lab == cat
            ax.scatter(x[m], y[m], s=point_size, color=col, edgecolors="white", linewidths=0.3, label=str(cat),
                       zorder=2)
    else:
        sc = ax.scatter(x, y, s=point_size, c="C0" if lab is None else lab.astype(np.float64),
                        cmap=cmap if lab is not None else None,
                        edgecolors="white", linewidths=0.3, zorder=2,
                        label="training latents" if lab is None else None)
        if lab is not None and colorbar:
            cb = ax.figure.colorbar(sc, ax=ax, fraction=0.046, pad=0.02)
            cb.set_label(label_name or "label")
    if highlight is not None:
        h = np.asarray(highlight.detach().cpu() if isinstance(highlight, torch.Tensor) else highlight,
                       dtype=np.float64).reshape(-1, q)
        hx = h[:, 0] if q == 1 else h[:, dims[0]]
        hy = np.full(h.shape[0], -0.5 + 0.0) if q == 1 else h[:, dims[1]]
        ax.scatter(hx, hy, s=point_size * 12, marker="*", color="red", edgecolors="black", linewidths=0.6,
                   zorder=3, label=highlight_label)
    if shade is not None and colorbar:
        cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label(_SHADE_LABEL[shade], fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title if title is not None else f"{name} (q = {q})")
    if legend and (cat_map is not None or highlight is not None):
        ax.legend(title=label_name if cat_map is not None else None, fontsize=7, title_fontsize=7,
                  loc="best", framealpha=0.8)
    return ax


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


def plot_tree(
    model: HGPLVM,
    *,
    labels: Any = None,
    label_name: str | None = None,
    palette: Mapping[Any, Any] | None = None,
    sequences: Any = None,
    root: str | None = None,
    root_latent: Any = None,
    pose_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    parents: Any = None,
    up: str = "y",
    pose_view: tuple[float, float] = (12.0, 30.0),
    shade: str | None = "relative",
    resolution: int = 40,
    panel_size: float = 2.3,
    titles: Mapping[str, str] | None = None,
    suptitle: str | None = None,
    pose_title: str | None = None,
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
    pose_fn
        ``pose_fn(columns (D,) in Y's units) -> joints (J, 3)``: turns the decoded data row into joint
        positions (the caller's skeleton code). Without it there is no pose panel.
    parents
        ``(J,)`` parent index of each joint (-1 for the root) for drawing bones; needed with ``pose_fn``.
    up
        The world's vertical axis, ``"y"`` or ``"z"``, drawn upwards in the pose panel.
    pose_view
        ``(elevation, azimuth)`` of the pose panel's camera in degrees (matplotlib's convention; the
        default looks at the side of a skeleton facing world +x, slightly from the front).
    shade, resolution
        As in :func:`plot_latent`; one colour bar serves every panel when ``shade="relative"``.
    panel_size
        Inches per latent panel.
    titles
        Node name -> panel title (default: the name and q).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    if pose_fn is not None and parents is None:
        raise ValueError("pose_fn needs the joints' parents array (parents=...) to draw bones")
    if up not in ("y", "z"):
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    layout = _tree_layout(model)
    n_cols = int(round(max(x for x, _ in layout.values()))) + 1
    n_rows = max(lv for _, lv in layout.values()) + 1
    cell_w, cell_h = panel_size, panel_size * 1.05
    top_pad, bottom_pad, side_pad = 0.7, 0.35, 0.35
    # empty room beside the internal nodes (in slots) takes the pose panel (right) and the legend (left)
    inner = [x for x, lv in layout.values() if lv < n_rows - 1]
    right_free = (n_cols - 1) - max(inner) if inner else 0.0
    left_free = min(inner) if inner else 0.0
    pose_inside = pose_fn is not None and right_free >= 1.5
    legend_inside = left_free >= 1.5
    pose_extra = 2.0 if (pose_fn is not None and not pose_inside) else 0.0
    legend_extra = 0.0 if legend_inside else 0.9
    W = side_pad * 2 + (n_cols + pose_extra + legend_extra) * cell_w
    H = top_pad + n_rows * cell_h + bottom_pad
    fig = plt.figure(figsize=(W, H))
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
    axes: dict[str, Any] = {}
    w_frac, h_frac = 0.64 * cell_w / W, 0.60 * cell_h / H
    for name, (x, lv) in layout.items():
        cx = (side_pad + (x + 0.5) * cell_w) / W
        cy = 1 - (top_pad + (lv + 0.5) * cell_h) / H
        ax = fig.add_axes((cx - w_frac / 2, cy - h_frac / 2, w_frac, h_frac))
        q = model.nodes[name].latent_dim
        plot_latent(model, name, ax=ax, labels=lab, palette=palette, sequences=sequences, shade=shade, resolution=resolution,
                    colorbar=False, legend=False, point_size=6,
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
    # legend and colour bar in the right-hand strip
    handles, names_ = [], []
    if lab is not None and _is_categorical(lab):
        for cat, col in (_category_colours(lab, palette) or {}).items():
            handles.append(Line2D([], [], marker="o", ls="-", color=col, markersize=5, lw=0.8))
            names_.append(str(cat))
    handles.append(Line2D([], [], marker="*", ls="", color="red", markeredgecolor="k", markersize=10))
    names_.append(f"decoded from {rname}")
    upper_h = (n_rows - 1) * cell_h  # inches of the levels above the leaves
    if legend_inside:
        lx, ly = side_pad / W, 1 - top_pad / H
    else:
        lx, ly = (side_pad + (n_cols + pose_extra) * cell_w) / W, 1 - top_pad / H
    fig.legend(handles, names_, loc="upper left", bbox_to_anchor=(lx, ly), fontsize=7,
               title=label_name, title_fontsize=7, frameon=False)
    if shade is not None:
        import matplotlib as mpl

        if legend_inside:
            cw = min(left_free * cell_w - 0.5, 2.4)
            cax = fig.add_axes((side_pad / W + 0.1 / W, 1 - (top_pad + max(upper_h - 0.9, 1.6)) / H,
                                cw / W, 0.12 / H))
            orient = "horizontal"
        else:
            cax = fig.add_axes((lx + 0.15 / W, bottom_pad / H + 0.05, 0.12 / W, min(0.35, 2.0 / H)))
            orient = "vertical"
        if shade == "relative":
            norm = mpl.colors.Normalize(0, 1)
            cb = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap="Greys"), cax=cax, orientation=orient)
            cb.set_label("shading: posterior / prior variance\nof each node's GP (0 = pinned by data, 1 = unknown)",
                         fontsize=7)
        else:
            cb = fig.colorbar(mpl.cm.ScalarMappable(cmap="Greys"), cax=cax, orientation=orient)
            cb.set_label(f"shading: {shade} (own scale per panel)", fontsize=6)
        cb.ax.tick_params(labelsize=7)
    if pose_fn is not None:
        par = np.asarray(parents, dtype=np.int64).reshape(-1)
        cols = dec.mean[0].detach().cpu().numpy()
        joints = np.asarray(pose_fn(cols), dtype=np.float64)
        if joints.ndim != 2 or joints.shape[1] != 3 or joints.shape[0] != par.shape[0]:
            raise ValueError(f"pose_fn must return ({par.shape[0]}, 3) joints to match parents, got {joints.shape}")
        if pose_inside:
            x0, pw_in, ph_in = _pose_room(fig, axes, model, side_pad + (max(inner) + 0.8) * cell_w,
                                          side_pad + n_cols * cell_w, top_pad, max(upper_h - 0.3, 0.6 * cell_h))
        else:
            x0 = side_pad + n_cols * cell_w
            pw_in, ph_in = pose_extra * cell_w, min(H - top_pad - bottom_pad, pose_extra * cell_w)
        pax = fig.add_axes((x0 / W, 1 - (top_pad + ph_in) / H, pw_in / W, ph_in / H), projection="3d")
        _draw_pose(pax, joints, par, up, pose_view)
        lat_txt = ", ".join(f"{v:.2f}" for v in rl[0].tolist())
        pax.set_title(pose_title or f"pose decoded from\n{rname} latent ({lat_txt})", fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10, y=1 - 0.15 / H)
    return fig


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
