"""`arforcing play` in a real browser: the server on a free localhost port, headless Chromium driven
by Playwright (the system's Chromium; Playwright never downloads one here), keys pressed on the page."""

import json
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from test_play_session import first_start, make_session

CHROMIUM = next((p for p in ("/usr/bin/chromium", shutil.which("chromium") or "") if p and Path(p).is_file()), None)


def _skip_reason() -> str | None:
    if CHROMIUM is None:
        return "chromium not installed (apt-get install chromium)"
    for name in ("playwright", "starlette", "uvicorn"):
        try:
            __import__(name)
        except ImportError:
            return f"{name} not installed (pip install -e '.[dev]')"
    return None


pytestmark = pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or "")


@pytest.fixture
def served(smoke_world):
    from arforcing.play.server import Served, build_app

    session = make_session(smoke_world)
    name, frame = first_start(session)
    session.start(name, frame)
    srv = Served(build_app(session, np.random.default_rng(0)))
    yield srv, session
    srv.stop()


@pytest.fixture
def page(served):
    from playwright.sync_api import Error, sync_playwright

    with sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        except Error as err:  # a Chromium that cannot start here (no sandbox support, missing libraries)
            pytest.skip(f"headless chromium could not be started: {err}")
        pg = browser.new_page(viewport={"width": 900, "height": 760})
        errors = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        pg.goto(served[0].url)
        pg.wait_for_function("document.getElementById('imagined-view').src.startsWith('data:image/png')")
        yield pg, errors
        browser.close()


def _steps_reach(pg, n: int) -> None:
    pg.wait_for_function(f"document.getElementById('steps').textContent === '{n}'", timeout=10000)


def test_keys_drive_the_views_and_readouts(served, page):
    pg, errors = page
    srv, session = served
    first = pg.get_attribute("#imagined-view", "src")
    assert pg.text_content("#horizon") == "0 steps / 0.00 s" and pg.text_content("#psnr") == "–"
    pg.keyboard.press("ArrowUp")
    _steps_reach(pg, 1)
    assert pg.get_attribute("#imagined-view", "src") != first  # the imagined frame changed
    assert pg.text_content("#horizon") == "1 steps / 0.25 s"
    assert pg.text_content("#psnr").endswith(" dB") and pg.text_content("#idm") == "–"  # no world metrics given
    pg.keyboard.press("w")
    _steps_reach(pg, 2)
    assert pg.text_content("#horizon") == "2 steps / 0.50 s"

    # a turn left and a turn right from the same start give different imagined frames
    pg.click("#btn-reset")
    _steps_reach(pg, 0)
    pg.keyboard.press("ArrowLeft")
    _steps_reach(pg, 1)
    left = pg.get_attribute("#imagined-view", "src")
    pg.click("#btn-reset")
    _steps_reach(pg, 0)
    pg.keyboard.press("ArrowRight")
    _steps_reach(pg, 1)
    right = pg.get_attribute("#imagined-view", "src")
    assert left != right

    pg.click("#btn-resync")
    pg.wait_for_function("document.getElementById('horizon').textContent === '0 steps / 0.00 s'")
    assert pg.text_content("#steps") == "1" and pg.text_content("#psnr") == "–"

    # plan to a goal frame: the plan's imagined frames appear, then drive it
    pg.fill("#goal-frame", str(session.s.start + 8))
    pg.click("#btn-plan")
    pg.wait_for_function("document.querySelectorAll('#plan-frames img').length === 8", timeout=20000)
    assert "plan to frame" in pg.text_content("#plan-info")
    pg.click("#btn-drive")
    _steps_reach(pg, 9)
    assert pg.text_content("#status") == "" and errors == []


def test_api_refuses_bad_requests(served):
    url = served[0].url

    def post(path, body):
        req = urllib.request.Request(url + path, data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            return 200, json.loads(urllib.request.urlopen(req, timeout=10).read())
        except urllib.error.HTTPError as err:
            return err.code, json.loads(err.read())

    assert post("api/step", {"key": "jump"}) == (400, {"error": "unknown command 'jump'; expected one of forward, "
                                                                 "back, left, right, forward_left, forward_right, stay"})
    code, body = post("api/plan", {})
    assert code == 400 and "expected" in body["error"]
    code, body = post("api/start", {"traj": "nope"})
    assert code == 400 and "no trajectory 'nope'" in body["error"]
    code, body = post("api/step", {"action": [1.0, 0.0, 0.0]})
    assert code == 200 and body["steps"] == 1 and body["images"]["true"].startswith("data:image/png;base64,")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(url + "static/..%2Fsession.py", timeout=10)
    assert err.value.code == 404
    page = urllib.request.urlopen(url, timeout=10).read().decode()
    assert "/static/play.js" in page and "http" not in page.replace("http-equiv", "")  # no outside assets
