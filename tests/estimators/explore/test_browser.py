"""End to end in a real headless Chromium (Debian's ``chromium`` + ``chromium-driver``, driven by selenium;
no browser download): the page loads from the app alone, a click in the root's panel changes the pose, the
frame slider moves the marker, and the browser console stays free of errors.

A drag of the root's circle moves its latent as well. Skips (fails in CI) without the browser; .ci/run
installs it."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time

import pytest

pytest.importorskip("dash")
pytest.importorskip("selenium")

# the system browser on PATH (Debian's chromium + chromium-driver); the variables override, as in bench_explore
CHROMIUM = os.environ.get("HGPLVM_CHROMIUM") or shutil.which("chromium") or "chromium"
DRIVER = os.environ.get("HGPLVM_CHROMEDRIVER") or shutil.which("chromedriver") or "chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1500,1000")


def _need_browser() -> None:
    if not (shutil.which(CHROMIUM) and shutil.which(DRIVER)):
        msg = f"no Chromium at {CHROMIUM} / chromedriver at {DRIVER} (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def browser():
    _need_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    profile = tempfile.mkdtemp(prefix="hgplvm-chromium-")
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    drv.set_page_load_timeout(60)
    yield drv
    drv.quit()
    shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture(scope="module")
def served(explorer):
    from estimators.explore import AppServer, build_app

    app = build_app(explorer)
    with AppServer(app, "127.0.0.1", 0) as srv:
        yield srv


def _gd(id_: str) -> str:
    """JS expression of the plotly graph div inside the dcc.Graph of id ``id_`` (a JSON id for pattern ids)."""
    return f"document.getElementById({json.dumps(id_)}).querySelector('.js-plotly-plot')"


ROOT = json.dumps({"node": "root", "type": "latent"}, separators=(",", ":"))


def _wait(drv, js: str, timeout: float = 30.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = drv.execute_script(js)
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for: {js}")


def test_page_click_slider_console(browser, served, explorer):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    drv = browser
    drv.get(served.url)
    n_graphs = len(explorer.order) + 2  # panels, pose, fit
    _wait(drv, f"return document.querySelectorAll('.js-plotly-plot').length >= {n_graphs}"
               f" && {_gd('pose')} && {_gd('pose')}._fullLayout && {_gd(ROOT)}._fullLayout"
               f" && {_gd(ROOT)}.layout.shapes", timeout=60.0)
    # every script and stylesheet came from the app itself (nothing from a CDN)
    urls = drv.execute_script("return Array.from(document.querySelectorAll('script[src],link[href]'))"
                              ".map(e => e.src || e.href)")
    assert urls and all(u.startswith(served.url) for u in urls), urls
    assert any("plotly.min.js" in u for u in urls)

    pose_js = f"return JSON.stringify({_gd('pose')}.data[1].x)"
    before = drv.execute_script(pose_js)
    # a click in the root's latent panel (its plot area) moves the root latent: the pose changes
    area = drv.find_element(By.CSS_SELECTOR, f"[id='{ROOT}'] .nsewdrag")
    w, h = area.size["width"], area.size["height"]
    changed = f"return JSON.stringify({_gd('pose')}.data[1].x) !== {json.dumps(before)}"
    # the page can be drawn before Dash has wired its callbacks (a click then goes nowhere, seen once in a
    # fresh CI run under load): click again, at the same place, up to three times
    for attempt in range(3):
        ActionChains(drv).move_to_element_with_offset(area, int(0.3 * w), int(-0.3 * h)).click().perform()
        try:
            _wait(drv, changed, timeout=20.0)
            break
        except AssertionError:
            if attempt == 2:
                raise
    # the root's marker went where the click was (the panel's own axes turn pixels into latents)
    x_click = drv.execute_script(f"return {_gd(ROOT)}._fullLayout.xaxis.p2d(arguments[0])", w / 2 + int(0.3 * w))
    x_marker = drv.execute_script(f"return {_gd(ROOT)}.data[3].x[0]")
    span = explorer.grid("root").xs[-1] - explorer.grid("root").xs[0]
    assert x_marker == pytest.approx(x_click, abs=0.02 * span)
    readout = drv.find_element(By.ID, "readout").text
    assert "click root" in readout and "server" in readout, readout

    # dragging the red circle moves the latent too (plotly's editable shape -> relayoutData)
    circle = drv.find_element(By.CSS_SELECTOR, f"[id='{ROOT}'] .shapelayer path")
    x_before = drv.execute_script(f"return {_gd(ROOT)}.data[3].x[0]")
    ActionChains(drv).click_and_hold(circle).move_by_offset(-int(0.25 * w), 0).pause(0.2).release().perform()
    _wait(drv, "return document.getElementById('readout').textContent.includes('drag root')")
    _wait(drv, f"return {_gd(ROOT)}.data[3].x[0] < {x_before} - 0.05 * {span}")

    # the frame slider moves the marker (the root's current latent: the red cross and circle)
    marker_js = f"return JSON.stringify([{_gd(ROOT)}.data[3].x, {_gd(ROOT)}.layout.shapes[0].x0])"
    m0 = drv.execute_script(marker_js)
    handle = drv.find_element(By.CSS_SELECTOR, "#frame [role='slider']")
    handle.send_keys(Keys.ARROW_RIGHT)
    handle.send_keys(Keys.ARROW_RIGHT)
    _wait(drv, f"return JSON.stringify([{_gd(ROOT)}.data[3].x, {_gd(ROOT)}.layout.shapes[0].x0]) !== "
               f"{json.dumps(m0)}")
    _wait(drv, "return document.getElementById('readout').textContent.includes('frame 2')")
    # the marker sits at the training latent of that frame of clip 0
    src = explorer.sources[0]
    x = drv.execute_script(f"return {_gd(ROOT)}.data[3].x[0]")
    d0 = explorer.default_dims["root"][0]
    assert x == pytest.approx(float(src.latents["root"][2, d0]), abs=1e-3)

    severe = [e for e in drv.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe
