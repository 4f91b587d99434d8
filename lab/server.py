"""`cookstate lab`: the prompt lab as one local web page (Starlette on uvicorn), over a lab.labstate.Lab.

The server holds no rule of its own: it turns requests into Lab calls and their results into JSON. What it
does guard, in one middleware (Guard): who may ask (loopback only, or a random token in the URL when bound
elsewhere, as Jupyter does), how much (a request body over MAX_BODY is refused), and that a page from another
site cannot drive it (Host must be this server's, a POST must be JSON). Requests name runs by their index in
the list given and assets by name from a fixed table; no request path reaches the filesystem, and the only
write is Lab.save, under the output folder.
"""

from __future__ import annotations

import base64
import http.cookies
import ipaddress
import json
import math
import secrets
import socket
import sys
import threading
import time
import urllib.parse
import webbrowser
from importlib import resources
from typing import Callable

import cv2
import numpy as np
import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import DEFAULT_TUNE_GENERATIONS

from .bodies import (
    KnownPrompt,
    MomentBody,
    NewPair,
    SaveBody,
    TuneSaveBody,
    curves_body,
    moment_body,
    save_body,
    tune_body,
    tune_save_body,
)
from .labstate import Lab

MAX_BODY = 64 * 1024  # bytes: the largest request is two sentences and a few numbers
TOKEN_COOKIE = "cookstate_lab_token"
ASSET_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript", ".css": "text/css"}
ASSETS = ("index.html", "lab.js", "lab.css", "uPlot.iife.min.js", "uPlot.min.css")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _assets() -> dict[str, tuple[bytes, str]]:
    """The page's files, read from the package once: requests pick them by name from this table."""
    folder = resources.files("cookstate.lab") / "static"
    return {name: ((folder / name).read_bytes(), ASSET_TYPES[name[name.rfind(".") :]]) for name in ASSETS}


class Guard:
    """ASGI middleware: token, Host, body size and content type, checked before any route runs;
    what a body holds is lab.bodies' to check."""

    def __init__(self, app, token: str | None, hosts: set[str], max_body: int = MAX_BODY):
        self.app, self.token, self.hosts, self.max_body = app, token, hosts, max_body

    async def _refuse(self, send, status: int, message: str, headers: list | None = None) -> None:
        body = json.dumps({"error": message}).encode()
        head = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": head + (headers or [])})
        await send({"type": "http.response.body", "body": body})

    def _token_given(self, scope, headers: dict[bytes, bytes]) -> tuple[bool, bool]:
        """(allowed, from the URL): the token from the query, a header or the cookie the page was given."""
        if self.token is None:
            return True, False
        query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
        candidates = [(value, True) for value in query.get("token", [])]
        candidates.append((headers.get(b"x-cookstate-token", b"").decode("latin-1"), False))
        cookies = http.cookies.SimpleCookie()
        try:
            cookies.load(headers.get(b"cookie", b"").decode("latin-1"))
        except http.cookies.CookieError:
            pass
        if TOKEN_COOKIE in cookies:
            candidates.append((cookies[TOKEN_COOKIE].value, False))
        for value, from_url in candidates:
            if value and secrets.compare_digest(value.encode(), self.token.encode()):
                return True, from_url
        return False, False

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            return await self.app(scope, receive, send)
        if scope["type"] != "http":  # no websockets here
            return
        headers = dict(scope.get("headers", []))
        host = headers.get(b"host", b"").decode("latin-1")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if self.hosts and name.strip("[]") not in self.hosts:  # a DNS-rebinding page names its own host
            return await self._refuse(send, 403, f"this server answers to {', '.join(sorted(self.hosts))} only")
        allowed, from_url = self._token_given(scope, headers)
        if not allowed:
            return await self._refuse(send, 403, "wrong or missing access token: open the URL cookstate lab printed")
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            return await self._refuse(send, 413, f"a request body may hold at most {self.max_body} bytes")
        if scope["method"] == "POST" and not headers.get(b"content-type", b"").startswith(b"application/json"):
            return await self._refuse(send, 415, "POST a JSON body (content-type: application/json)")
        body, more = b"", True
        while more:  # bodies are small: read here, counted, whatever the framing (chunked included)
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body:
                return await self._refuse(send, 413, f"a request body may hold at most {self.max_body} bytes")
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        async def send_with_cookie(message):
            if from_url and message["type"] == "http.response.start":  # the page's later requests carry it
                cookie = f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"
                message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", cookie.encode())]}
            await send(message)

        await self.app(scope, replay, send_with_cookie)


def _floats(values) -> str:
    """Float64 values, exactly, as base64 of their little-endian bytes: a fifth of the time JSON numbers take
    both to write here and to read in the page (a five-minute run's curve is 3000 numbers)."""
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f8").tobytes()).decode("ascii")


def _number(value) -> float | None:
    return None if value is None or (isinstance(value, float) and not math.isfinite(value)) else float(value)


class LabApp:
    """The routes: each one Lab call."""

    def __init__(self, lab: Lab):
        self.lab = lab
        self.assets = _assets()

    def routes(self) -> list[Route]:
        return [
            Route("/", self.page),
            Route("/static/{name}", self.asset),
            Route("/api/state", self.state),
            Route("/api/curves", self.curves, methods=["POST"]),
            Route("/api/moment", self.moment, methods=["POST"]),
            Route("/api/save", self.save, methods=["POST"]),
            Route("/api/tune", self.tune, methods=["POST"]),
            Route("/api/tune/stop", self.tune_stop, methods=["POST"]),
            Route("/api/tune/save", self.tune_save, methods=["POST"]),
            Route("/api/frame", self.frame),
            Route("/favicon.ico", self.favicon),
        ]

    async def favicon(self, request: Request) -> Response:
        """No icon: 204, where a 404 put an error in the console on every load (the page names none, too)."""
        return Response(status_code=204)

    async def page(self, request: Request) -> Response:
        body, kind = self.assets["index.html"]
        return Response(body, media_type=kind, headers={"cache-control": "no-store"})

    async def asset(self, request: Request) -> Response:
        found = self.assets.get(request.path_params["name"])
        if found is None:
            return JSONResponse({"error": "no such file"}, status_code=404)
        return Response(found[0], media_type=found[1])

    async def _call(self, function: Callable, *args) -> Response:
        """A Lab call in a worker thread; a CookstateError is the user's (400), an existing file 409."""
        try:
            return JSONResponse(await run_in_threadpool(function, *args))
        except CookstateError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        except FileExistsError as exc:
            return JSONResponse({"error": str(exc)}, status_code=409)

    async def _posted(self, request: Request, parse: Callable, answer: Callable) -> Response:
        """`answer(parse(body))` in a worker thread: the body parsed there too, by lab.bodies, so a body that
        takes the parser long (60000 brackets) never holds the event loop."""
        raw = await request.body()
        return await self._call(lambda: answer(parse(raw)))

    async def state(self, request: Request) -> Response:
        lab = self.lab

        def state() -> dict:
            ranking = lab.ranking()
            return {
                "semantic": lab.semantic,
                "warning": lab.warning,
                "window": lab.window,
                "tune_generations": DEFAULT_TUNE_GENERATIONS,
                "model": str(lab.text.folder),
                "out_dir": str(lab.out_dir),
                "regions": lab.regions(),
                "stored_prompts": [
                    {"prompt": label, "shown": lab.shown(label), **lab.sentences(label)} for label in lab.stored_prompts
                ],
                "runs": [
                    {
                        "index": i,
                        "name": lab.names[i],
                        "t": _floats(run.t),
                        "regions": list(run.regions),
                        "recording_problem": lab.recording(i)[1],
                    }
                    for i, run in enumerate(lab.runs)
                ],
                "candidates": [
                    {
                        "region": row["region"],
                        "prompt": row["prompt"],
                        "shown": lab.shown(row["prompt"]),
                        "slope": row["slope"],
                        "mean_slope": row["mean_slope"],
                        "best": row["best"],
                    }
                    for row in ranking
                ],
            }

        return await self._call(state)

    async def curves(self, request: Request) -> Response:
        lab = self.lab

        def curves(body: NewPair | KnownPrompt) -> dict:
            started = time.perf_counter()
            text_tower_s = 0.0
            if isinstance(body, KnownPrompt):
                label = body.prompt
                lab.pair(label)
            else:
                label = lab.add_pair(body.positive, body.negative)
                text_tower_s = lab.last_text_tower_s
            scoring = time.perf_counter()
            tables = lab.curves(label, body.window)
            curves = [
                {
                    "run": index,
                    "region": series.region,
                    "prompt": label,
                    "p_pos": _floats(series.p_pos),
                    "sma": _floats(series.sma),
                }
                for index, table in enumerate(tables)
                for series in table.series.values()
            ]
            return {
                "prompt": label,
                "shown": lab.shown(label),
                **lab.sentences(label),
                "curves": curves,
                "text_tower_s": text_tower_s,
                "scoring_s": time.perf_counter() - scoring,
                "seconds": time.perf_counter() - started,
            }

        return await self._posted(request, curves_body, curves)

    async def moment(self, request: Request) -> Response:
        def moment(body: MomentBody) -> dict:
            result = self.lab.moment(
                body.prompt, body.region, body.at, body.reference, body.annotated, body.window, body.full_window
            )
            return {
                "threshold": result.recognizer.threshold,
                "warnings": result.warnings,
                "detections": [
                    {**d, "detected": _number(d["detected"]), "diff": _number(d["diff"])} for d in result.detections
                ],
            }

        return await self._posted(request, moment_body, moment)

    async def save(self, request: Request) -> Response:
        def save(body: SaveBody) -> dict:
            path = self.lab.save(
                body.prompt,
                body.region,
                body.at,
                body.name,
                body.reference,
                body.overwrite,
                body.window,
                body.full_window,
            )
            return {"path": str(path)}

        return await self._posted(request, save_body, save)

    async def tune(self, request: Request) -> Response:
        """`cookstate tune` over the page's candidates, in a worker thread (the event loop answers Stop meanwhile):
        the weights, and each run's ensemble series beside the best pair's, as float64 base64 like the curves."""

        def tune(body) -> dict:
            answer = self.lab.tuner.tune(body)
            for run in answer["runs"]:
                for key in ("ensemble", "pair"):
                    run[key] = {name: _floats(values) for name, values in run[key].items()}
                for key in ("ensemble_detected", "pair_detected"):
                    run[key] = _number(run[key])
            answer["loss"] = _number(answer["loss"])  # inf where Stop came before a generation ended: null
            answer["rows"] = [{k: _number(v) if isinstance(v, float) else v for k, v in row.items()}
                              for row in answer["rows"]]  # fmt: skip
            return answer

        return await self._posted(request, tune_body, tune)

    async def tune_stop(self, request: Request) -> Response:
        return await self._call(lambda: {"stopping": self.lab.tuner.stop()})

    async def tune_save(self, request: Request) -> Response:
        def save(body: TuneSaveBody) -> dict:
            return {"path": str(self.lab.save_tuned(body.number, body.name, body.overwrite))}

        return await self._posted(request, tune_save_body, save)

    async def frame(self, request: Request) -> Response:
        def frame() -> bytes:
            query = request.query_params
            try:
                index, t = int(query.get("run", "")), float(query.get("t", ""))
                window = int(query["window"]) if query.get("window") else None
            except ValueError:
                raise CookstateError(
                    "a frame is asked for as ?run=INDEX&t=SECONDS[&prompt=LABEL&region=NAME&window=SAMPLES]"
                ) from None
            image = self.lab.frame(index, t, query.get("prompt") or None, query.get("region"), window)
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
            if not ok:
                raise CookstateError("the frame could not be encoded as JPEG")
            return jpeg.tobytes()

        try:
            return Response(await run_in_threadpool(frame), media_type="image/jpeg")
        except CookstateError as exc:
            return JSONResponse({"error": str(exc)}, status_code=404)


def build_app(lab: Lab, token: str | None = None, hosts: set[str] | None = None):
    """The ASGI app. `token`: required on every request (from the URL once, a cookie after); `hosts`: the Host
    names it answers to (None: any, for a token-guarded server bound to another interface)."""
    return Guard(Starlette(routes=LabApp(lab).routes()), token, hosts or set())


def serve(
    lab: Lab,
    host: str = "127.0.0.1",
    port: int = 8765,
    open_browser: bool = False,
    say: Callable[[str], None] = lambda m: print(m, flush=True),
) -> None:
    """Serves until Ctrl-C or SIGTERM. Loopback: no token, Host must be a loopback name. Any other address:
    a fresh random token in the URL printed, without which every request is refused."""
    loopback = is_loopback(host)
    token = None if loopback else secrets.token_urlsafe(32)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as exc:
        raise CookstateError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(128)  # before the URL is printed: a client that reads it and connects at once is queued
    port = sock.getsockname()[1]  # --port 0: the one the system chose
    shown_host = f"[{host.strip('[]')}]" if family == socket.AF_INET6 else host
    url = f"http://{shown_host}:{port}/" + (f"?token={token}" if token else "")
    hosts = {"127.0.0.1", "localhost", "::1", host.strip("[]")} if loopback else None
    app = build_app(lab, token, hosts)
    if not lab.semantic:
        say(f"cookstate: WARNING: {lab.warning}")
    say(f"cookstate lab: {len(lab.runs)} runs, serving {url}")
    if open_browser:
        threading.Timer(0.5, webbrowser.open, (url,)).start()
    config = uvicorn.Config(app, log_level="warning", access_log=False, timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    print("cookstate lab: stopped", file=sys.stderr)
