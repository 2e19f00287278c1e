"""Headless Chromium for the display tests (Debian's chromium + chromium-driver, driven by selenium).

    from browser import chrome  # noqa: F401  (the fixture)

    def test_page(chrome, ...):
        chrome.get(url); chrome.find_element(By.ID, "state") ...

.ci/run installs chromium and chromium-driver; where they are missing the browser tests skip.
"""

from __future__ import annotations

import shutil

import pytest


def chromium_paths() -> tuple[str, str] | None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


def new_chrome(width: int = 1280, height: int = 800):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    paths = chromium_paths()
    if paths is None:
        pytest.skip("chromium and chromedriver are not installed (apt-get install chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--disable-extensions", "--no-first-run"):
        opts.add_argument(arg)
    opts.binary_location = paths[0]
    return webdriver.Chrome(options=opts, service=Service(paths[1]))  # explicit paths: no driver download


@pytest.fixture(scope="module")
def chrome():
    driver = new_chrome()
    try:
        yield driver
    finally:
        driver.quit()
