"""The live view and its controls (issue #6), on the whole appliance with simulated devices,
driven over HTTP and in real headless Chromium."""

from __future__ import annotations

import json
import math
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from browser import chrome  # noqa: F401  (the fixture)

from seetree_appliance.runtime.app import Appliance
from seetree_appliance.sim.runnable_config import CONFIGS, runnable_config_text

REPO = Path(__file__).resolve().parents[1]
TOKEN = "test-token-6"


def _config(tmp: Path) -> Path:
    path = tmp / "seetree.toml"
    path.write_text(runnable_config_text(CONFIGS / "laptop-sim.toml", tmp, extra=f'[display]\ntoken = "{TOKEN}"\n'))
    return path


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("display")
    app = Appliance.from_config_file(str(_config(tmp)))
    app.start()
    http = next(s for name, s in app.outputs if name == "HTTP status")
    first = app.hub.wait_newer(-1, timeout_s=60)
    assert first is not None
    try:
        yield app, http.url
    finally:
        app.stop()


def request(url: str, body: dict | None = None, token: str | None = None, raw: bytes | None = None):
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    req = urllib.request.Request(url, data=data, method="POST" if data is not None else "GET")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token is not None:
        req.add_header("X-SeeTree-Token", token)
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, res.read(), dict(res.headers)
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), dict(exc.headers)


def wait_for(predicate, timeout_s: float, what: str):
    """Poll `predicate` on the hub's publish (no fixed sleeps) until it is truthy."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        threading.Event().wait(0.1)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def test_pages_assets_and_the_read_only_api(appliance):
    app, url = appliance
    status, body, headers = request(url + "/")
    assert status == 200 and b"<canvas id=\"map\"" in body and headers["Content-Type"].startswith("text/html")
    for asset in ("live.js", "common.js", "style.css"):
        status, body, _ = request(url + "/static/" + asset)
        assert status == 200 and len(body) > 500
    assert b"http://" not in request(url + "/")[1] and b"https://" not in request(url + "/static/live.js")[1]
    assert request(url + "/static/../config.py")[0] in (400, 404)
    status, body, _ = request(url + "/api/map")
    m = json.loads(body)
    assert status == 200 and len(m["trees"]) + len(m["posts"]) == len(app.map) and m["rows"]
    status, body, headers = wait_for(lambda: (r := request(url + "/api/camera.jpg"))[0] == 200 and r, 30,
                                     "a camera picture")
    assert body[:3] == b"\xff\xd8\xff" and int(headers["X-Frame-Number"]) > 0
    params = json.loads(request(url + "/api/params")[1])
    assert {p["name"] for p in params["params"]} >= {"trunk.range_sd_m", "trunk.width_sd_m"}


def test_controls_need_the_token_and_reject_bad_input(appliance):
    app, url = appliance
    status, body, headers = request(url + "/api/control/reset", {})
    assert status == 401 and "pairing token" in json.loads(body)["error"] and "WWW-Authenticate" in headers
    assert request(url + "/api/control/reset", {}, token="wrong")[0] == 403
    assert request(url + "/api/auth/check", {}, token=TOKEN)[0] == 200
    bad = [({"centre_x_m": 0.0}, "'centre_y_m' is missing"),
           ({"centre_x_m": 0.0, "centre_y_m": 0.0, "width_m": 900.0, "height_m": 5.0}, "'width_m' must be between"),
           ({"centre_x_m": 5000.0, "centre_y_m": 0.0, "width_m": 5.0, "height_m": 5.0}, "outside the map")]
    for body, message in bad:
        status, out, _ = request(url + "/api/control/start_area", body, token=TOKEN)
        assert status == 400 and message in json.loads(out)["error"], out
    status, out, _ = request(url + "/api/control/params", {"trunk.range_sd_m": 7.0}, token=TOKEN)
    assert status == 400 and "between 0.02 and 1" in json.loads(out)["error"]
    status, out, _ = request(url + "/api/control/odometry", {"source": "warp"}, token=TOKEN)
    assert status == 400 and "must be one of" in json.loads(out)["error"]
    status, out, _ = request(url + "/api/control/start_area", token=TOKEN, raw=b"{not json")
    assert status == 400 and "not JSON" in json.loads(out)["error"]
    # a good parameter change reaches the running filter
    assert request(url + "/api/control/params", {"trunk.range_sd_m": 0.2}, token=TOKEN)[0] == 200
    wait_for(lambda: app.owner.pf is not None and app.owner.pf.params.trunk.range_sd_m == 0.2, 10,
             "the parameter in the filter")
    assert request(url + "/api/control/params", {"trunk.range_sd_m": 0.15}, token=TOKEN)[0] == 200


def test_the_live_view_updates_as_the_vehicle_moves(appliance, chrome):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    app, url = appliance
    chrome.get(url + "/")
    wait = WebDriverWait(chrome, 30)
    canvas = chrome.find_element(By.ID, "map")
    wait.until(lambda d: canvas.get_attribute("data-state") == "converged")

    def page_xy():
        return float(canvas.get_attribute("data-estimate-x")), float(canvas.get_attribute("data-estimate-y"))

    import time

    start_truth = app.truth_xy_at(time.monotonic())
    start_page = page_xy()
    seq0 = int(canvas.get_attribute("data-seq"))
    # The simulated vehicle drives on (~0.4 m/s): after 1.2 m of it, the page shows the appliance's
    # newest estimate (within the few centimetres one SSE hop lags), which has moved with it.
    wait_for(lambda: math.dist(app.truth_xy_at(time.monotonic()), start_truth) > 1.2, 20, "the vehicle to drive on")

    def page_at_the_newest_estimate():
        s = app.hub.latest()
        return s.x_m is not None and math.dist(page_xy(), (s.x_m, s.y_m)) < 0.15

    wait.until(lambda d: page_at_the_newest_estimate())
    assert math.dist(page_xy(), start_page) > 0.7 and int(canvas.get_attribute("data-seq")) > seq0 + 5
    assert chrome.find_element(By.ID, "where").text.strip()
    assert chrome.find_element(By.ID, "sensors").text.count("Hz") >= 4
    wait.until(lambda d: d.execute_script("return document.getElementById('camera').naturalWidth") > 0)


def test_dragging_a_start_area_resets_the_filter_there(appliance, chrome):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    app, url = appliance
    chrome.get(url + "/")
    wait = WebDriverWait(chrome, 30)
    wait.until(lambda d: d.find_element(By.ID, "map").get_attribute("data-ready") == "1")
    # Pair through the page.
    chrome.find_element(By.ID, "token").send_keys(TOKEN)
    chrome.find_element(By.ID, "pair").click()
    wait.until(lambda d: "paired" in d.find_element(By.ID, "control-message").text)
    # A 6 m x 4 m rectangle about a point of the map between rows, away from the vehicle.
    x0, y0, x1, y1 = app.map.bounds_m()
    est = app.hub.latest()
    cx = x0 + 0.25 * (x1 - x0) if est.x_m > (x0 + x1) / 2 else x0 + 0.75 * (x1 - x0)
    cy = (y0 + y1) / 2
    canvas = chrome.find_element(By.ID, "map")
    chrome.execute_script("arguments[0].scrollIntoView({block: 'start'})", canvas)  # pairing scrolled down
    # map metres -> offsets from the canvas centre in CSS pixels (what selenium moves by)
    a, b = chrome.execute_script(
        """const c = document.getElementById('map'), r = c.getBoundingClientRect(), k = r.width / c.width;
           const f = (x, y) => { const p = window.seetreeLive.toPx(x, y);
                                 return [(p[0] - c.width / 2) * k, (p[1] - c.height / 2) * k]; };
           return [f(arguments[0] - 3, arguments[1] + 2), f(arguments[0] + 3, arguments[1] - 2)];""", cx, cy)
    (ActionChains(chrome).move_to_element_with_offset(canvas, int(a[0]), int(a[1])).click_and_hold()
     .move_by_offset(int(b[0] - a[0]), int(b[1] - a[1])).release().perform())
    wait.until(lambda d: "start area: done" in d.find_element(By.ID, "control-message").text)

    def inside():
        s = app.hub.latest()
        if not s.particles_xyh:
            return False
        xs = [p[0] for p in s.particles_xyh]
        ys = [p[1] for p in s.particles_xyh]
        # the rectangle, plus the driving since and a pixel's rounding
        return (min(xs) >= cx - 4.0 and max(xs) <= cx + 4.0 and min(ys) >= cy - 3.0 and max(ys) <= cy + 3.0
                and s.n_particles > 100)

    wait_for(inside, 15, "the particles in the dragged rectangle")
    assert app.owner.started_from == "a start area from the display"
