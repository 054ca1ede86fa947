"""Plotly figures of the explorer as plain dicts (no validation cost), and the patches that update them.

A latent panel is a background image and four light traces (the callbacks patch them by index). The image
(:func:`panel_image`, rendered once per node and pair of dimensions) holds the shading (the posterior over
prior variance of the node's GP: white where the training frames pin it, grey where it knows nothing)
and the training latents coloured by clip: as SVG points, 2000 training frames made every redraw of a panel
take 15 times longer in Chromium (measured while choosing this; bench/bench_explore.py has the figures of
the app as it is). Traces:

0. the log density map of an ancestor (contour lines; hidden until a node below it moves);
1. the trajectory of the walked source (line);
2. where the node best explains the latents below it (diamond; ancestors only);
3. the node's current latent (a red cross; also the draggable circle ``layout.shapes[0]``).

A click anywhere in the plot area is read by the app's script (``assets/explore.js``): it turns the mouse
position into data coordinates with the panel's axes and hands them to Dash, so a click needs no trace
under the cursor.

Pose view (3-D, rotatable; ``uirevision`` keeps the camera across updates): 0 the decoded bones, 1 the
joints sized and coloured by their spread (mm), 2 the data pose of the walked frame (grey).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .core import Explorer, Grid, Pose, Source

__all__ = ["CLIP_COLOURS", "latent_figure", "panel_image", "pose_figure", "columns_figure", "fit_figure", "upsample",
           "marker_patch", "pose_data", "bones_xyz", "spread_patch", "error_patch", "trajectory"]

#: qualitative colours for clips (cycled)
CLIP_COLOURS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
                "#aec7e8", "#98df8a", "#c5b0d5", "#c49c94", "#f7b6d2", "#9edae5", "#dbdb8d", "#393b79")

T_MAP, T_TRAJ, T_BEST, T_CUR = range(4)


def _r(a: Any, nd: int = 4) -> list[Any]:
    """Rounded list (smaller JSON)."""
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


def upsample(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, nx: int, ny: int | None = None) -> np.ndarray:
    """Bilinear resampling of a grid ``z[iy, ix]`` onto ``ny`` x ``nx`` points spanning the same range."""
    ny = nx if ny is None else ny
    gx = np.linspace(xs[0], xs[-1], nx)
    gy = np.linspace(ys[0], ys[-1], ny)
    zx = np.stack([np.interp(gx, xs, row) for row in z])  # (len(ys), nx)
    return np.stack([np.interp(gy, ys, col) for col in zx.T], axis=1)  # (ny, nx)


def _rgb(hex_colour: str) -> np.ndarray:
    h = hex_colour.lstrip("#")
    return np.array([int(h[i:i + 2], 16) for i in (0, 2, 4)], dtype=np.float64) / 255.0


def panel_image(ex: Explorer, node: str, g: Grid, width: int = 330, height: int = 300, radius: float = 2.3) -> str:
    """The background of a panel as a PNG data URI: shading (white 0 .. grey 1) and the training latents
    (discs coloured by clip), spanning exactly ``g.xs`` x ``g.ys``."""
    import base64
    import io

    from matplotlib.image import imsave

    z = upsample(g.xs, g.ys, g.shade, width, height)[::-1]  # row 0 at the top (largest y)
    grey = 1.0 - 0.58 * np.clip(z, 0.0, 1.0)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    X = ex.train[node]
    x = X[:, g.dims[0]]
    y = np.zeros(X.shape[0]) if g.ys.size <= 2 else X[:, g.dims[1]]
    px = (x - g.xs[0]) / (g.xs[-1] - g.xs[0]) * (width - 1)
    py = (g.ys[-1] - y) / (g.ys[-1] - g.ys[0]) * (height - 1)
    clip = ex.sequences[ex.frame_rows[node]]
    cols = np.stack([_rgb(c) for c in CLIP_COLOURS])[clip % len(CLIP_COLOURS)]
    r = int(np.ceil(radius))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dx * dx + dy * dy > radius * radius:
                continue
            ix = np.round(px).astype(np.int64) + dx
            iy = np.round(py).astype(np.int64) + dy
            ok = (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)
            img[iy[ok], ix[ok]] = cols[ok]
    buf = io.BytesIO()
    imsave(buf, img, format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _circle(x: float, y: float, g: Grid) -> dict[str, Any]:
    rx = 0.03 * (g.xs[-1] - g.xs[0])
    ry = 0.03 * (g.ys[-1] - g.ys[0])
    return {"type": "circle", "xref": "x", "yref": "y", "x0": x - rx, "x1": x + rx, "y0": y - ry, "y1": y + ry,
            "line": {"color": "#d62728", "width": 2}, "fillcolor": "rgba(214,39,40,0.25)", "editable": True}


def _xy(ex: Explorer, node: str, g: Grid, x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, dtype=np.float64)
    return float(x[..., g.dims[0]]), (float(x[..., g.dims[1]]) if g.ys.size > 2 else 0.0)


def latent_figure(ex: Explorer, node: str, dims: tuple[int, int], state: dict[str, np.ndarray],
                  source: Source | None = None, *, height: int = 250) -> dict[str, Any]:
    """The panel of one node (see the module docstring for the traces)."""
    g = ex.grid(node, dims)
    flat = g.ys.size <= 2
    cx, cy = _xy(ex, node, g, state[node])
    traj = trajectory(ex, node, g, source)
    data = [
        {"type": "contour", "x": _r(g.xs), "y": _r(g.ys), "z": None, "showscale": False, "visible": False,
         "contours": {"coloring": "lines"}, "line": {"width": 1}, "colorscale": [[0, "#ffe0b2"], [1, "#e65100"]],
         "ncontours": 12, "hoverinfo": "skip", "name": "log density of the latents below"},
        {"type": "scatter", "mode": "lines", "x": traj[0], "y": traj[1], "line": {"color": "#ff7f0e", "width": 1.5},
         "hoverinfo": "skip", "name": "walked clip"},
        {"type": "scatter", "mode": "markers", "x": [], "y": [], "hoverinfo": "skip", "name": "best explains",
         "marker": {"symbol": "diamond-open", "size": 14, "color": "#e65100", "line": {"width": 3}}},
        {"type": "scatter", "mode": "markers", "x": [cx], "y": [cy], "hoverinfo": "skip", "name": "current",
         "marker": {"symbol": "x-thin", "size": 12, "color": "#d62728", "line": {"width": 3, "color": "#d62728"}}},
    ]
    ls = ex.model.nodes[node].lengthscale.detach().cpu().numpy()
    x0, x1, y0, y1 = float(g.xs[0]), float(g.xs[-1]), float(g.ys[0]), float(g.ys[-1])
    layout = {
        "height": height, "margin": {"l": 40, "r": 8, "t": 8, "b": 32}, "showlegend": False,
        "xaxis": {"title": {"text": f"x{g.dims[0] + 1} (l={ls[g.dims[0]]:.2g})", "standoff": 2}, "range": [x0, x1],
                  "showgrid": False, "zeroline": False},
        "yaxis": {"title": {"text": "" if flat else f"x{g.dims[1] + 1} (l={ls[g.dims[1]]:.2g})", "standoff": 2},
                  "range": [y0, y1], "showgrid": False, "zeroline": False, "showticklabels": not flat},
        "images": [{"source": panel_image(ex, node, g), "xref": "x", "yref": "y", "x": x0, "y": y1,
                    "sizex": x1 - x0, "sizey": y1 - y0, "sizing": "stretch", "layer": "below"}],
        "shapes": [_circle(cx, cy, g)], "hovermode": False, "uirevision": f"{node}-{g.dims}",
        "plot_bgcolor": "white", "dragmode": "zoom",
    }
    return {"data": data, "layout": layout}


def trajectory(ex: Explorer, node: str, g: Grid, source: Source | None) -> tuple[list[Any], list[Any]]:
    """The walked source's path on a panel (empty without one, or when the source lacks the node)."""
    if source is None:
        return [], []
    if node in source.latents:
        P = source.latents[node]
    else:  # follow the tree down from what the source has
        P = np.stack([ex.frame_state(ex.sources.index(source), t)[node] for t in range(source.num_frames)])
    y = np.zeros(P.shape[0]) if g.ys.size <= 2 else P[:, g.dims[1]]
    return _r(P[:, g.dims[0]]), _r(y)


def marker_patch(patch: Any, ex: Explorer, node: str, g: Grid, x: np.ndarray) -> None:
    """Move the current-latent cross and circle of a panel (a :class:`dash.Patch` of its figure)."""
    cx, cy = _xy(ex, node, g, x)
    patch["data"][T_CUR]["x"] = [cx]
    patch["data"][T_CUR]["y"] = [cy]
    patch["layout"]["shapes"][0] = _circle(cx, cy, g)


def bones_xyz(P: np.ndarray, bones: np.ndarray) -> tuple[list[Any], list[Any], list[Any]]:
    """Line coordinates of bones with ``None`` breaks."""
    out: list[list[Any]] = [[], [], []]
    for a, b in bones.tolist():
        for k in range(3):
            out[k] += [round(float(P[a, k]), 4), round(float(P[b, k]), 4), None]
    return out[0], out[1], out[2]


def _spread_marker(mm: np.ndarray) -> dict[str, Any]:
    return {"size": _r(3 + np.clip(mm, 0, 200) / 6.0, 2), "color": _r(mm, 1), "colorscale": "Viridis",
            "cmin": 0, "cmax": max(20.0, float(np.ceil(mm.max() / 10) * 10)) if mm.size else 20.0,
            "colorbar": {"title": {"text": "spread (mm)"}, "thickness": 12, "len": 0.6}}


def pose_data(ex: Explorer, pose: Pose, data_joints: np.ndarray | None,
              spread: np.ndarray | None = None) -> list[dict[str, Any]]:
    """The three traces of the pose view; ``spread`` (P,) metres overrides ``pose.spread`` (the last known
    spread while a new one is computed)."""
    bx, by, bz = bones_xyz(pose.joints, pose.bones)
    sp = pose.spread if spread is None or len(spread) != pose.joints.shape[0] else np.asarray(spread)
    mm = sp * 1000.0
    sk = ex.layout.skeleton
    names = list(sk.names) + [f"{sk.names[p]} end" for p in sk.end_site_parents.tolist()]
    dx: list[Any] = []
    dy: list[Any] = []
    dz: list[Any] = []
    if data_joints is not None:
        dx, dy, dz = bones_xyz(data_joints, pose.bones)
    return [
        {"type": "scatter3d", "mode": "lines", "x": bx, "y": by, "z": bz, "name": "decoded pose",
         "line": {"color": "#1f77b4", "width": 6}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "markers", "x": _r(pose.joints[:, 0]), "y": _r(pose.joints[:, 1]),
         "z": _r(pose.joints[:, 2]), "name": "joints (size, colour: spread)", "text": names,
         "customdata": _r(mm, 1), "hovertemplate": "%{text}: spread %{customdata} mm<extra></extra>",
         "marker": _spread_marker(mm)},
        {"type": "scatter3d", "mode": "lines", "x": dx, "y": dy, "z": dz, "name": "data frame",
         "line": {"color": "#9e9e9e", "width": 4}, "hoverinfo": "skip"},
    ]


def spread_patch(patch: Any, spread: np.ndarray) -> None:
    """Set the joints' sizes and colours of the pose view (a :class:`dash.Patch`) from a spread (P,) m."""
    mm = np.asarray(spread) * 1000.0
    patch["data"][1]["marker"] = _spread_marker(mm)
    patch["data"][1]["customdata"] = _r(mm, 1)


def error_patch(patch: Any, var: np.ndarray) -> None:
    """Set the error bars (2 standard deviations) of the columns view (a :class:`dash.Patch`)."""
    patch["data"][0]["error_y"]["array"] = _r(2 * np.sqrt(np.maximum(var, 0)))


def _scene(title: str, up: dict[str, float], eye: dict[str, float] | None = None) -> dict[str, Any]:
    axis = {"showbackground": False, "showgrid": True, "zeroline": False, "title": {"text": ""}}
    return {"aspectmode": "data", "camera": {"up": up, "eye": eye or {"x": 1.2, "y": 0.6, "z": 1.6}},
            "xaxis": dict(axis), "yaxis": dict(axis), "zaxis": dict(axis)}


def pose_figure(ex: Explorer, pose: Pose, data_joints: np.ndarray | None = None,
                spread: np.ndarray | None = None, height: int = 480) -> dict[str, Any]:
    """The rotatable 3-D pose view (Y up, metres, heading frame)."""
    return {"data": pose_data(ex, pose, data_joints, spread),
            "layout": {"height": height, "margin": {"l": 0, "r": 0, "t": 28, "b": 0}, "uirevision": "pose",
                       "title": {"text": "decoded pose (blue; marker size and colour: per-joint spread); "
                                 "grey: data frame", "font": {"size": 12}},
                       "legend": {"orientation": "h", "y": 0.0}, "showlegend": False,
                       "scene": _scene("pose", {"x": 0, "y": 1, "z": 0}, {"x": 0.7, "y": 0.6, "z": 2.1})}}


def columns_figure(mean: np.ndarray, var: np.ndarray | None, data: np.ndarray | None = None,
                   height: int = 380) -> dict[str, Any]:
    """A model without a skeleton: the decoded columns (bars, +-2 standard deviations) and the data row."""
    idx = list(range(mean.shape[0]))
    var = np.zeros_like(mean) if var is None else var
    return {"data": [
        {"type": "bar", "x": idx, "y": _r(mean), "name": "decoded mean", "marker": {"color": "#1f77b4"},
         "error_y": {"type": "data", "array": _r(2 * np.sqrt(np.maximum(var, 0))), "visible": True,
                     "color": "#555"}},
        {"type": "scatter", "mode": "markers", "x": idx if data is not None else [],
         "y": _r(data) if data is not None else [], "name": "data frame", "marker": {"color": "#9e9e9e", "size": 7}},
    ], "layout": {"height": height, "margin": {"l": 40, "r": 8, "t": 28, "b": 30}, "uirevision": "columns",
                  "title": {"text": "decoded columns (bars: mean +- 2 sd; grey: data frame)", "font": {"size": 12}},
                  "xaxis": {"title": {"text": "column"}}, "showlegend": False}}


def fit_figure(ex: Explorer, source: Source | None, frame: int, height: int = 380) -> dict[str, Any]:
    """A fit's frame in camera space: the fitted joints (blue bones) and the observed joints (red)."""
    data: list[dict[str, Any]] = [
        {"type": "scatter3d", "mode": "lines", "x": [], "y": [], "z": [], "name": "fitted",
         "line": {"color": "#1f77b4", "width": 5}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "markers", "x": [], "y": [], "z": [], "name": "observed",
         "marker": {"size": 4, "color": "#d62728"}},
    ]
    if source is not None and source.fit_joints is not None and ex.layout is not None:
        t = int(np.clip(frame, 0, source.num_frames - 1))
        P = source.fit_joints[t]
        bones = ex.bones[np.all(ex.bones < P.shape[0], axis=1)]
        data[0]["x"], data[0]["y"], data[0]["z"] = bones_xyz(P, bones)
        if source.observed is not None:
            O = source.observed[t]
            ok = np.isfinite(O).all(-1)
            data[1]["x"], data[1]["y"], data[1]["z"] = _r(O[ok, 0]), _r(O[ok, 1]), _r(O[ok, 2])
    up = {"x": 0.0, "y": -1.0, "z": 0.0}  # a camera's y points down
    if source is not None and source.rotation is not None and source.rotation.shape[0]:
        u = source.rotation[0][:, 1]  # the model's up axis (y) in camera space
        up = {"x": float(u[0]), "y": float(u[1]), "z": float(u[2])}
    return {"data": data, "layout": {"height": height, "margin": {"l": 0, "r": 0, "t": 28, "b": 0},
                                     "uirevision": f"fit-{source.name if source is not None else ''}",
                                     "showlegend": True, "legend": {"x": 0, "y": 1},
                                     "title": {"text": "fit, camera space: fitted (blue) and observed (red) joints",
                                               "font": {"size": 12}},
                                     "scene": _scene("fit", up)}}
