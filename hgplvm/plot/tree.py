"""The whole tree at once (:func:`plot_tree`): a latent panel per node laid out as the tree, and a pose
panel (:class:`PosePanel`); see :mod:`hgplvm.plot`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ._common import category_colours, is_categorical, per_frame, with_fields
from .latent import LatentStyle, plot_latent

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from ..model import HGPLVM

__all__ = ["plot_tree", "TreeStyle", "PosePanel"]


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
    st: TreeStyle = with_fields(TreeStyle, style, keywords, "plot_tree")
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
    lab = per_frame(model, labels, "labels")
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
    if lab is not None and is_categorical(lab):
        for cat, col in (category_colours(lab, palette) or {}).items():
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
