"""Per-step latency of `arforcing play`: one key press -> the imagined frame, on CPU.

    python benchmarks/play_latency.py --checkpoint runs/demo/runs/ar_L8_s0 --data runs/demo/data \
        --dataset world_office --world-metrics runs/demo/world_metrics --steps 40 [--browser] [--out lat.json] \
        [--screenshot docs/play.png]

Three layers, each timed over `--steps` key presses from a fixed start (cycling forward, left,
forward-right, right, ...), after 3 warm-up steps:

  session   PlaySession.step: the simulator step + render, one model rollout step, PSNR, IDM error
  http      POST /api/step to the server on localhost: the session step plus the PNG encoding and JSON
  browser   (--browser, headless Chromium through Playwright) keydown on the page -> the new imagined
            frame decoded in the <img>: everything the user waits for

and one "plan to goal" (a CEM decision with the profile's budget) through the session. Torch runs
with one thread (`--threads`), as the demo trains and evaluates. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import urllib.request

import numpy as np
import torch

KEYS = ("forward", "left", "forward_right", "right", "forward", "forward_left")
BROWSER_KEYS = {"forward": "ArrowUp", "left": "ArrowLeft", "right": "ArrowRight", "forward_left": "q",
                "forward_right": "e"}


def summary(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"n": len(ms), "median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
            "mean_ms": round(float(a.mean()), 2)}


def time_session(session, traj, frame, n: int) -> list[float]:
    session.start(traj, frame)
    out = []
    for i in range(n + 3):
        t0 = time.perf_counter()
        session.step(key=KEYS[i % len(KEYS)])
        if i >= 3:
            out.append((time.perf_counter() - t0) * 1000)
    return out


def time_http(url: str, n: int, traj: str, frame: int) -> list[float]:
    def post(path, body):
        req = urllib.request.Request(url + path, data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        return json.loads(urllib.request.urlopen(req, timeout=60).read())

    post("api/start", {"traj": traj, "frame": frame})
    out = []
    for i in range(n + 3):
        t0 = time.perf_counter()
        post("api/step", {"key": KEYS[i % len(KEYS)]})
        if i >= 3:
            out.append((time.perf_counter() - t0) * 1000)
    return out


def time_browser(url: str, n: int, chromium: str, screenshot: str | None = None, goal: int | None = None) -> list[float]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 880, "height": 700})
        pg.goto(url)
        pg.wait_for_function("document.getElementById('imagined-view').src.startsWith('data:image/png')")
        pg.click("#btn-reset")
        pg.wait_for_function("document.getElementById('steps').textContent === '0'")
        out = []
        for i in range(n + 3):
            # the page's clock: from the key event to the new imagined frame decoded
            pg.evaluate("""() => { const img = document.getElementById('imagined-view');
                window.__lat = new Promise((done) => {
                  const t0 = performance.now();
                  img.addEventListener('load', () => done(performance.now() - t0), { once: true }); }); }""")
            pg.keyboard.press(BROWSER_KEYS[KEYS[i % len(KEYS)]])
            ms = pg.evaluate("() => window.__lat")
            if i >= 3:
                out.append(float(ms))
        if screenshot:  # docs/play.png: from a fresh start, 1 s of driving (forward, a left turn), then a plan
            pg.click("#btn-reset")
            pg.wait_for_function("document.getElementById('steps').textContent === '0'")
            for k, key in enumerate(("ArrowUp", "ArrowLeft", "ArrowLeft", "ArrowUp"), start=1):
                pg.keyboard.press(key)
                pg.wait_for_function(f"document.getElementById('steps').textContent === '{k}'")
            pg.fill("#goal-frame", str(goal))
            pg.click("#btn-plan")
            pg.wait_for_function("document.querySelectorAll('#plan-frames img').length > 0", timeout=60000)
            pg.screenshot(path=screenshot, full_page=True)
        browser.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--dataset", default="world_office")
    ap.add_argument("--world-metrics", default=None)
    ap.add_argument("--steps", type=int, default=40, help="timed key presses per layer")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--browser", action="store_true", help="also time the page in headless Chromium")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--out", default=None)
    ap.add_argument("--screenshot", default=None, metavar="PNG", help="with --browser: save the page after a plan")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from arforcing.play.server import Served, build_app
    from arforcing.play.setup import PlaySettings, open_session

    settings = PlaySettings.from_profile("quick")
    t0 = time.perf_counter()
    session = open_session(args.checkpoint, args.data, args.dataset, world_metrics=args.world_metrics, settings=settings)
    load_s = time.perf_counter() - t0
    traj = sorted(session.trajs)[0]
    frame = session.start_frames(traj)[0]
    result = {"checkpoint": args.checkpoint, "dataset": args.dataset, "threads": args.threads,
              "sampler": session.p.identity()["sampler"], "chain": settings.steps, "image_size": session.size,
              "mode": "simulator" if session.has_simulator else "recording", "load_s": round(load_s, 2),
              "cpu": platform.processor() or platform.machine(), "torch": torch.__version__}
    result["session"] = summary(time_session(session, traj, frame, args.steps))
    session.start(traj, frame)
    t0 = time.perf_counter()
    session.plan(frame=min(frame + 8, session.trajs[traj].n_frames - 1))
    result["plan_ms"] = round((time.perf_counter() - t0) * 1000, 1)
    result["planner"] = session.planner.describe()
    srv = Served(build_app(session, np.random.default_rng(0)))
    try:
        result["http"] = summary(time_http(srv.url, args.steps, traj, frame))
        if args.browser:
            goal = min(frame + 12, session.trajs[traj].n_frames - 1)  # 8 steps past the 4 the screenshot drives
            result["browser"] = summary(time_browser(srv.url, args.steps, args.chromium, args.screenshot, goal))
    finally:
        srv.stop()
    for layer in ("session", "http", "browser"):
        if layer in result:
            r = result[layer]
            print(f"{layer:8s} median {r['median_ms']:7.1f} ms   p90 {r['p90_ms']:7.1f} ms   (n={r['n']})")
    print(f"plan     {result['plan_ms']:7.1f} ms  ({result['planner']['candidates']} candidates, cost "
          f"{result['planner']['cost']})")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
    print(json.dumps({k: v for k, v in result.items() if k not in ("session", "http", "browser")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
