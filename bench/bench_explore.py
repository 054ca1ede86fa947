"""Latency of ``hgplvm explore``: from a click in a latent panel to the updated pose.

Three measurements on one model (the 2000-frame, 9-node dog model of bench/RESULTS.md):

1. **server, direct**: the work of one click's callback, called in-process ``--clicks`` times per node at
   random points of its panel (move, explanation upwards, decoded means, pose figure), and the second
   callback's work (the leaves' variances -> per-joint spread);
2. **server, in the app**: the callback times the app itself records (``Explorer.timings``) while a real
   browser clicks (these include Dash's argument handling, not the JSON encoding or the HTTP transfer);
3. **browser**: headless Chromium (Debian's, via selenium) clicks ``--browser-clicks`` times in the root's
   panel; in the page, from the click (the mouse-up the app's script hands to Dash) to the moment the pose
   graph's data differ
   (polled every animation frame), and to the moment the spread (marker sizes) arrives; likewise a step
   of the frame slider (key press -> the root's marker moves).

    M=runs/dog2000.safetensors   # hgplvm train DATA/train --out $M --frames 2000 --iters 105 \\
                                 #   --lengthscale-floor 0.3 --seed 0 --threads 1
    python bench/bench_explore.py --model $M [--screenshot docs/figures/explore.png [--fit FIT.npz --joints J]]

One torch thread. Timings are medians (and 90th percentiles) in milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimators.explore import AppServer, Explorer, build_app, load_model  # noqa: E402
from estimators.explore.app import view_figures  # noqa: E402

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")


def stats(v: list[float]) -> str:
    a = np.asarray(v, dtype=np.float64)
    if a.size == 0:
        return "    -"
    return f"{np.median(a):7.1f} {np.percentile(a, 90):7.1f}  (n={a.size})"


def direct(ex: Explorer, clicks: int, seed: int) -> dict[str, dict[str, list[float]]]:
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, list[float]]] = {}
    state = ex.initial_state()
    for node in ex.order:
        g = ex.grid(node)
        rec: dict[str, list[float]] = {"click": [], "spread": []}
        for _ in range(clicks):
            vals = {g.dims[0]: float(rng.uniform(g.xs[0], g.xs[-1])), g.dims[1]: float(rng.uniform(g.ys[0], g.ys[-1]))}
            t0 = time.perf_counter()
            new = ex.move(state, node, vals)
            ex.explain(new, node)
            view_figures(ex, new, ex.sources[0], 0, False)
            t1 = time.perf_counter()
            mean, var = ex.decode(new, with_var=True)
            ex.pose(mean, var)
            t2 = time.perf_counter()
            rec["click"].append(1e3 * (t1 - t0))
            rec["spread"].append(1e3 * (t2 - t1))
        out[node] = rec
    return out


JS_ARM = """
const gd = id => document.getElementById(id).querySelector('.js-plotly-plot');
window.hgplvmLastClick = null; window.__t1 = null; window.__t2 = null;
const pose = gd('pose');
const x0 = JSON.stringify(pose.data[1].x), s0 = JSON.stringify(pose.data[1].marker.size);
const watch = () => {
  const p = gd('pose');
  if (window.__t1 === null && JSON.stringify(p.data[1].x) !== x0) window.__t1 = performance.now();
  if (window.__t1 !== null && JSON.stringify(p.data[1].marker.size) !== s0) { window.__t2 = performance.now(); return; }
  if (performance.now() - (window.hgplvmLastClick || performance.now()) < 20000) requestAnimationFrame(watch);
};
requestAnimationFrame(watch);
"""

JS_ARM_FRAME = """
const gd = id => document.getElementById(id).querySelector('.js-plotly-plot');
const root = gd(arguments[0]);
window.__f0 = null; window.__f1 = null;
const m0 = JSON.stringify(root.data[3].x);
document.addEventListener('keydown', () => { if (window.__f0 === null) window.__f0 = performance.now(); }, {once: true, capture: true});
const watch = () => {
  if (JSON.stringify(gd(arguments[0]).data[3].x) !== m0) { window.__f1 = performance.now(); return; }
  requestAnimationFrame(watch);
};
requestAnimationFrame(watch);
"""


def browser(ex: Explorer, clicks: int, seed: int, screenshot: str | None) -> dict[str, list[float]]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    rng = np.random.default_rng(seed)
    app = build_app(ex)
    opts = webdriver.ChromeOptions()
    # the system browser (Debian's chromium); HGPLVM_CHROMIUM / HGPLVM_CHROMEDRIVER as in the browser test
    opts.binary_location = os.environ.get("HGPLVM_CHROMIUM") or shutil.which("chromium") or "chromium"
    for f in FLAGS + ("--window-size=1600,1400",):
        opts.add_argument(f)
    profile = tempfile.mkdtemp(prefix="hgplvm-bench-chromium-")
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    res: dict[str, list[float]] = {"load": [], "click->pose": [], "click->spread": [], "frame->marker": []}
    root_id = json.dumps({"node": ex.roots[0], "type": "latent"}, separators=(",", ":"))
    with AppServer(app) as srv:
        drv = webdriver.Chrome(service=Service(os.environ.get("HGPLVM_CHROMEDRIVER") or shutil.which("chromedriver") or "chromedriver"), options=opts)
        try:
            t = time.perf_counter()
            drv.get(srv.url)
            js_ready = ("const p = document.getElementById('pose'); const r = document.getElementById(arguments[0]);"
                        "return !!(p?.querySelector('.js-plotly-plot')?._fullLayout"
                        " && r?.querySelector('.js-plotly-plot')?._fullLayout)")
            while not drv.execute_script(js_ready, root_id):
                time.sleep(0.05)
            res["load"].append(1e3 * (time.perf_counter() - t))
            time.sleep(1.0)
            area = drv.find_element(By.CSS_SELECTOR, f"[id='{root_id}'] .nsewdrag")
            w, h = area.size["width"], area.size["height"]
            ex.timings.samples.clear()
            for _ in range(clicks):
                drv.execute_script(JS_ARM)
                u, v = rng.uniform(-0.35, 0.35, 2)
                ActionChains(drv).move_to_element_with_offset(area, int(u * w), int(v * h)).click().perform()
                t = time.time()
                while time.time() - t < 20 and not drv.execute_script("return window.__t2 !== null"):
                    time.sleep(0.02)
                t0, t1, t2 = drv.execute_script("return [window.hgplvmLastClick, window.__t1, window.__t2]")
                if t0 is not None and t1 is not None:
                    res["click->pose"].append(t1 - t0)
                if t0 is not None and t2 is not None:
                    res["click->spread"].append(t2 - t0)
                time.sleep(0.3)
            handle = drv.find_element(By.CSS_SELECTOR, "#frame [role='slider']")
            for _ in range(clicks):
                drv.execute_script(JS_ARM_FRAME, root_id)
                handle.send_keys(Keys.ARROW_RIGHT)
                t = time.time()
                while time.time() - t < 20 and not drv.execute_script("return window.__f1 !== null"):
                    time.sleep(0.02)
                f0, f1 = drv.execute_script("return [window.__f0, window.__f1]")
                if f0 is not None and f1 is not None:
                    res["frame->marker"].append(f1 - f0)
                time.sleep(0.3)
            if screenshot:
                fits = [i for i, src in enumerate(ex.sources) if src.kind == "fit"]
                if fits:  # walk the fit: its frame in the fit panel, its trajectory in the panels
                    drv.execute_script("window.dash_clientside.set_props('source', {value: arguments[0]})", fits[0])
                    time.sleep(6.0)
                    handle.send_keys(Keys.ARROW_RIGHT)
                    time.sleep(6.0)
                leaf = json.dumps({"node": "head" if "head" in ex.q else ex.leaves[0], "type": "latent"},
                                  separators=(",", ":"))
                la = drv.find_element(By.CSS_SELECTOR, f"[id='{leaf}'] .nsewdrag")
                ActionChains(drv).move_to_element_with_offset(la, int(0.2 * la.size["width"]),
                                                              int(-0.1 * la.size["height"])).pause(0.5).click().perform()
                time.sleep(4.0)
                drv.save_screenshot(screenshot)
            severe = [e for e in drv.get_log("browser") if e["level"] == "SEVERE"]
            if severe:
                print("browser console errors:", severe)
        finally:
            drv.quit()
            shutil.rmtree(profile, ignore_errors=True)
    for k, v in ex.timings.samples.items():
        res[f"server callback: {k}"] = list(v)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--clicks", type=int, default=20, help="direct clicks per node")
    ap.add_argument("--browser-clicks", type=int, default=20)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--screenshot", default=None, help="save a screenshot here after a click in the head panel")
    ap.add_argument("--fit", default=None, help="a fit (.npz of `hgplvm fit`) to add as a source (screenshot)")
    ap.add_argument("--joints", default=None, help="with --fit: the joints it was fitted to")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"load average at start: {os.getloadavg()}")
    t = time.perf_counter()
    model, layout, info = load_model(args.model)
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    ex = Explorer(model, layout, info=info)
    t_init = time.perf_counter() - t
    if args.fit:
        from estimators.explore import fit_source

        fit_source(ex, args.fit, args.joints)
    t = time.perf_counter()
    ex.precompute()
    t_grid = time.perf_counter() - t
    print(f"{model.num_frames} frames, {len(ex.order)} nodes; load {t_load:.1f} s, posteriors and training "
          f"predictions {t_init:.1f} s, grids {t_grid:.1f} s")
    d = direct(ex, args.clicks, args.seed)
    print("\nserver, direct (ms: median, 90th percentile)")
    print(f"{'node':<18}{'click -> pose':>28}{'spread':>28}")
    allc, alls = [], []
    for n, rec in d.items():
        print(f"{n:<18}{stats(rec['click']):>28}{stats(rec['spread']):>28}")
        allc += rec["click"]
        alls += rec["spread"]
    print(f"{'all nodes':<18}{stats(allc):>28}{stats(alls):>28}")
    if not args.no_browser:
        b = browser(ex, args.browser_clicks, args.seed, args.screenshot)
        print("\nbrowser (headless Chromium; ms: median, 90th percentile) and the app's own callback times")
        for k, v in b.items():
            print(f"{k:<28}{stats(v)}")
    print(f"load average at end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
