// hgplvm explore: a click anywhere in a latent panel's plot area, in data coordinates, handed to Dash.
// Plotly's own click event needs a trace point under the cursor; the panels draw their training frames
// as a background image (cheap to redraw), so the position is read here from the panel's axes.
// Served by the app from its assets folder (nothing external).
(function () {
  "use strict";
  var down = null;
  var count = 0;

  function panelOf(target) {
    if (!target || !target.closest) { return null; }
    var drag = target.closest(".nsewdrag");
    if (!drag) { return null; }
    var outer = drag.closest(".latent-graph");
    var gd = drag.closest(".js-plotly-plot");
    if (!outer || !gd || !gd._fullLayout) { return null; }
    var id;
    try { id = JSON.parse(outer.id); } catch (e) { return null; }
    return {node: id.node, drag: drag, gd: gd};
  }

  document.addEventListener("mousedown", function (ev) {
    down = null;
    if (ev.button !== 0) { return; }
    var p = panelOf(ev.target);
    if (p) { down = {p: p, x: ev.clientX, y: ev.clientY}; }
  }, true);

  document.addEventListener("mouseup", function (ev) {
    var d = down;
    down = null;
    if (!d || Math.abs(ev.clientX - d.x) > 4 || Math.abs(ev.clientY - d.y) > 4) { return; }
    var rect = d.p.drag.getBoundingClientRect();
    var fl = d.p.gd._fullLayout;
    var x = fl.xaxis.p2d(d.x - rect.left);
    var y = fl.yaxis.p2d(d.y - rect.top);
    if (!isFinite(x) || !isFinite(y) || !window.dash_clientside || !window.dash_clientside.set_props) { return; }
    count += 1;
    window.hgplvmLastClick = performance.now();
    window.dash_clientside.set_props("click", {data: {node: d.p.node, x: x, y: y, n: count}});
  }, true);
})();
