"""The map page in a real browser: Playwright (Python) driving the system's headless Chromium
against a real uvicorn server on loopback. Skips, saying why, where no browser can be had
(``apt-get install chromium``; or set ``CABBIE_CHROMIUM`` to a Chromium binary). Playwright's
own browser downloads are never used.

``CABBIE_SCREENSHOT=docs/serve.png pytest tests/test_serve_browser.py`` also copies the
screenshot there.
"""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn

from cabbie.serve.app import create_app
from cabbie.serve.service import load_service
from test_serve import build_served_run

pytestmark = pytest.mark.slow  # a browser and the shared trained run

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def chromium() -> str | None:
    """Return the system's Chromium (``CABBIE_CHROMIUM`` first), or None."""
    env = os.environ.get("CABBIE_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Serve the shared trained run with a real uvicorn server on a free loopback port."""
    app = create_app(load_service(build_served_run(tmp_path_factory.getbasetemp())))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    server.should_exit = True
    thread.join(10)


def test_page_routes_two_clicked_cells_and_shows_the_eta(base_url: str, tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    exe = chromium()
    if exe is None:
        pytest.skip("no Chromium found: `apt-get install chromium` or set CABBIE_CHROMIUM")
    with sync_api.sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=exe, headless=True)
        except sync_api.Error as exc:
            pytest.skip(f"Chromium at {exe} does not start under Playwright: {exc}")
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            errors: list[str] = []
            outside: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on(
                "request",
                lambda r: None if r.url.startswith((base_url, "data:")) else outside.append(r.url),
            )
            page.goto(base_url + "/")
            page.wait_for_selector("body[data-ready='1']", timeout=20_000)
            # The heat map is drawn: driven cells carry the slot's predicted mean move time.
            assert page.locator("rect.cell[data-mean-s]").count() > 50
            cells = page.locator("rect.cell:not(.undriven)")
            first, last = cells.first, cells.last
            first.click()
            assert "destination" in page.inner_text("#status")
            last.click()
            page.wait_for_selector("polyline.route", timeout=20_000)
            routes = page.locator("polyline.route")
            n = routes.count()
            assert n == 2  # the default method and Dijkstra, compared by default
            points = routes.first.get_attribute("points") or ""
            assert len(points.split()) >= 3  # a route through several cells
            etas = page.locator("#etas li")
            assert etas.count() == n
            text = etas.first.inner_text()
            assert "ETA" in text and "min" in text, text
            shot = tmp_path / "serve.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 10_000
            if os.environ.get("CABBIE_SCREENSHOT"):
                shutil.copy(shot, os.environ["CABBIE_SCREENSHOT"])
            assert not errors, errors
            assert not outside, f"the page reached outside the server: {outside}"
        finally:
            browser.close()
