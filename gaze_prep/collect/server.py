"""The collection server: a Starlette app on uvicorn, bound to 127.0.0.1 unless told otherwise.

Routes, and nothing else (any other path is a 404):
- `GET /` and `GET /assets/{collect.js,collect.css}`: the page, from this package's `page/` folder.
- `GET /api/plan?participant=NAME`: the items (episode, camera, instruction, frame size, where the
  episode starts in its video) and which of them NAME has recorded.
- `GET /video/ID`: item ID's video, the one file the dataset's metadata names for it (with HTTP range
  requests, so the browser can seek).
- `POST /api/samples`: one item's samples (`store.parse_submission` says what is accepted).

Requests whose Host header is not the address the server was started on are refused (a web page elsewhere
cannot reach the server through DNS rebinding), and so are posts from another origin.
"""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gaze_prep.collect.plan import CollectPlan
from gaze_prep.collect.store import (
    MAX_BODY,
    SampleStore,
    SubmissionError,
    check_participant,
    parse_submission,
)
from gaze_prep.errors import GazePrepError

PAGE = Path(__file__).parent / "page"
ASSETS = {"collect.js": "text/javascript", "collect.css": "text/css"}
SECURITY_HEADERS = {
    # the page loads only its own script, style and videos
    "content-security-policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "cache-control": "no-store",
}


def require_server() -> None:
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        raise GazePrepError(
            "gaze-prep collect needs starlette and uvicorn: install the collect extra (`make install` "
            f"does, or pip install -e '.[collect]' in this repository): {exc}"
        )


def build_app(plan: CollectPlan, store: SampleStore, hosts: list[str]) -> Any:
    """The Starlette application; `hosts` are the Host header names accepted ("*": any)."""
    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.trustedhost import TrustedHostMiddleware
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Route

    def error(message: str, status: int) -> JSONResponse:
        return JSONResponse({"error": message}, status, headers=SECURITY_HEADERS)

    async def index(request: Request) -> Response:
        return FileResponse(PAGE / "index.html", media_type="text/html", headers=SECURITY_HEADERS)

    async def asset(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in ASSETS:  # a fixed list: no path from the request reaches the file system
            return error(f"no asset {name!r}", 404)
        return FileResponse(PAGE / name, media_type=ASSETS[name], headers=SECURITY_HEADERS)

    async def plan_route(request: Request) -> Response:
        participant = request.query_params.get("participant")
        try:
            done = store.done(check_participant(participant)) if participant is not None else []
        except SubmissionError as exc:
            return error(str(exc), exc.status)
        return JSONResponse(
            {
                "dataset": plan.reader.root.name,
                "fps": plan.fps,
                "items": [item.public(plan.fps) for item in plan.items],
                "done": done,
            },
            headers=SECURITY_HEADERS,
        )

    async def video(request: Request) -> Response:
        item = plan.item(request.path_params["item"])
        if item is None:
            return error(f"no item {request.path_params['item']}", 404)
        return FileResponse(item.video, media_type="video/mp4", headers={"x-content-type-options": "nosniff"})

    async def samples(request: Request) -> Response:
        origin = request.headers.get("origin")
        if origin is not None and origin != f"{request.url.scheme}://{request.headers.get('host')}":
            return error(f"posts from {origin} are not accepted", 403)
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            return error("send the samples as application/json", 415)
        declared = request.headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > MAX_BODY):
            return error(f"the body is larger than {MAX_BODY} bytes", 413)
        body = bytearray()
        async for chunk in request.stream():  # counted as it arrives: a missing length is no way round
            body += chunk
            if len(body) > MAX_BODY:
                return error(f"the body is larger than {MAX_BODY} bytes", 413)
        try:
            submission = parse_submission(json.loads(body), plan)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return error("the body is not JSON", 400)
        except SubmissionError as exc:
            return error(str(exc), exc.status)
        try:
            from starlette.concurrency import run_in_threadpool

            await run_in_threadpool(store.save, submission)
        except SubmissionError as exc:
            return error(str(exc), exc.status)
        table = submission.table
        return JSONResponse(
            {
                "saved": table.num_rows,
                "frames": len(set(table["frame_index"].to_pylist())),
                "done": store.done(submission.participant),
            },
            headers=SECURITY_HEADERS,
        )

    routes = [
        Route("/", index),
        Route("/assets/{name}", asset),
        Route("/api/plan", plan_route),
        Route("/video/{item:int}", video),
        Route("/api/samples", samples, methods=["POST"]),
    ]
    middleware = [Middleware(TrustedHostMiddleware, allowed_hosts=hosts)]
    return Starlette(routes=routes, middleware=middleware)


def allowed_hosts(host: str) -> list[str]:
    """Host header names to accept: the bound address (and `localhost` for the loopback)."""
    if host in ("0.0.0.0", "::", ""):
        return ["*"]
    if host in ("127.0.0.1", "localhost", "::1"):
        return ["127.0.0.1", "localhost", "[::1]"]
    return [host]


def serve(plan: CollectPlan, store: SampleStore, host: str, port: int, ready: Callable[[str], None]) -> None:
    """Serve until interrupted; `ready(url)` is called once the socket listens (port 0: a free one)."""
    import uvicorn

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise GazePrepError(
            f"--host {host} --port {port}: cannot listen there ({exc.strerror}); pass another --port"
        )
    sock.listen(64)  # connections wait in the backlog until uvicorn accepts them
    bound = sock.getsockname()[1]
    shown = f"[{host}]" if family == socket.AF_INET6 else host
    app = build_app(plan, store, allowed_hosts(host))
    # Ctrl-C: requests in flight get 5 s (a submission is written in well under that), then the server ends
    config = uvicorn.Config(
        app, log_level="warning", access_log=False, lifespan="off", timeout_graceful_shutdown=5
    )
    ready(f"http://{shown}:{bound}/")
    with contextlib.suppress(KeyboardInterrupt):  # uvicorn shuts down on Ctrl-C, then raises it again
        uvicorn.Server(config).run(sockets=[sock])


def run(
    dataset: Path,
    out: Path | None,
    episodes: str | None,
    cameras: list[str] | None,
    host: str,
    port: int,
    transcode: bool,
    echo: Callable[[str], None],
) -> Path:
    """`gaze-prep collect`: plan the items, take the output's lock, serve until Ctrl-C. Returns the
    merged table's path."""
    require_server()
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_common.output import exclusive_dir, output_errors
    from gaze_prep.collect.plan import build_plan
    from gaze_prep.collect.store import FIXATIONS

    reader = LeRobotReader.open(dataset)
    out = Path(out) if out is not None else reader.root / "gaze" / "collected"
    busy = GazePrepError(f"{out}: another gaze-prep collect is writing there; stop it or pass another --out")
    with exclusive_dir(out, busy), output_errors(out, GazePrepError, "start the same command again"):
        plan = build_plan(reader, episodes, cameras, out / "videos", transcode)
        store = SampleStore(out, plan)
        n_episodes = len({item.episode for item in plan.items})
        n_cameras = len({item.camera for item in plan.items})
        echo(
            f"collect: {len(plan.items)} clips ({n_episodes} episodes x {n_cameras} cameras) of {reader.root}; "
            f"recordings in {out}"
        )

        def ready(url: str) -> None:
            echo(f"open {url} in a browser (Ctrl-C stops; what was saved is kept)")

        serve(plan, store, host, port, ready)
        table = store.merge()
    echo(
        f"fixations: {table}; gaze-prep annotate {reader.root} --source fixations --fixations {table}"
        if table is not None
        else "nothing recorded yet"
    )
    return out / FIXATIONS
