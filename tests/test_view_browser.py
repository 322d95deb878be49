"""``lilmaps view`` in a real browser: Debian's chromium, headless with software WebGL, loads
the page, waits for the planted room (tests/viewer_fixtures.py) to be drawn in its class
colours, types a label name into the query box and checks that the screenshot turns to the
cosine scale: the table in turbo's top colour, the rest grey.

Skipped with its reason where chromium, chromedriver, selenium or viser is missing, unless
``LILMAPS_BROWSER_TEST=require`` (CI sets it after installing chromium): then it fails.
``LILMAPS_VIEW_SCREENSHOT=PATH`` also saves the screenshot after the query to PATH.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from lilmaps_cli.colors import NO_PREDICTION, class_palette, cosine_colors
from viewer_fixtures import ViewerProcess, make_dataset, make_map

pytestmark = pytest.mark.slow

WINDOW = (900, 600)
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader",  # software WebGL (no GPU here)
                  f"--window-size={WINDOW[0]},{WINDOW[1]}")
TOLERANCE = 6  # per channel: a flat-shaded point is drawn in its exact colour


def _browser() -> tuple[str, str]:
    """``(chromium, chromedriver)`` paths, else skip (or fail where CI requires the test)."""
    missing = []
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium is None:
        missing.append("chromium (apt-get install chromium)")
    if driver is None:
        missing.append("chromedriver (apt-get install chromium-driver)")
    for module in ("selenium", "viser"):
        try:
            __import__(module)
        except ImportError:
            missing.append(f"the Python package {module} (pip install -e '.[dev]')")
    if missing:
        reason = "no headless browser test: missing " + ", ".join(missing)
        if os.environ.get("LILMAPS_BROWSER_TEST") == "require":
            pytest.fail(reason)
        pytest.skip(reason)
    return chromium, driver


def _screenshot(driver) -> np.ndarray:
    """(H, W, 3) uint8 of the page, the legend's colour swatches (they hold the class and
    cosine colours the scene is checked for) and viser's notifications (an orange bar)
    painted white."""
    from PIL import Image

    img = np.array(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))
    rects = driver.execute_script(
        "const r = window.devicePixelRatio || 1;"
        "const sel = 'span[style*=\"background:#\"], [class*=\"Notification-root\"]';"
        "return [...document.querySelectorAll(sel)].map(e => {"
        "const b = e.getBoundingClientRect();"
        "return [b.left * r, b.top * r, b.right * r, b.bottom * r]; });")
    for x0, y0, x1, y1 in rects:
        img[max(0, int(y0) - 2):int(y1) + 3, max(0, int(x0) - 2):int(x1) + 3] = 255
    return img


def _count(img: np.ndarray, color) -> int:
    diff = np.abs(img.astype(np.int16) - np.asarray(color, np.int16)).max(axis=2)
    return int((diff <= TOLERANCE).sum())


def _wait_for(driver, test, timeout: float, what: str, keep: Path) -> np.ndarray:
    """The first screenshot that passes ``test``; the last one is kept at ``keep`` if none
    does."""
    end = time.monotonic() + timeout
    while True:
        img = _screenshot(driver)
        if test(img):
            return img
        if time.monotonic() > end:
            from PIL import Image

            Image.fromarray(img).save(keep)
            raise AssertionError(f"the page never showed {what} (last screenshot: {keep})")
        time.sleep(1.0)  # a software-rendered screenshot is costly: poll gently


def _wait_for_text(driver, text: str, timeout: float) -> None:
    """Until the page's text holds ``text`` (cheap to poll, unlike a screenshot)."""
    end = time.monotonic() + timeout
    while not driver.execute_script("return document.body.innerText.includes(arguments[0])",
                                    text):
        if time.monotonic() > end:
            raise AssertionError(f"the page never said {text!r}")
        time.sleep(0.25)


def _query_box(driver):
    """The query's text input (the input beside its label "Query")."""
    return driver.execute_script(
        "const l = [...document.querySelectorAll('label')]"
        ".find(e => e.innerText.trim() === 'Query');"
        "const q = 'input:not([type=hidden]):not([type=checkbox])';"
        "let n = l; while (n && !n.querySelector(q)) n = n.parentElement;"
        "return n ? n.querySelector(q) : null;")


def test_view_in_headless_chromium_recolours_by_query(tmp_path):
    chromium, driver_path = _browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    mp = make_map(tmp_path / "map.h5")
    ds = make_dataset(tmp_path / "room.h5")
    viewer = ViewerProcess(str(mp), "--dataset", str(ds), "--host", "127.0.0.1", "--port", "0")
    driver = None
    try:
        url = viewer.url()
        opts = webdriver.ChromeOptions()
        opts.binary_location = chromium
        for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={tempfile.mkdtemp(dir=tmp_path)}"):
            opts.add_argument(flag)
        driver = webdriver.Chrome(service=Service(driver_path), options=opts)
        driver.set_page_load_timeout(60)
        driver.set_script_timeout(60)  # a starved software renderer answers slowly
        driver.get(url)
        floor, wall, table = (tuple(int(v) for v in c) for c in class_palette(3))
        hot = tuple(int(v) for v in cosine_colors(np.array([1.0]))[0])
        area = WINDOW[0] * WINDOW[1]

        _wait_for_text(driver, "labelled GT points", 45)  # the scene has been sent
        # the room in its class colours (the points fade in: wait for the exact colours)
        before = _wait_for(driver, lambda im: _count(im, floor) > 0.01 * area
                           and _count(im, wall) > 0.002 * area and _count(im, table) > 50,
                           45, "the room in its class colours", tmp_path / "before.png")
        assert len(np.unique(before.reshape(-1, 3), axis=0)) > 50  # a drawn scene, not blank
        assert _count(before, hot) < 20

        box = _query_box(driver)
        assert box is not None, "no query text box on the page"
        box.send_keys("table")
        _wait_for_text(driver, "(label:table)", 30)  # the query has run
        after = _wait_for(driver, lambda im: _count(im, hot) > 50
                          and _count(im, floor) < 0.05 * _count(before, floor),
                          30, "the query's colours", tmp_path / "after.png")
        # the table in turbo's top colour where it was green; everything else grey
        assert _count(after, table) < 0.1 * _count(before, table)
        assert _count(after, NO_PREDICTION) > _count(before, floor)
        assert _count(after, wall) < 0.05 * _count(before, wall)
        from PIL import Image

        Image.fromarray(after).save(tmp_path / "after.png")
        if os.environ.get("LILMAPS_VIEW_SCREENSHOT"):  # the page as it is, swatches too
            driver.save_screenshot(os.environ["LILMAPS_VIEW_SCREENSHOT"])
        page = driver.page_source
        assert "label:table" in page and "1 cluster(s), 1 of them" in page
    finally:
        if driver is not None:
            driver.quit()
        rc, err = viewer.interrupt()
        viewer.kill()
    assert rc == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert Path(tmp_path / "after.png").stat().st_size > 0
