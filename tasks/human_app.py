"""The web experiment: a Starlette app (served by uvicorn; both come with MLflow's FastAPI server).

Routes: `/` the page (instructions, trials, completion code), `/static/<name>` its script and style,
`/img/<key>.png` a trial's image, `/api/start|state|answer` (JSON POST), `/admin` progress per group
(token). Requests never reach a file path: the page, script and style are read from the package once
at startup and images are looked up by an opaque key in an in-memory index; SQL is parameterised
(tasks.human_store). Handlers are plain functions, which Starlette runs in its thread pool.
"""
from __future__ import annotations

import hmac
import html
import json
import re
from importlib.resources import files

import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from tasks.human_protocol import ClosedError, DuplicateError, ProtocolError, SessionError
from tasks.human_store import START_HOLD_S, ResponseStore

WEB = files("tasks") / "human_web"
STATIC_TYPES = {"app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8"}
IMAGE_KEY = re.compile(r"^[0-9a-f]{24}$")
MAX_BODY = 4096  # every API request is a few hundred bytes
HEADERS = {"X-Content-Type-Options": "nosniff", "X-Frame-Options": "DENY", "Referrer-Policy": "no-referrer",
           "Content-Security-Policy": "default-src 'self'; img-src 'self'; frame-ancestors 'none'",
           "Cache-Control": "no-store"}


def _secure(resp: Response, cache: bool = False) -> Response:
    resp.headers.update(HEADERS)
    if cache:
        resp.headers["Cache-Control"] = "private, max-age=3600"
    return resp


def _error(status: int, message: str) -> Response:
    return _secure(JSONResponse({"error": message}, status_code=status))


def make_app(store: ResponseStore, images: dict[str, bytes], wanted: int, admin_token: str) -> Starlette:
    """`images`: trial id -> PNG bytes; `wanted`: valid responses per group."""
    by_key = {store.image_key(t): png for t, png in images.items()}
    # The one value the page states before a session exists: a remainder group is smaller.
    sizes = {len(store.design.trials(g)) for g in range(len(store.design.groups))}
    n_trials = str(max(sizes)) if len(sizes) == 1 else f"{min(sizes)} to {max(sizes)}"
    page = (WEB / "index.html").read_text().replace("{{N_TRIALS}}", n_trials).encode()
    static = {name: (WEB / name).read_bytes() for name in STATIC_TYPES}

    def index(request: Request):
        return _secure(Response(page, media_type="text/html; charset=utf-8"))

    def static_file(request: Request):
        name = request.path_params["name"]
        if name not in static:
            return _error(404, "not found")
        return _secure(Response(static[name], media_type=STATIC_TYPES[name]))

    def image(request: Request):
        key = request.path_params["key"]
        png = by_key.get(key) if IMAGE_KEY.fullmatch(key) else None
        if png is None:
            return _error(404, "no such image")
        return _secure(Response(png, media_type="image/png"), cache=True)

    async def read_json(request: Request) -> dict:
        # JSON only: a cross-site form cannot send it without a CORS preflight, which we never grant.
        if request.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
            raise ProtocolError("send JSON (Content-Type: application/json)")
        try:
            declared = int(request.headers.get("content-length") or 0)
        except ValueError:
            raise ProtocolError("Content-Length: must be a whole number of bytes") from None
        if declared > MAX_BODY:
            raise ProtocolError("request too large")
        body = b""
        async for chunk in request.stream():  # a chunked body has no Content-Length: count as it comes
            body += chunk
            if len(body) > MAX_BODY:
                raise ProtocolError("request too large")
        try:
            data = json.loads(body)
        except (ValueError, RecursionError):  # RecursionError: thousands of nested brackets
            raise ProtocolError("the request body is not valid JSON") from None
        if not isinstance(data, dict):
            raise ProtocolError("the request body must be a JSON object")
        return data

    def api(handler):
        async def endpoint(request: Request):
            try:
                data = await read_json(request)
                return _secure(JSONResponse(await run_in_threadpool(handler, data)))
            except SessionError as e:
                return _error(403, str(e))
            except ClosedError as e:
                return _error(410, str(e))
            except DuplicateError as e:
                return _error(409, str(e))
            except ProtocolError as e:
                return _error(400, str(e))
        return endpoint

    def start(data):
        # another: true (and nothing else) once the participant has seen their earlier code and asks for more
        token, state = store.start(data.get("participant_id"), wanted, another=data.get("another") is True)
        return {"token": token, **state}

    def state(data):
        return store.state(data.get("token"))

    def answer(data):
        return store.answer(data.get("token"), data.get("position"), data.get("answer"), data.get("rt_ms"), wanted)

    def authorised(request: Request) -> bool:
        given = request.query_params.get("token", "")
        return hmac.compare_digest(given.encode(), admin_token.encode())

    def admin(request: Request):
        if not authorised(request):
            return _secure(HTMLResponse("<h1>403</h1><p>Open the admin link printed at startup.</p>", 403))
        rows = store.progress(wanted)
        total = sum(min(r["valid"], wanted) for r in rows)
        body = "".join(f"<tr><td>{r['group']}</td><td>{r['valid']}</td><td>{r['excluded']}</td>"
                       f"<td>{r['in_progress']}</td><td>{r['idle']}</td>"
                       f"<td>{html.escape(_bar(r['valid'], wanted))}</td></tr>" for r in rows)
        return _secure(HTMLResponse(
            "<!doctype html><meta charset=utf-8><title>Experiment progress</title>"
            "<link rel=stylesheet href=/static/style.css><main class=admin><h1>Progress</h1>"
            f"<p>{total} of {wanted * len(rows)} valid responses ({len(rows)} groups, {wanted} wanted each).</p>"
            f"<p>In progress: unfinished, seen in the last {store.timeout_s / 60:g} minutes, or started in the last "
            f"{min(store.timeout_s, START_HOLD_S) / 60:g} and not answered yet (they hold a place in their group); "
            "idle: unfinished and silent longer, which may still finish while their group has room."
            "</p><table><tr><th>group</th><th>valid</th><th>excluded</th><th>in progress</th><th>idle</th>"
            "<th></th></tr>"
            f"{body}</table></main>"))

    def admin_json(request: Request):
        if not authorised(request):
            return _error(403, "admin token required")
        return _secure(JSONResponse({"groups": store.progress(wanted)}))

    def no_content(request: Request):
        return Response(status_code=204)

    routes = [Route("/", index), Route("/favicon.ico", no_content), Route("/static/{name}", static_file), Route("/img/{key}.png", image),
              Route("/api/start", api(start), methods=["POST"]), Route("/api/state", api(state), methods=["POST"]),
              Route("/api/answer", api(answer), methods=["POST"]), Route("/admin", admin),
              Route("/admin/progress.json", admin_json)]
    return Starlette(routes=routes)


def _bar(done: int, wanted: int, width: int = 20) -> str:
    filled = min(width, round(width * done / wanted))
    return "#" * filled + "." * (width - filled)


def make_server(app, host: str, port: int) -> uvicorn.Server:
    """A uvicorn server for the app: `.run()` listens on host:port; `.run(sockets=[s])` on a bound socket."""
    return uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False))
