"""One node's latent space (:func:`plot_latent`, drawn as :class:`LatentStyle` says) and the training curve
(:func:`plot_objective`); see :mod:`hgplvm.plot`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ._common import (
    SHADE_LABEL,
    SHADES,
    category_colours,
    frame_rows,
    node_name,
    per_frame,
    with_fields,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

    from ..model import HGPLVM
    from ..training import FitState

__all__ = ["relevant_dims", "latent_grid_variance", "plot_latent", "plot_objective", "LatentStyle"]


def relevant_dims(model: HGPLVM, node: str | None = None, k: int = 2) -> tuple[int, ...]:
    """The ``k`` latent dimensions of ``node`` with the smallest ARD lengthscales (most relevant first).

    A node with fewer than ``k`` dimensions returns all of them. Kernels without lengthscales (linear)
    count as lengthscale 1 for every dimension, which keeps the natural order.
    """
    name = node_name(model, node)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    ls = model.nodes[name].lengthscale.detach().cpu().numpy()
    order = np.argsort(ls, kind="stable")
    return tuple(int(i) for i in order[: min(k, ls.shape[0])])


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
    name = node_name(model, node)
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

    name = node_name(model, node)
    st: LatentStyle = with_fields(LatentStyle, style, style_fields, "plot_latent")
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
        cb.set_label(SHADE_LABEL[st.shade], fontsize=8)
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
    rows = frame_rows(model, name)
    lab = per_frame(model, labels, "labels")
    cat_map = category_colours(lab, palette)
    lab = None if lab is None else lab[rows]
    if cat_map is not None:
        assert lab is not None
        cat_map = {c: col for c, col in cat_map.items() if c in set(lab.tolist())}
    seq = per_frame(model, sequences, "sequences")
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
