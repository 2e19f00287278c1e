"""Screenshots of the display's pages for docs/ (docs/display.md), from the appliance on simulated devices.

    .venv/bin/python tools/display_screenshots.py [--out docs/images] [--config seetree_appliance/data/configs/laptop-sim.toml]

Runs the appliance (HTTP on a free port), waits until it has converged, pairs each page with
the token, loads a small simulated dataset into the tuning page, runs a short filter test,
and saves one PNG per page (tablet size, 1280x800, and the live view at phone size).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    from selenium.webdriver.support.ui import WebDriverWait

    sys.path.insert(0, str(REPO / "tests"))
    from browser import new_chrome

    from seetree_appliance.cli import main as seetree
    from seetree_appliance.runtime.app import Appliance
    from seetree_appliance.sim.runnable_config import runnable_config_text

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs/images"))
    ap.add_argument("--config", default=str(REPO / "seetree_appliance/data/configs/laptop-sim.toml"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="seetree-shots-"))
    dataset = tmp / "dataset"
    seetree(["sim", "dataset", "--out", str(dataset), "--images", "8", "--seed", "11"])
    text = runnable_config_text(args.config, tmp)
    text += f'\n[display]\ntoken = "screenshot"\ntuning_dataset = "{dataset}"\n'
    cfg = tmp / "seetree.toml"
    cfg.write_text(text)
    app = Appliance.from_config_file(str(cfg))
    app.start()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (app.hub.latest() and app.hub.latest().converged):
            app.hub.wait_newer(app.hub.latest().seq if app.hub.latest() else -1, timeout_s=1.0)
        url = next(s for name, s in app.outputs if name == "HTTP status").url
        for name, path, size in (("display-live", "/", (1280, 800)), ("display-live-phone", "/", (412, 915)),
                                 ("display-tuning", "/tuning", (1280, 1000)),
                                 ("display-testmode", "/testmode", (1280, 900))):
            d = new_chrome(*size)
            try:
                d.get(url + path)
                d.execute_script("localStorage.setItem('seetree-token', 'screenshot')")
                d.get(url + path)
                wait = WebDriverWait(d, 60)
                if path == "/":
                    wait.until(lambda drv: drv.execute_script(
                        "return document.getElementById('camera').naturalWidth > 0 && "
                        "document.getElementById('map').dataset.state === 'converged'"))
                elif path == "/tuning":  # run the dataset, so that the histograms and the error show
                    wait.until(lambda drv: drv.execute_script("return document.readyState") == "complete")
                    time.sleep(3)  # let the page's first requests render (a screenshot, not a test)
                    d.execute_script("document.getElementById('run').click()")
                    wait.until(lambda drv: drv.execute_script(
                        "return document.getElementById('run-status').dataset.state") == "done")
                    time.sleep(2)
                else:  # a small filter test, finished
                    wait.until(lambda drv: drv.execute_script("return document.readyState") == "complete")
                    time.sleep(2)
                    d.execute_script("document.getElementById('start').click()")
                    wait.until(lambda drv: drv.execute_script(
                        "return document.getElementById('state').textContent") == "finished")
                    time.sleep(1)
                d.set_window_size(size[0], max(size[1], d.execute_script("return document.body.scrollHeight")))
                target = out / f"{name}.png"
                d.save_screenshot(str(target))
                print(f"wrote {target}")
            finally:
                d.quit()
    finally:
        app.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
