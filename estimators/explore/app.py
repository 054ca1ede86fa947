"""The Dash app: layout (one panel per node, laid out as the tree) and the callbacks over an :class:`Explorer`.

Every event of the page is one HTTP request to one callback; the callback that reacts to clicks, drags,
the frame slider and the source selector (``on_event``, registered by :func:`build_app`) returns :class:`dash.Patch`
objects for the latent panels (only the moved markers, the trajectories or an ancestor's likelihood map
travel back), the whole (small) pose figure from the decoded means, the state and a readout that shows the
server-side time of the callback. The new state then triggers ``on_spread``, which computes the leaves'
predictive variances (``O(n^2)`` each, the expensive part) and patches the joints' spread (or the error
bars of a model without a skeleton) into the pose view: the pose moves first, its spread follows.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .core import Explorer, Source
from .figures import (
    T_BEST,
    T_MAP,
    T_TRAJ,
    _r,
    columns_figure,
    error_patch,
    fit_figure,
    latent_figure,
    marker_patch,
    pose_figure,
    spread_patch,
    trajectory,
)

__all__ = ["build_app", "ASSETS"]

#: the app's own stylesheet, served by Dash from this folder (no external files)
ASSETS = Path(__file__).resolve().parent / "assets"


def _state_to_json(state: dict[str, np.ndarray], source: int | None, frame: int) -> dict[str, Any]:
    return {"latents": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in state.items()},
            "source": source, "frame": int(frame)}


def _state_from_json(ex: Explorer, data: dict[str, Any] | None) -> dict[str, np.ndarray]:
    if not data or "latents" not in data:
        return ex.initial_state()
    return {k: np.asarray(v, dtype=np.float64) for k, v in data["latents"].items()}


def _shown_dims(ex: Explorer, node: str, d0: Any, d1: Any) -> tuple[int, int]:
    """The selectors' pair, or the default one while they are unset or equal."""
    if d0 is None or d1 is None or (d0 == d1 and ex.q[node] > 1):
        return ex.default_dims[node]
    return ex.check_dims(node, (d0, d1))


def _tree_rows(ex: Explorer) -> list[list[str]]:
    depth = max(ex.depth.values())
    return [[n for n in ex.order if ex.depth[n] == d] for d in range(depth + 1)]


def _source_features(ex: Explorer, src: Source | None, frame: int) -> np.ndarray | None:
    if src is None or src.features is None:
        return None
    return src.features[int(np.clip(frame, 0, src.num_frames - 1))]


def view_figures(ex: Explorer, state: dict[str, np.ndarray], src: Source | None, frame: int, on_clip: bool,
                 spread: Any = None, *, with_var: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(pose or columns figure, fit figure)`` of a state; the data frame of ``src`` when ``on_clip``.

    Without ``with_var`` only the means are decoded (the fast path of a click): the joints keep the last
    known ``spread`` until the spread callback patches in the new one."""
    mean, var = ex.decode(state, with_var=with_var)
    data = _source_features(ex, src, frame) if on_clip else None
    if ex.layout is None:
        main = columns_figure(mean, var, data)
    else:
        pose = ex.pose(mean, var)
        main = pose_figure(ex, pose, None if data is None else ex.joints(data),
                           None if with_var or spread is None else np.asarray(spread, dtype=np.float64))
    fit = fit_figure(ex, src if on_clip else None, frame)
    return main, fit


def build_app(ex: Explorer, *, title: str = "hgplvm explore", play_interval_ms: int = 250) -> Any:
    """The Dash app of an explorer (every asset served by the app itself: Dash's ``serve_locally``)."""
    import dash

    ex.precompute()
    app = dash.Dash(__name__, title=title, assets_folder=str(ASSETS), serve_locally=True, update_title=None,
                    compress=False)
    has_fit = any(s.kind == "fit" for s in ex.sources)
    app.layout = _layout(ex, has_fit, play_interval_ms)
    _register_event(app, ex, has_fit)
    _register_spread(app, ex)
    _register_controls(app, ex)
    return app


def _layout(ex: Explorer, has_fit: bool, play_interval_ms: int) -> Any:
    """The page: the tree of latent panels beside the side column, at the initial state."""
    from dash import html

    state0 = ex.initial_state()
    src0 = 0 if ex.sources else None
    source0 = ex.sources[src0] if src0 is not None else None
    # dcc.Graph's config (dash types it as a TypedDict of its own)
    graph_config: Any = {"edits": {"shapePosition": True}, "displaylogo": False, "scrollZoom": False,
                         "displayModeBar": False}
    rows = [html.Div(className="tree-row", children=[_panel(ex, n, state0, source0, graph_config) for n in row])
            for row in _tree_rows(ex)]
    side = _side(ex, state0, src0, source0, has_fit, play_interval_ms)
    return html.Div(className="explore", children=[html.Div(className="tree", children=rows), side])


def _panel(ex: Explorer, n: str, state0: dict[str, np.ndarray], source0: Source | None, graph_config: Any) -> Any:
    """One node's panel: its two dimension selectors over its latent figure."""
    from dash import dcc, html

    q = ex.q[n]
    d0, d1 = ex.default_dims[n]
    opts = [{"label": f"x{i + 1}", "value": i} for i in range(q)]
    dims = html.Div(className="dims", children=[
        html.Span(f"{n} (q={q})", className="node-name"),
        dcc.Dropdown(id={"type": "dimx", "node": n}, options=opts, value=d0, clearable=False,
                     disabled=q <= 2, className="dim"),
        dcc.Dropdown(id={"type": "dimy", "node": n}, options=opts, value=d1, clearable=False,
                     disabled=q <= 2, className="dim"),
    ])
    fig = latent_figure(ex, n, (d0, d1), state0, source0)
    return html.Div(className="panel", id=f"panel-{n}", children=[
        dims, dcc.Graph(id={"type": "latent", "node": n}, figure=fig, config=graph_config,
                        className="latent-graph")])


def _side(ex: Explorer, state0: dict[str, np.ndarray], src0: int | None, source0: Source | None, has_fit: bool,
          play_interval_ms: int) -> Any:
    """The side column: the controls, the pose (or columns) and fit figures, the help and the stores."""
    from dash import dcc, html

    main0, fit0 = view_figures(ex, state0, source0, 0, True, with_var=True)
    options = [{"label": s.name, "value": i} for i, s in enumerate(ex.sources)]
    nframes0 = source0.num_frames if source0 is not None else 1
    return html.Div(className="side", children=[
        html.Div(className="controls", children=[
            dcc.Dropdown(id="source", options=options, value=src0, clearable=False, className="source"),
            html.Div(className="frame-row", children=[
                html.Button("play", id="play", n_clicks=0, className="button"),
                html.Div(className="slider", children=[
                    dcc.Slider(id="frame", min=0, max=max(nframes0 - 1, 1), step=1, value=0, marks=None,
                               updatemode="drag", tooltip={"placement": "bottom", "always_visible": False})]),
            ]),
            dcc.Interval(id="timer", interval=play_interval_ms, disabled=True),
            html.Div(className="frame-row", children=[
                html.Button("export pose (BVH)" if ex.layout is not None else "export columns (CSV)",
                            id="export", n_clicks=0, className="button"),
                html.Span(id="readout", className="readout", children="click or drag in any panel"),
                html.Span(id="spread-readout", className="readout", children=""),
            ]),
            dcc.Download(id="download"),
        ]),
        dcc.Graph(id="pose", figure=main0, config={"displaylogo": False, "displayModeBar": False}),
        html.Div(id="fit-box", style={} if has_fit else {"display": "none"},
                 children=[dcc.Graph(id="fit", figure=fit0, config={"displaylogo": False, "displayModeBar": False})]),
        html.Div(className="help", children=[
            "Panels: one per node of the tree (root on top). Shading: the node's GP posterior variance over its "
            "prior variance (white: pinned by training frames). Dots: training frames by clip. Red: the "
            "node's latent (click to move it, or drag the circle); the nodes below follow their GP means. "
            "Orange diamond and contours: where a node above best explains the latents below it."]),
        dcc.Store(id="state", data=_state_to_json(state0, src0, 0)),
        dcc.Store(id="spread", data=None),
        dcc.Store(id="click", data=None),
    ])


def _register_event(app: Any, ex: Explorer, has_fit: bool) -> None:
    """``on_event``: a click, a drag, the frame slider or the source selector, as patches of the panels."""
    from dash import ALL, Input, Output, Patch, State, ctx, no_update

    @app.callback(
        Output({"type": "latent", "node": ALL}, "figure", allow_duplicate=True),
        Output("pose", "figure"),
        Output("fit", "figure"),
        Output("state", "data"),
        Output("readout", "children"),
        Input("click", "data"),
        Input({"type": "latent", "node": ALL}, "relayoutData"),
        Input("frame", "value"),
        Input("source", "value"),
        State("state", "data"),
        State({"type": "dimx", "node": ALL}, "value"),
        State({"type": "dimy", "node": ALL}, "value"),
        State("spread", "data"),
        prevent_initial_call=True,
    )
    def on_event(click, relayouts, frame, source, data, dimx, dimy, spread):
        t0 = time.perf_counter()
        trig = ctx.triggered_id
        out_nodes = [o["id"]["node"] for o in ctx.outputs_list[0]]
        dx = {s["id"]["node"]: s["value"] for s in ctx.states_list[1]}
        dy = {s["id"]["node"]: s["value"] for s in ctx.states_list[2]}
        dims = {n: _shown_dims(ex, n, dx.get(n), dy.get(n)) for n in ex.order}
        state = _state_from_json(ex, data)
        src_i = data.get("source") if data else None
        patches = {n: Patch() for n in out_nodes}
        if trig == "click" or (isinstance(trig, dict) and trig.get("type") == "latent"):
            state, kind = _on_move(ex, patches, trig, click, relayouts, out_nodes, state, dims)
            on_clip = False
            fr = int(data.get("frame", 0)) if data else 0
        else:
            state, src_i, fr, kind = _on_frame(ex, patches, trig, frame, source, dims)
            on_clip = True
        src = ex.sources[src_i] if src_i is not None and ex.sources else None
        main, fit = view_figures(ex, state, src, fr, on_clip, spread)
        ms = 1000.0 * (time.perf_counter() - t0)
        ex.timings.add(kind.split(" ")[0], ms)
        where = f"{src.name}, frame {fr}" if on_clip and src is not None else kind
        readout = f"{where} | server {ms:.1f} ms"
        # a click leaves the fit panel on the walked fit frame (it shows the fit, not the moved latent)
        return ([patches[n] for n in out_nodes], main, fit if has_fit and on_clip else no_update,
                _state_to_json(state, src_i, fr), readout)


def _on_move(ex: Explorer, patches: dict[str, Any], trig: Any, click: Any, relayouts: list[Any],
             out_nodes: list[str], state: dict[str, np.ndarray],
             dims: dict[str, tuple[int, int]]) -> tuple[dict[str, np.ndarray], str]:
    """A click or a drag in a panel: the moved state (and the event's name); patches the moved markers and
    the nodes above's best explanations."""
    from dash.exceptions import PreventUpdate

    if trig == "click":
        if not click or click.get("node") not in ex.q:
            raise PreventUpdate
        node = click["node"]
        xy = (float(click["x"]), float(click["y"]))
        kind = f"click {node}"
    else:
        node = trig["node"]
        rd = relayouts[out_nodes.index(node)] or {}
        keys = [f"shapes[0].{k}" for k in ("x0", "x1", "y0", "y1")]
        if not all(k in rd for k in keys):
            raise PreventUpdate
        x0, x1, y0, y1 = (float(rd[k]) for k in keys)
        xy = (0.5 * (x0 + x1), 0.5 * (y0 + y1))
        kind = f"drag {node}"
    if not all(np.isfinite(xy)):
        raise PreventUpdate
    g = ex.grid(node, dims[node])
    values = {g.dims[0]: xy[0]}
    if g.ys.size > 2:
        values[g.dims[1]] = xy[1]
    new = ex.move(state, node, values)
    expl = ex.explain(new, node, dims)
    for n in [node] + ex.below(node):
        marker_patch(patches[n], ex, n, ex.grid(n, dims[n]), new[n])
    for n in ex.order:
        if n in expl:
            e = expl[n]
            gn = ex.grid(n, dims[n])
            patches[n]["data"][T_BEST]["x"] = [float(e.latent[gn.dims[0]])]
            patches[n]["data"][T_BEST]["y"] = [float(e.latent[gn.dims[1]]) if gn.ys.size > 2 else 0.0]
            if e.grid_map is not None:
                patches[n]["data"][T_MAP]["z"] = _r(e.grid_map, 2)
                patches[n]["data"][T_MAP]["visible"] = True
        else:
            patches[n]["data"][T_BEST]["x"] = []
            patches[n]["data"][T_BEST]["y"] = []
            patches[n]["data"][T_MAP]["visible"] = False
    return new, kind


def _on_frame(ex: Explorer, patches: dict[str, Any], trig: Any, frame: Any, source: Any,
              dims: dict[str, tuple[int, int]]) -> tuple[dict[str, np.ndarray], int, int, str]:
    """The frame slider or the source selector: the frame's state, source and frame (and the event's name);
    patches every marker (and, for a new source, the trajectories) and clears the explanations."""
    from dash.exceptions import PreventUpdate

    if source is None or not ex.sources:
        raise PreventUpdate
    src_i = int(source)
    src = ex.sources[src_i]
    fr = int(np.clip(int(frame or 0), 0, src.num_frames - 1))
    state = ex.frame_state(src_i, fr)
    for n in ex.order:
        g = ex.grid(n, dims[n])
        marker_patch(patches[n], ex, n, g, state[n])
        patches[n]["data"][T_BEST]["x"] = []
        patches[n]["data"][T_BEST]["y"] = []
        patches[n]["data"][T_MAP]["visible"] = False
        if trig == "source":
            tx, ty = trajectory(ex, n, g, src)
            patches[n]["data"][T_TRAJ]["x"] = tx
            patches[n]["data"][T_TRAJ]["y"] = ty
    return state, src_i, fr, "frame" if trig == "frame" else "source"


def _register_spread(app: Any, ex: Explorer) -> None:
    """``on_spread``: the second half of an update, run on every new state."""
    from dash import Input, Output, Patch

    @app.callback(Output("pose", "figure", allow_duplicate=True), Output("spread", "data"),
                  Output("spread-readout", "children"), Input("state", "data"), prevent_initial_call=True)
    def on_spread(data):
        """The second half of an update: the leaves' O(n^2) variances, as joint spreads or error bars."""
        t0 = time.perf_counter()
        state = _state_from_json(ex, data)
        mean, var = ex.decode(state, with_var=True)
        patch = Patch()
        if ex.layout is None:
            error_patch(patch, var)
            out = None
        else:
            sp = ex.pose(mean, var).spread
            spread_patch(patch, sp)
            out = np.round(sp, 6).tolist()
        ms = 1000.0 * (time.perf_counter() - t0)
        ex.timings.add("spread", ms)
        return patch, out, f"| spread {ms:.1f} ms"


def _register_controls(app: Any, ex: Explorer) -> None:
    """The small callbacks: a panel's dimensions, the source's frame range, play/pause, the timer, export."""
    from dash import MATCH, Input, Output, State, ctx, dcc
    from dash.exceptions import PreventUpdate

    @app.callback(
        Output({"type": "latent", "node": MATCH}, "figure", allow_duplicate=True),
        Input({"type": "dimx", "node": MATCH}, "value"),
        Input({"type": "dimy", "node": MATCH}, "value"),
        State("state", "data"),
        prevent_initial_call=True,
    )
    def on_dims(d0, d1, data):
        node = ctx.triggered_id["node"]
        if d0 is None or d1 is None or (d0 == d1 and ex.q[node] > 1):
            raise PreventUpdate
        state = _state_from_json(ex, data)
        src_i = data.get("source") if data else None
        src = ex.sources[src_i] if src_i is not None and ex.sources else None
        return latent_figure(ex, node, ex.check_dims(node, (d0, d1)), state, src)

    @app.callback(Output("frame", "max"), Output("frame", "value"), Input("source", "value"),
                  prevent_initial_call=True)
    def on_source(source):
        if source is None:
            raise PreventUpdate
        return max(ex.sources[int(source)].num_frames - 1, 1), 0

    @app.callback(Output("timer", "disabled"), Output("play", "children"), Input("play", "n_clicks"),
                  State("timer", "disabled"), prevent_initial_call=True)
    def on_play(_, disabled):
        return (not disabled), ("pause" if disabled else "play")

    @app.callback(Output("frame", "value", allow_duplicate=True), Input("timer", "n_intervals"),
                  State("frame", "value"), State("frame", "max"), prevent_initial_call=True)
    def on_tick(_, frame, fmax):
        f = int(frame or 0) + 1
        return 0 if f > int(fmax or 0) else f

    @app.callback(Output("download", "data"), Input("export", "n_clicks"), State("state", "data"),
                  prevent_initial_call=True)
    def on_export(_, data):
        state = _state_from_json(ex, data)
        if ex.layout is not None:
            return dcc.send_string(ex.bvh_text(state), "hgplvm_pose.bvh")
        mean, var = ex.decode(state)
        lines = ["column,mean,variance"] + [f"{i},{m:.9g},{v:.9g}" for i, (m, v) in enumerate(zip(mean, var, strict=True))]
        return dcc.send_string("\n".join(lines) + "\n", "hgplvm_columns.csv")
