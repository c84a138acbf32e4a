"""The local web app of `arforcing play`: the page in `static/` and a JSON API over one `PlaySession`.

    GET  /                    the page (static/index.html; its script and style from /static/<name>)
    GET  /api/config          dataset, mode, commands (name -> [dx, dy, dyaw] in dataset units), planner
    GET  /api/state           the session's state (below)
    POST /api/start           {"traj"?: str, "frame"?: int}  another start frame (random where not given)
    POST /api/step            {"key": "forward" | ...} or {"action": [dx, dy, dyaw]}
    POST /api/reset | /api/resync
    POST /api/plan            {"frame": int} or {"point": [x, y]}
    POST /api/drive           {"steps"?: int}  drive the plan's remaining steps

Every answer is the state as JSON, images as PNG data URLs (`true`, `imagined`, the plan's goal and
frames), or {"error": message} with status 400 for a request the session refuses. The session is
one robot: a lock serialises the requests. Needs the optional extra `arforcing[play]`
(Starlette, uvicorn); nothing is fetched from outside, the page ships in the package.
"""

from __future__ import annotations

import base64
import io
import socket
import threading
from importlib import resources

import numpy as np
import torch
from PIL import Image
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

STATIC = {"index.html": "text/html; charset=utf-8", "play.js": "text/javascript; charset=utf-8",
          "play.css": "text/css; charset=utf-8"}


def png_data_url(image: torch.Tensor) -> str:
    """(3, S, S) in [-1, 1] -> a PNG data URL."""
    from arforcing.data.images import to_uint8

    buf = io.BytesIO()
    Image.fromarray(to_uint8(image)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def encode_state(state: dict) -> dict:
    """A session state with its images as PNG data URLs (JSON-ready)."""
    out = {k: v for k, v in state.items() if k not in ("images", "plan")}
    out["images"] = {k: png_data_url(v) for k, v in state["images"].items()}
    plan = state.get("plan")
    if plan is not None:
        plan = {k: v for k, v in plan.items() if k not in ("goal_image", "frames")}
        plan["goal_image"] = png_data_url(state["plan"]["goal_image"])
        plan["frames"] = [png_data_url(f) for f in state["plan"]["frames"]]
    out["plan"] = plan
    return out


def _static(name: str) -> bytes:
    return resources.files("arforcing.play").joinpath("static", name).read_bytes()


def build_app(session, rng: np.random.Generator | None = None) -> Starlette:
    """The app over `session` (started here at a random frame if it has not been started)."""
    lock = threading.Lock()
    rng = rng or np.random.default_rng()
    layouts: dict[str, dict] = {}

    def config() -> dict:
        truth = session.truth
        return {"dataset": session.spec.name, "mode": "simulator" if session.has_simulator else "recording",
                "commands": {k: list(v) for k, v in session.keys.items()}, "rollout_fps": session.rollout_fps,
                "context_size": session.k, "image_size": session.size, "spacing_m": session.spacing,
                "trajectories": {n: t.n_frames for n, t in sorted(session.trajs.items())},
                "planner": session.planner.describe() if session.planner is not None else None,
                "map": _layout(truth) if session.has_simulator else None}

    def _layout(truth) -> dict:
        key = str(id(truth.world))
        if key not in layouts:
            layouts[key] = truth.layout()
        return {"key": key, **layouts[key]}

    def answer(fn) -> Response:
        with lock:
            try:
                state = encode_state(fn())
                if session.has_simulator:
                    state["map_key"] = _layout(session.truth)["key"]
                return JSONResponse(state)
            except (ValueError, IndexError) as err:
                return JSONResponse({"error": str(err)}, status_code=400)

    async def body(request: Request) -> dict:
        raw = await request.body()
        if not raw:
            return {}
        try:
            data = await request.json()
        except ValueError:
            return {"__bad__": "request body is not JSON"}
        return data if isinstance(data, dict) else {"__bad__": "request body must be a JSON object"}

    async def page(request: Request) -> Response:
        return Response(_static("index.html"), media_type=STATIC["index.html"])

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC:  # only the page's own files, never a path into the package
            return Response("not found", status_code=404)
        return Response(_static(name), media_type=STATIC[name])

    async def get_config(request: Request) -> Response:
        with lock:
            return JSONResponse(config())

    async def get_state(request: Request) -> Response:
        return answer(session.state)

    def post(handler):
        async def endpoint(request: Request) -> Response:
            data = await body(request)
            if "__bad__" in data:
                return JSONResponse({"error": data["__bad__"]}, status_code=400)
            return answer(lambda: handler(data))
        return endpoint

    def step(d: dict) -> dict:
        if "key" in d:
            return session.step(key=str(d["key"]))
        if "action" in d:
            return session.step(action=[float(v) for v in d["action"]])
        raise ValueError('step: expected {"key": NAME} or {"action": [dx, dy, dyaw]}')

    def plan(d: dict) -> dict:
        if "frame" in d:
            return session.plan(frame=int(d["frame"]))
        if "point" in d:
            return session.plan(point=[float(v) for v in d["point"]])
        raise ValueError('plan: expected {"frame": INDEX} or {"point": [x, y]}')

    routes = [
        Route("/", page), Route("/static/{name}", static), Route("/api/config", get_config),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/api/state", get_state),
        Route("/api/start", post(lambda d: session.start(d.get("traj"), d.get("frame"), rng)), methods=["POST"]),
        Route("/api/step", post(step), methods=["POST"]),
        Route("/api/reset", post(lambda d: session.reset()), methods=["POST"]),
        Route("/api/resync", post(lambda d: session.resync()), methods=["POST"]),
        Route("/api/plan", post(plan), methods=["POST"]),
        Route("/api/drive", post(lambda d: session.drive_plan(d.get("steps"))), methods=["POST"]),
    ]
    if session.s is None:
        session.start(rng=rng)
    return Starlette(routes=routes)


def bind(host: str = "127.0.0.1", port: int = 0) -> socket.socket:
    """A listening socket (port 0: a free one), so the URL is known before the server runs."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        raise OSError(f"cannot listen on {host}:{port} ({err.strerror}); pick another --port") from None
    return sock


def url_of(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"


class Served:
    """A server running in a background thread (tests, scripts): `url`, then `stop()`."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0):
        import uvicorn

        self.sock = bind(host, port)
        self.url = url_of(self.sock)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        while not self.server.started and self.thread.is_alive():
            self.thread.join(0.02)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


def serve(session, host: str = "127.0.0.1", port: int = 8000, on_ready=None) -> None:
    """Serve `session` until interrupted; `on_ready(url)` is called once the socket listens."""
    import uvicorn

    app = build_app(session)
    sock = bind(host, port)
    if on_ready is not None:
        on_ready(url_of(sock))
    try:
        uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off")).run(sockets=[sock])
    finally:
        sock.close()
