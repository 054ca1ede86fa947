"""Minimal figures for the demo: a latent-space plot and fitted-vs-true poses (matplotlib, Agg-safe).

Placeholders until ``hgplvm/plot.py`` and the skeleton-side pose plots exist; each function reads state
only and returns a matplotlib ``Figure``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hgplvm import HGPLVM


__all__ = ["latent_space_figure", "pose_figure", "save_figure"]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "ps", "cairo") and not _has_display():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def latent_space_figure(model: HGPLVM, node: str | None = None, *, fitted: np.ndarray | None = None,
                        labels: Sequence[Any] | None = None, title: str | None = None):
    """Training latents of one node (default the root) in its two most relevant dimensions (smallest
    lengthscales), the predictive variance shaded, and optional fitted latents ``(T, q)`` on top.

    Parameters
    ----------
    model
        An :class:`hgplvm.HGPLVM`.
    node
        Node name (default: the root).
    fitted
        ``(T, q)`` latents of fitted frames, drawn as crosses.
    labels
        ``(N,)`` a label per training frame (e.g. the sequence) for the colours.
    """
    import torch

    plt = _plt()
    node = node or model.spec.roots[0]
    n = model.node(node)
    X = n.X.detach().cpu().numpy()
    q = X.shape[1]
    ls = n.lengthscale.detach().cpu().numpy()
    dims = list(np.argsort(ls)[:2]) if q >= 2 else [0, 0]
    fig, ax = plt.subplots(figsize=(6, 5))
    if q >= 2:
        lo, hi = X[:, dims].min(0) - 0.5, X[:, dims].max(0) + 0.5
        g0, g1 = np.meshgrid(np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60))
        grid = np.tile(X.mean(0), (g0.size, 1))
        grid[:, dims[0]], grid[:, dims[1]] = g0.ravel(), g1.ravel()
        post = model.posteriors()[node]
        with torch.no_grad():
            _, var = n.predict(post, torch.as_tensor(grid, dtype=model.dtype), with_var=True)
        assert var is not None
        im = ax.imshow(np.log(var.cpu().numpy().reshape(g0.shape)), origin="lower", cmap="Greys",
                       extent=(lo[0], hi[0], lo[1], hi[1]), aspect="auto", alpha=0.6)
        fig.colorbar(im, ax=ax, label="log predictive variance")
    cats = None if labels is None else np.unique(np.asarray(labels))
    if cats is not None and len(cats) <= 10:  # a legend entry per category (e.g. gait)
        lab = np.asarray(labels)
        for k, cat in enumerate(cats):
            sel = lab == cat
            ax.scatter(X[sel, dims[0]], X[sel, dims[1]], s=8, color=plt.get_cmap("tab10")(k),
                       label=f"training: {cat}")
    else:
        c = None if labels is None else np.unique(np.asarray(labels), return_inverse=True)[1]
        ax.scatter(X[:, dims[0]], X[:, dims[1]], c=c, s=6, cmap="tab20", label="training frames")
    if fitted is not None and len(fitted):
        F = np.asarray(fitted)
        ax.scatter(F[:, dims[0]], F[:, dims[1]], marker="x", s=28, c="black", label="fitted held-out frames")
    ax.set_xlabel(f"latent dim {dims[0]} (lengthscale {ls[dims[0]]:.2g})")
    ax.set_ylabel(f"latent dim {dims[1]} (lengthscale {ls[dims[1]]:.2g})" if q >= 2 else "")
    ax.set_title(title or f"node {node!r}: latent space")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def pose_figure(skeleton: Any, truth: np.ndarray, fitted: np.ndarray, observed: np.ndarray | None = None, *,
                frames: Sequence[int] | None = None, title: str | None = None):
    """Fitted against true poses, a few frames side by side (3D, metres).

    Parameters
    ----------
    skeleton
        The skeleton (parents define the bones; end sites after the joints when ``P > J``).
    truth, fitted
        ``(T, P, 3)``.
    observed
        ``(T, P, 3)`` the noisy input (NaN = missing), drawn as dots.
    frames
        Frames to draw (default four spread over the sequence).
    """
    plt = _plt()
    T, P, _ = truth.shape
    parents = np.concatenate([[-1], skeleton.parents[1:], skeleton.end_site_parents])[:P]
    frames = list(frames) if frames is not None else sorted(set(np.linspace(0, T - 1, min(4, T)).astype(int)))
    fig = plt.figure(figsize=(4.2 * len(frames), 4.4))
    from matplotlib.ticker import MaxNLocator

    for i, f in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        for pts, colour, lab, lw in ((truth[f], "black", "truth", 2.2), (fitted[f], "tab:blue", "H-GPLVM fit", 1.6)):
            for j in range(1, P):
                p = parents[j]
                # camera/world Y up: plot (x, z, y)
                ax.plot([pts[p, 0], pts[j, 0]], [pts[p, 2], pts[j, 2]], [pts[p, 1], pts[j, 1]], color=colour,
                        lw=lw, label=lab if j == 1 else None, solid_capstyle="round")
        if observed is not None:
            o = observed[f]
            ax.scatter(o[:, 0], o[:, 2], o[:, 1], s=14, c="tab:red", alpha=0.8, depthshade=False,
                       label="noisy input")
        t = truth[f]
        c = 0.5 * (np.nanmax(t, axis=0) + np.nanmin(t, axis=0))
        r = max(0.15, 0.55 * float(np.nanmax(np.ptp(t, axis=0))))  # the dog fills the box, equal axes
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[2] - r, c[2] + r)
        ax.set_zlim(c[1] - r, c[1] + r)
        ax.set_box_aspect((1, 1, 1))
        # look at the dog from its side: perpendicular to the long horizontal axis of its points
        xz = t[:, [0, 2]] - np.nanmean(t[:, [0, 2]], axis=0)
        long_axis = np.linalg.svd(xz[~np.isnan(xz).any(1)], full_matrices=False)[2][0]
        ax.view_init(elev=12, azim=float(np.degrees(np.arctan2(long_axis[1], long_axis[0]))) + 90)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        ax.tick_params(labelsize=8)
        ax.set_title(f"frame {f}", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.zaxis.set_rotate_label(False)
        ax.set_zlabel("y, up (m)", rotation=90)
        if i == 0:
            ax.legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_figure(fig: Any, path: Any, dpi: int = 110) -> None:
    """Save a figure atomically (temporary file + rename) and close it."""
    from pathlib import Path

    from hgplvm.atomic import atomic_write

    try:
        with atomic_write(path, suffix=Path(path).suffix) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        _plt().close(fig)
