"""The tablet page's speed: load time on localhost, and updates with several clients connected.

Runs the appliance on its simulated devices (a config such as laptop-sim.toml, with its HTTP
port replaced by a free one), opens `clients` headless Chromium windows on the live view one
after another, and for each measures the page load (navigation start to the load event, and to
the first status drawn), then, with all of them open, how many status updates each receives in
`watch_s` seconds and how long a GET /api/status takes meanwhile. Needs Debian's chromium and
chromium-driver and the selenium package (the test extra).
"""

from __future__ import annotations

import shutil
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any, Callable

import numpy as np

from seetree_appliance.errors import SeeTreeError
from seetree_appliance.sim.runnable_config import runnable_config_text


def _chrome():
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise SeeTreeError("the display benchmark needs selenium (pip install selenium)") from None
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        raise SeeTreeError("the display benchmark needs chromium and chromedriver (apt-get install chromium "
                           "chromium-driver)")
    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,800"):
        opts.add_argument(arg)
    opts.binary_location = browser
    return webdriver.Chrome(options=opts, service=Service(driver))


def run_display_bench(config_path: str, clients: int = 5, watch_s: float = 20.0,
                      emit: Callable[[str], None] = print) -> dict[str, Any]:
    from selenium.webdriver.support.ui import WebDriverWait

    from seetree_appliance.runtime.app import Appliance

    tmp = Path(tempfile.mkdtemp(prefix="seetree-bench-display-"))
    text = runnable_config_text(config_path, tmp)
    cfg = tmp / "seetree.toml"
    cfg.write_text(text)
    app = Appliance.from_config_file(str(cfg))
    drivers = []
    try:
        app.start()
        url = next(s for name, s in app.outputs if name == "HTTP status").url
        if app.hub.wait_newer(-1, timeout_s=60) is None:
            raise SeeTreeError("the appliance published no status within 60 s")
        loads, firsts = [], []
        for k in range(clients):
            d = _chrome()
            drivers.append(d)
            d.get(url + "/")
            WebDriverWait(d, 30).until(lambda drv: drv.execute_script(
                "return document.getElementById('map').dataset.seq !== undefined"))
            t = d.execute_script("const n = performance.getEntriesByType('navigation')[0];"
                                 "return [n.loadEventEnd, performance.now()];")
            loads.append(float(t[0]))
            firsts.append(float(t[1]))
            emit(f"client {k + 1}: page loaded in {t[0]:.0f} ms, first status drawn by {t[1]:.0f} ms")
        seq0 = [int(d.execute_script("return document.getElementById('map').dataset.seq")) for d in drivers]
        api_ms = []
        t_end = time.monotonic() + watch_s
        while time.monotonic() < t_end:
            t0 = time.perf_counter()
            with urllib.request.urlopen(url + "/api/status", timeout=5) as res:
                res.read()
            api_ms.append((time.perf_counter() - t0) * 1e3)
            time.sleep(0.5)  # a benchmark's sampling interval, not synchronisation
        seq1 = [int(d.execute_script("return document.getElementById('map').dataset.seq")) for d in drivers]
        rates = [(b - a) / watch_s for a, b in zip(seq0, seq1)]
        published = app.owner.frames
        out = {"clients": clients, "page_load_ms": [round(x) for x in loads],
               "page_load_ms_max": round(max(loads)), "first_status_ms_max": round(max(firsts)),
               "status_updates_per_s_per_client": [round(r, 1) for r in rates],
               "api_status_ms_median": round(float(np.median(api_ms)), 1),
               "api_status_ms_max": round(float(np.max(api_ms)), 1), "frames_processed": published,
               "latency_ms_p95": app.owner.latency_summary()["latency_ms_p95"]}
        return out
    finally:
        for d in drivers:
            try:
                d.quit()
            except Exception:  # noqa: BLE001 -- a browser that died: nothing more to close
                pass
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
