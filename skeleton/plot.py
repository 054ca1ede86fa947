"""Looking at poses: 3D skeletons, overlays, animations and per-joint credible ellipsoids (matplotlib).

The world is Y up (the MANN and RGBD-Dog convention; ``up="z"`` for Z-up data). A 3D matplotlib axes
draws its third axis upwards, so world points ``(x, y, z)`` are drawn at ``(z, x, y)``: a cyclic
permutation of the axes, which is a proper rotation (nothing is mirrored), and every axis keeps its
name and its unit (metres) in the labels.

* :func:`plot_pose` -- one frame's bones and joints; occluded joints marked.
* :func:`plot_overlay` -- several versions of one pose (true / noisy / fitted, ...) with a legend.
* :func:`animate` -- one or several motions to a GIF (pillow) or an MP4 (needs ffmpeg), written atomically.
* :func:`joint_covariances`, :func:`plot_ellipsoids` -- the mean pose of pose samples with each joint's
  credible ellipsoid (a Gaussian fitted to that joint's samples, at a chosen probability).

matplotlib is imported inside the functions. This module knows nothing of Gaussian processes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._atomic import atomic_write
from .skeleton import Skeleton

if TYPE_CHECKING:  # pragma: no cover
    from mpl_toolkits.mplot3d.axes3d import Axes3D

__all__ = [
    "bone_parents",
    "to_plot_coords",
    "set_equal_3d",
    "plot_pose",
    "plot_overlay",
    "animate",
    "joint_covariances",
    "ellipsoid_radius",
    "ellipsoid_surface",
    "plot_ellipsoids",
    "OVERLAY_STYLES",
    "View",
    "PoseStyle",
    "EllipsoidStyle",
]

_PERM = {"y": (2, 0, 1), "z": (0, 1, 2)}
_AXIS_LABELS = {"y": ("z (m)", "x (m)", "y, up (m)"), "z": ("x (m)", "y (m)", "z, up (m)")}

#: Default styles of :func:`plot_overlay` by pose name; other names cycle through the C0.. colours.
OVERLAY_STYLES: dict[str, dict[str, Any]] = {
    "true": {"color": "black", "linestyle": "-", "marker": "o", "linewidth": 2.0},
    "noisy": {"color": "tab:orange", "linestyle": ":", "marker": "^", "linewidth": 1.2},
    "fitted": {"color": "tab:blue", "linestyle": "--", "marker": "s", "linewidth": 1.8},
}


# ---------------------------------------------------------------------------------------------- helpers
def bone_parents(skeleton: Skeleton | Sequence[int] | np.ndarray, num_points: int) -> np.ndarray:
    """Parent index of each of ``num_points`` points (-1: no bone).

    A :class:`~skeleton.Skeleton` gives its joints' parents, followed by its end sites' parents when
    ``num_points`` is ``J + E`` (positions with end sites); a plain array is used as is.
    """
    if isinstance(skeleton, Skeleton):
        J, E = skeleton.num_joints, skeleton.num_end_sites
        if num_points == J:
            return np.asarray(skeleton.parents, dtype=np.int64)
        if num_points == J + E:
            return np.concatenate([skeleton.parents, skeleton.end_site_parents]).astype(np.int64)
        raise ValueError(f"poses have {num_points} points; the skeleton has {J} joints and {E} end sites")
    par = np.asarray(skeleton, dtype=np.int64).reshape(-1)
    if par.shape[0] != num_points:
        raise ValueError(f"parents has {par.shape[0]} entries but poses have {num_points} points")
    if np.any(par >= num_points) or np.any(par < -1):
        raise ValueError("parents must be -1 or an index of another point")
    return par


def _check_points(points: Any, what: str, ndim: int = 2, allow_missing: bool = False) -> np.ndarray:
    """Validated ``(J, 3)`` / ``(T, J, 3)`` float array; with ``allow_missing`` a point may be NaN in all
    three coordinates (a missing joint), never partly NaN or infinite."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != ndim or P.shape[-1] != 3:
        shape = "(J, 3)" if ndim == 2 else "(T, J, 3)"
        raise ValueError(f"{what} must have shape {shape}, got {P.shape}")
    nan = np.isnan(P)
    if allow_missing:
        if np.isinf(P).any() or (nan.any(-1) & ~nan.all(-1)).any():
            raise ValueError(f"{what} contains inf or a partly-NaN point (a missing joint is NaN in x, y and z)")
        if nan.all():
            raise ValueError(f"{what} has no finite point")
    elif not np.all(np.isfinite(P)):
        raise ValueError(f"{what} contains NaN or inf")
    return P


def _check_up(up: str) -> tuple[int, int, int]:
    if up not in _PERM:
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    return _PERM[up]


def to_plot_coords(points: Any, up: str = "y") -> np.ndarray:
    """World points ``(..., 3)`` to the 3D axes' ``(..., 3)`` with the world's ``up`` axis drawn upwards."""
    P = np.asarray(points, dtype=np.float64)
    return P[..., list(_check_up(up))]


def _new_3d_axes(ax: Axes3D | None, figsize: tuple[float, float] = (4.5, 4.5)) -> Axes3D:
    import matplotlib.pyplot as plt

    if ax is None:
        fig = plt.figure(figsize=figsize)
        ax = fig.add_subplot(projection="3d")
    elif getattr(ax, "name", "") != "3d":
        raise ValueError("ax must be a 3D axes (fig.add_subplot(projection='3d'))")
    return ax


def set_equal_3d(ax: Any, plot_points: np.ndarray, margin: float = 0.05, up: str = "y") -> None:
    """Cube limits around ``plot_points`` (already in plot coordinates), equal aspect, metre labels."""
    P = np.asarray(plot_points, dtype=np.float64).reshape(-1, 3)
    lo, hi = P.min(0), P.max(0)
    centre = (lo + hi) / 2
    half = max(float((hi - lo).max()) / 2, 1e-3) * (1 + margin)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    lx, ly, lz = _AXIS_LABELS[up]
    ax.set_xlabel(lx)
    ax.set_ylabel(ly)
    # matplotlib turns a 3D axis label with the axis, which left "y, up" upside down: keep it upright
    ax.zaxis.set_rotate_label(False)
    ax.set_zlabel(lz, rotation=90)


# ---------------------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class View:
    """The world's vertical axis and the camera of a new 3D axes.

    Attributes
    ----------
    up
        The world's vertical axis (``"y"`` or ``"z"``), drawn upwards.
    elev, azim
        The camera of a new axes (degrees; matplotlib's convention).
    """

    up: str = "y"
    elev: float = 15.0
    azim: float = -60.0

    def __post_init__(self) -> None:
        _check_up(self.up)


@dataclass(frozen=True)
class PoseStyle:
    """How :func:`plot_pose` draws bones (lines) and joints (markers; ``marker=""`` for none)."""

    color: Any = "tab:blue"
    linestyle: str = "-"
    linewidth: float = 2.0
    marker: str = "o"
    markersize: float = 14.0
    alpha: float = 1.0


@dataclass(frozen=True)
class EllipsoidStyle:
    """How :func:`plot_ellipsoids` draws the ellipsoids: colour, opacity, mesh ``resolution`` (longitudes),
    and ``magnify``: every ellipsoid drawn this many times larger about its centre (small spreads are
    invisible at the scale of a skeleton; the legend says so when it is not 1)."""

    color: Any = "tab:purple"
    alpha: float = 0.25
    resolution: int = 12
    magnify: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.magnify) and self.magnify > 0):
            raise ValueError(f"magnify must be positive, got {self.magnify}")


def _options(func: str, keywords: dict[str, Any], *given: tuple[Any, Any]) -> list[Any]:
    """The options objects of ``func``: each ``(class, object or None)`` with its fields in ``keywords``
    replaced (the options may come as objects or as keywords)."""
    known = {f.name: cls for cls, _ in given for f in dataclasses.fields(cls)}
    bad = sorted(set(keywords) - set(known))
    if bad:
        raise TypeError(f"{func}() got unexpected keyword arguments {bad}")
    out = []
    for cls, obj in given:
        fields = {k: v for k, v in keywords.items() if known[k] is cls}
        if obj is None:
            out.append(cls(**fields))
        elif not isinstance(obj, cls):
            raise ValueError(f"{func}: expected a {cls.__name__}, got {type(obj).__name__}")
        else:
            out.append(dataclasses.replace(obj, **fields) if fields else obj)
    return out


# ---------------------------------------------------------------------------------------------- poses
def plot_pose(
    joints: Any,
    skeleton: Skeleton | Sequence[int] | np.ndarray,
    *,
    ax: Axes3D | None = None,
    style: PoseStyle | None = None,
    label: str | None = None,
    occluded: Any = None,
    hidden: Any = None,
    view: View | None = None,
    set_limits: bool = True,
    title: str | None = None,
    **keywords: Any,
) -> Any:
    """Draw one pose: bones as lines from each point to its parent, joints as markers.

    Parameters
    ----------
    joints
        ``(J, 3)`` (or ``(J + E, 3)`` with end sites) world positions, metres. A point that is NaN in all
        three coordinates is missing: it is not drawn, nor are its bones.
    skeleton
        A :class:`~skeleton.Skeleton` or the ``(J,)`` parents array (-1 for the root).
    ax
        A 3D axes; a new figure when None.
    style
        Colour, line and marker (:class:`PoseStyle`).
    label
        Legend entry of the pose.
    occluded
        ``(J,)`` bool, True where a joint was not observed: drawn as a red cross instead of a marker.
    hidden
        ``(J,)`` bool, True for points not to draw at all (nor their bones), e.g. the missing joints of a
        noisy observation.
    view
        The world's up axis and the camera of a new axes (:class:`View`).
    set_limits
        Fit the axes' cube to this pose (turn off when drawing several poses; see :func:`plot_overlay`).
    title
        The axes' title.
    **keywords
        :class:`PoseStyle` and :class:`View` fields (``color=``, ``linewidth=``, ``up=``, ``elev=``, ...),
        replacing those of ``style`` and ``view``.

    Returns
    -------
    mpl_toolkits.mplot3d.axes3d.Axes3D
    """
    st, vw = _options("plot_pose", keywords, (PoseStyle, style), (View, view))
    P = _check_points(joints, "joints", allow_missing=True)
    par = bone_parents(skeleton, P.shape[0])
    perm = list(_check_up(vw.up))
    new = ax is None
    ax = _new_3d_axes(ax)
    Q = P[:, perm]
    occ = np.zeros(P.shape[0], dtype=bool) if occluded is None else np.asarray(occluded, dtype=bool).reshape(-1)
    if occ.shape[0] != P.shape[0]:
        raise ValueError(f"occluded must have {P.shape[0]} entries (one per point), got {occ.shape[0]}")
    hid = np.zeros(P.shape[0], dtype=bool) if hidden is None else np.asarray(hidden, dtype=bool).reshape(-1)
    if hid.shape[0] != P.shape[0]:
        raise ValueError(f"hidden must have {P.shape[0]} entries (one per point), got {hid.shape[0]}")
    hid = hid | np.isnan(P).any(-1)  # missing points are not drawn
    first = True
    for j, p in enumerate(par):
        if p < 0 or hid[j] or hid[p]:
            continue
        ax.plot(Q[[p, j], 0], Q[[p, j], 1], Q[[p, j], 2], linestyle=st.linestyle, color=st.color, lw=st.linewidth,
                alpha=st.alpha, label=label if first else None)
        first = False
    vis = ~occ & ~hid
    occ = occ & ~hid
    if st.marker:
        ax.scatter(Q[vis, 0], Q[vis, 1], Q[vis, 2], marker=st.marker, s=st.markersize, color=st.color, alpha=st.alpha,
                   depthshade=False, label=label if first else None)
    if occ.any():
        ax.scatter(Q[occ, 0], Q[occ, 1], Q[occ, 2], marker="x", s=st.markersize * 3.5, color="red",
                   linewidths=2.0, depthshade=False)
    if set_limits:
        set_equal_3d(ax, Q[~hid] if (~hid).any() else Q, up=vw.up)
    if new:
        ax.view_init(elev=vw.elev, azim=vw.azim)
    if title is not None:
        ax.set_title(title)
    return ax


def plot_overlay(
    poses: Mapping[str, Any],
    skeleton: Skeleton | Sequence[int] | np.ndarray,
    *,
    occluded: Any = None,
    occluded_on: str | None = None,
    ax: Axes3D | None = None,
    styles: Mapping[str, Mapping[str, Any]] | None = None,
    up: str = "y",
    elev: float = 15.0,
    azim: float = -60.0,
    title: str | None = None,
    legend: bool = True,
) -> Any:
    """Several versions of one pose on one axes, e.g. ``{"true": ..., "noisy": ..., "fitted": ...}``.

    Parameters
    ----------
    poses
        Name -> ``(J, 3)`` world positions (metres), all with the same number of points; NaN points
        (all three coordinates) are missing and not drawn.
    skeleton
        A :class:`~skeleton.Skeleton` or the parents array.
    occluded
        ``(J,)`` bool, True where a joint was not observed (e.g. occluded in the image).
    occluded_on
        The pose on which occluded joints are marked with a red cross (default: ``"true"`` when present,
        else the first). In a ``"noisy"`` pose occluded joints are not drawn at all (they were not seen).
    styles
        Name -> keyword arguments of :func:`plot_pose` (defaults: :data:`OVERLAY_STYLES`).

    Returns
    -------
    mpl_toolkits.mplot3d.axes3d.Axes3D
    """
    if not poses:
        raise ValueError("poses is empty")
    arrs = {k: _check_points(v, f"pose {k!r}", allow_missing=True) for k, v in poses.items()}
    sizes = {v.shape[0] for v in arrs.values()}
    if len(sizes) != 1:
        raise ValueError(f"all poses must have the same number of points, got { {k: v.shape[0] for k, v in arrs.items()} }")
    n = sizes.pop()
    par = bone_parents(skeleton, n)
    occ = None if occluded is None else np.asarray(occluded, dtype=bool).reshape(-1)
    if occ is not None and occ.shape[0] != n:
        raise ValueError(f"occluded must have {n} entries, got {occ.shape[0]}")
    on = occluded_on if occluded_on is not None else ("true" if "true" in arrs else next(iter(arrs)))
    if occ is not None and on not in arrs:
        raise ValueError(f"occluded_on={on!r} is not one of the poses {list(arrs)}")
    new = ax is None
    ax = _new_3d_axes(ax)
    for i, (name, P) in enumerate(arrs.items()):
        st = dict(OVERLAY_STYLES.get(name, {"color": f"C{i}", "linestyle": "-", "marker": "o"}))
        st.update((styles or {}).get(name, {}))
        if name == "noisy" and occ is not None:
            # an unobserved joint has no noisy position: leave it (and its bones) out
            plot_pose(P, par, ax=ax, set_limits=False, label=name, up=up, hidden=occ, **st)
        else:
            plot_pose(P, par, ax=ax, set_limits=False, label=name, up=up,
                      occluded=occ if (occ is not None and name == on) else None, **st)
    allp = np.concatenate([v[:, list(_check_up(up))] for v in arrs.values()])
    set_equal_3d(ax, allp[~np.isnan(allp).any(-1)], up=up)
    if new:
        ax.view_init(elev=elev, azim=azim)
    if legend:
        from matplotlib.lines import Line2D

        handles, labels = ax.get_legend_handles_labels()
        if occ is not None and occ.any():
            handles.append(Line2D([], [], marker="x", ls="", color="red", markersize=8, mew=2))
            labels.append(f"occluded joint (not in the input), marked on '{on}'")
        ax.legend(handles, labels, fontsize=7, loc="upper left")
    if title is not None:
        ax.set_title(title)
    return ax


# ---------------------------------------------------------------------------------------------- animation
def animate(
    motions: Any,
    skeleton: Skeleton | Sequence[int] | np.ndarray,
    path: str | os.PathLike[str],
    *,
    fps: float = 30.0,
    styles: Mapping[str, Mapping[str, Any]] | None = None,
    up: str = "y",
    elev: float = 15.0,
    azim: float = -60.0,
    follow: bool = False,
    dpi: int = 72,
    figsize: tuple[float, float] = (4.0, 4.0),
    title: str | None = None,
) -> Path:
    """Write an animation of one or several motions (joint positions) to a GIF or an MP4.

    Parameters
    ----------
    motions
        ``(T, J, 3)`` world positions in metres, or name -> ``(T, J, 3)`` (same ``T`` and ``J``) drawn
        together with a legend (e.g. true and fitted).
    skeleton
        A :class:`~skeleton.Skeleton` or the parents array.
    path
        ``.gif`` (written with pillow) or ``.mp4`` (needs the ``ffmpeg`` program). The file is written to
        a temporary file beside it and renamed, so a failure never leaves half a file.
    fps
        Frames per second of the animation.
    follow
        Keep the axes centred on the root (point 0) instead of fixed limits that hold the whole motion.
    dpi, figsize
        Resolution of the frames.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    import matplotlib.pyplot as plt
    from matplotlib import animation

    path = Path(path)
    suffix = path.suffix.lower()
    writer = _animation_writer(path, fps)
    arrs = _check_motions(motions)
    T, n = next(iter(arrs.values())).shape[:2]
    par = bone_parents(skeleton, n)
    perm = list(_check_up(up))
    Q = {k: v[..., perm] for k, v in arrs.items()}
    fig = plt.figure(figsize=figsize)
    ax = fig.add_subplot(projection="3d")
    ax.view_init(elev=elev, azim=azim)
    allp = np.concatenate([v.reshape(-1, 3) for v in Q.values()])
    lines, dots = _first_frame(ax, Q, par, styles)
    set_equal_3d(ax, allp if not follow else next(iter(Q.values()))[0], up=up, margin=0.05)
    span = None
    if follow:
        first = next(iter(Q.values()))
        span = max(float(np.abs(first - first[:, :1]).max()) * 1.1, 1e-3)
    if len(Q) > 1:
        ax.legend(fontsize=7, loc="upper left")
    label = ax.set_title(title or "")

    def update(t: int) -> list[Any]:
        out: list[Any] = []
        for name, P in Q.items():
            for ln, p, j in lines[name]:
                ln.set_data_3d(P[t, [p, j], 0], P[t, [p, j], 1], P[t, [p, j], 2])
                out.append(ln)
            dots[name].set_data_3d(P[t, :, 0], P[t, :, 1], P[t, :, 2])
            out.append(dots[name])
        if follow and span is not None:
            c = next(iter(Q.values()))[t, 0]
            ax.set_xlim(c[0] - span, c[0] + span)
            ax.set_ylim(c[1] - span, c[1] + span)
            ax.set_zlim(c[2] - span, c[2] + span)
        label.set_text(f"{title + '  ' if title else ''}frame {t + 1}/{T}  ({t / fps:.2f} s)")
        return out

    anim = animation.FuncAnimation(fig, update, frames=T, interval=1000.0 / fps, blit=False)
    try:
        with atomic_write(path, suffix=suffix) as tmp:
            anim.save(tmp, writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return path


def _animation_writer(path: Path, fps: float) -> Any:
    """matplotlib's writer for ``path``'s suffix: pillow for ``.gif``, ffmpeg for ``.mp4``."""
    from matplotlib import animation

    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"animation path must end in .gif or .mp4, got {path.name!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if suffix == ".gif":
        try:
            import PIL  # noqa: F401
        except ImportError:  # pragma: no cover - pillow is a matplotlib dependency
            raise ImportError("writing a GIF needs pillow: pip install 'hgplvm[plot]'") from None
        return animation.PillowWriter(fps=fps)  # type: ignore[arg-type]  # the stub says int; a float rate works
    if not animation.FFMpegWriter.isAvailable():
        raise RuntimeError("writing an MP4 needs the ffmpeg program on PATH; write a .gif instead")
    return animation.FFMpegWriter(fps=fps)  # type: ignore[arg-type]  # the stub says int; a float rate works


def _check_motions(motions: Any) -> dict[str, np.ndarray]:
    """Name -> ``(T, J, 3)`` motions, all of one ``(T, J)`` with at least one frame (one motion: name "")."""
    if isinstance(motions, Mapping):
        arrs = {k: _check_points(v, f"motion {k!r}", ndim=3) for k, v in motions.items()}
    else:
        arrs = {"": _check_points(motions, "motion", ndim=3)}
    if not arrs:
        raise ValueError("motions is empty")
    shapes = {v.shape[:2] for v in arrs.values()}
    if len(shapes) != 1:
        raise ValueError(f"all motions must have the same (T, J), got { {k: v.shape for k, v in arrs.items()} }")
    if shapes.pop()[0] < 1:
        raise ValueError("motions have no frames")
    return arrs


def _first_frame(ax: Any, Q: Mapping[str, np.ndarray], par: np.ndarray,
                 styles: Mapping[str, Mapping[str, Any]] | None) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """Draw the first frame of every motion (plot coordinates); its bone lines and joint dots by name."""
    lines: dict[str, list[Any]] = {}
    dots: dict[str, Any] = {}
    for i, (name, P) in enumerate(Q.items()):
        st = dict(OVERLAY_STYLES.get(name, {"color": f"C{i}", "linestyle": "-"}))
        st.update((styles or {}).get(name, {}))
        col, ls, lw = st.get("color", f"C{i}"), st.get("linestyle", "-"), st.get("linewidth", 2.0)
        lines[name] = []
        for j, p in enumerate(par):
            if p < 0:
                continue
            (ln,) = ax.plot(P[0, [p, j], 0], P[0, [p, j], 1], P[0, [p, j], 2], color=col, ls=ls, lw=lw,
                            label=(name or None) if not lines[name] else None)
            lines[name].append((ln, p, j))
        (dots[name],) = ax.plot(P[0, :, 0], P[0, :, 1], P[0, :, 2], ls="", marker="o", ms=3, color=col)
    return lines, dots


# ---------------------------------------------------------------------------------------------- uncertainty
def joint_covariances(samples: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(J, 3)`` and covariance ``(J, 3, 3)`` (metres, metres squared) of pose samples ``(S, J, 3)``."""
    X = np.asarray(samples, dtype=np.float64)
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ValueError(f"samples must have shape (S, J, 3), got {X.shape}")
    if X.shape[0] < 2:
        raise ValueError(f"need at least 2 samples for a covariance, got {X.shape[0]}")
    if not np.all(np.isfinite(X)):
        raise ValueError("samples contain NaN or inf")
    mean = X.mean(0)
    d = X - mean
    cov = np.einsum("sja,sjb->jab", d, d) / (X.shape[0] - 1)
    return mean, cov


def ellipsoid_radius(level: float) -> float:
    """Mahalanobis radius of the 3-D Gaussian region holding probability ``level`` (0.95 -> 2.80)."""
    from scipy.stats import chi2

    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    return float(np.sqrt(chi2.ppf(level, df=3)))


def ellipsoid_surface(mean: Any, cov: Any, level: float = 0.95, resolution: int = 12) -> np.ndarray:
    """Points ``(U, V, 3)`` on the credible ellipsoid of one joint (world coordinates, metres).

    Every point ``x`` satisfies ``(x - mean)^T cov^-1 (x - mean) = ellipsoid_radius(level)^2``; a
    singular ``cov`` gives a flat (or degenerate) ellipsoid. ``U = resolution`` longitudes and
    ``V = max(resolution // 2, 3)`` latitudes.
    """
    m = np.asarray(mean, dtype=np.float64).reshape(3)
    C = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    w, V = np.linalg.eigh((C + C.T) / 2)
    w = np.clip(w, 0.0, None)
    u = np.linspace(0, 2 * np.pi, resolution)
    v = np.linspace(0, np.pi, max(resolution // 2, 3))
    sphere = np.stack([np.outer(np.cos(u), np.sin(v)), np.outer(np.sin(u), np.sin(v)),
                       np.outer(np.ones_like(u), np.cos(v))], axis=-1)  # (U, V, 3) unit sphere
    A = V * (ellipsoid_radius(level) * np.sqrt(w))  # columns: principal axes scaled to the radius
    return sphere @ A.T + m


def plot_ellipsoids(
    mean: Any,
    cov: Any,
    skeleton: Skeleton | Sequence[int] | np.ndarray | None = None,
    *,
    level: float = 0.95,
    ax: Axes3D | None = None,
    style: EllipsoidStyle | None = None,
    view: View | None = None,
    label: str | None = None,
    title: str | None = None,
    **keywords: Any,
) -> Any:
    """Per-joint credible ellipsoids around a mean pose.

    Joint ``j``'s ellipsoid is ``{x : (x - mean_j)^T cov_j^-1 (x - mean_j) <= r^2}`` with
    ``r = ellipsoid_radius(level)``: the region holding probability ``level`` of a Gaussian with that
    joint's mean and covariance (e.g. from :func:`joint_covariances` of posterior pose samples).

    Parameters
    ----------
    mean
        ``(J, 3)`` metres.
    cov
        ``(J, 3, 3)`` metres squared, symmetric positive semi-definite.
    skeleton
        Draw the mean pose's bones too (a Skeleton or the parents array); None draws only ellipsoids.
    level
        Probability inside each ellipsoid.
    ax
        A 3D axes; a new figure when None.
    style
        Colour, opacity, mesh resolution and magnification of the ellipsoids (:class:`EllipsoidStyle`).
    view
        The world's up axis and the camera of a new axes (:class:`View`).
    label, title
        Legend entry of the mean pose; the axes' title.
    **keywords
        :class:`EllipsoidStyle` and :class:`View` fields (``magnify=``, ``color=``, ``up=``, ...).

    Returns
    -------
    mpl_toolkits.mplot3d.axes3d.Axes3D
    """
    st, vw = _options("plot_ellipsoids", keywords, (EllipsoidStyle, style), (View, view))
    M = _check_points(mean, "mean")
    C = np.asarray(cov, dtype=np.float64)
    if C.shape != (M.shape[0], 3, 3):
        raise ValueError(f"cov must have shape ({M.shape[0]}, 3, 3), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("cov contains NaN or inf")
    if np.abs(C - C.transpose(0, 2, 1)).max() > 1e-9 * max(1.0, np.abs(C).max()):
        raise ValueError("cov must be symmetric")
    w, V = np.linalg.eigh(C)
    if (w < -1e-12 * max(1.0, np.abs(w).max())).any():
        j = int(np.flatnonzero((w < -1e-12 * max(1.0, np.abs(w).max())).any(1))[0])
        raise ValueError(f"cov of joint {j} is not positive semi-definite (eigenvalues {w[j]})")
    perm = list(_check_up(vw.up))
    new = ax is None
    ax = _new_3d_axes(ax)
    pts = [M[:, perm]]
    for j in range(M.shape[0]):
        E = ellipsoid_surface(M[j], C[j] * st.magnify**2, level, st.resolution)[..., perm]
        ax.plot_surface(E[..., 0], E[..., 1], E[..., 2], color=st.color, alpha=st.alpha, linewidth=0, shade=True)
        pts.append(E.reshape(-1, 3))
    if skeleton is not None:
        plot_pose(M, skeleton, ax=ax, color="black", linewidth=1.2, markersize=6, set_limits=False, up=vw.up,
                  label=label or "mean pose")
    set_equal_3d(ax, np.concatenate(pts), up=vw.up)
    if new:
        ax.view_init(elev=vw.elev, azim=vw.azim)
    if skeleton is not None:
        from matplotlib.patches import Patch

        handles, labels = ax.get_legend_handles_labels()
        handles.append(Patch(color=st.color, alpha=min(1.0, st.alpha * 2)))
        labels.append(f"{100 * level:g}% credible region per joint"
                      + (f" (drawn x{st.magnify:g})" if st.magnify != 1 else ""))
        ax.legend(handles, labels, fontsize=7, loc="upper left")
    if title is not None:
        ax.set_title(title)
    return ax
