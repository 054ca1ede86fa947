"""``hgplvm explore``: an interactive latent-space explorer of a trained H-GPLVM in the browser.

One panel per node, laid out as the tree (roots on top): the node's latent space on two dimensions (the
two most relevant, i.e. smallest ARD lengthscales, by default; a selector for others), shaded by the GP's
predictive variance, with the training frames coloured by clip. Click (or drag the red circle) in any
panel: that node's latent moves, the nodes below follow their GP means (the tree's decoding), the 3-D
pose view (rotatable) updates with each joint's predictive spread, and the nodes above show where the
new latent is best explained (a marker and the log density map). A frame slider and a play button walk a
training clip (or a projected ``--clips`` clip, or a ``--fit``) along its latent trajectory; the current
pose exports as BVH. A model without a skeleton (a plain :class:`hgplvm.HGPLVM` file) shows its decoded
columns as bars.

Layout: :mod:`.core` (the model side: moves, decoding, poses, precomputation; no Dash),
:mod:`.figures` (Plotly figures as dicts), :mod:`.app` (the Dash layout and callbacks), :mod:`.server`
(a threaded local server), :mod:`.cli` (the command). Nothing else in the project imports this package.

Why Dash (Plotly)
-----------------
Chosen over Bokeh and Panel on three facts checked before writing it:

- **3-D**: the pose view must rotate. Plotly has a WebGL ``scatter3d`` with a rotatable camera whose
  ``uirevision`` keeps the user's view across updates; Bokeh has no 3-D glyphs (its maintainers point to
  custom extensions wrapping other JS libraries, e.g. holoviz/hvplot#225), and Panel would embed Plotly for
  this anyway, adding a layer.
- **Offline**: Dash's ``serve_locally=True`` is its default; it serves its own React bundles and
  ``plotly.min.js`` from the installed ``plotly`` package (``dash/dash.py``, ``_setup_plotlyjs``: the CDN
  URL is only the fallback when ``serve_locally`` is off). The end-to-end test checks that every script
  the page loads comes from the app itself.
- **Interaction**: ``clickData`` on a heatmap gives a click anywhere in a panel; an editable shape
  (``config.edits.shapePosition``) is a draggable marker whose new position arrives as ``relayoutData``;
  :class:`dash.Patch` sends only the changed parts of a figure back. Dash 4.5 / Plotly 7.2 were the
  releases installed when this was written (``pip install 'hgplvm[explore]'``).
"""

from __future__ import annotations

from .._lazy import lazy_exports

__all__ = ["Explorer", "Source", "Grid", "Explanation", "Pose", "load_model", "fit_source", "clip_sources",
           "build_app", "AppServer"]

# lazy, so that ``hgplvm --help`` (which imports .cli) does not load torch or Dash
__getattr__, __dir__ = lazy_exports(__name__, {
    **{name: ".core" for name in ("Explorer", "Source", "Grid", "Explanation", "Pose", "load_model",
                                  "fit_source", "clip_sources")},
    "build_app": ".app", "AppServer": ".server",
})
