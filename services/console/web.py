"""The console's web side (aiohttp, on an event loop of its own thread): the page and its assets,
all served from services/console/static/ (nothing from elsewhere); the lab's state pushed to
every page over a WebSocket at CONSOLE_PUSH_HZ; logins; the actions; the recordings, their
download and their `lab report` page.

A page that reads slowly only slows itself: each push is built once and every page is sent the
newest when it is ready for one (its chart points are counted, so it catches up on those), and
one whose send has waited SEND_TIMEOUT_S is cut off. Bodies are capped at MAX_BODY. A POST must
be JSON from the page's own origin (a form on another site cannot post JSON here, and its
Origin would differ), and the session cookie is HttpOnly and SameSite=Strict.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import logging
import os
import ssl
import sys
import threading
import time
from pathlib import Path

import orjson
from aiohttp import web

import schemas
from ops import CommandError
from services.bus import QueryError
from services.console import actions, auth
from services.console.health import HealthTable
from services.console.live import GEOMETRY, SERIES, LiveView
from services.console.recordings import file_name

log = logging.getLogger("clusterbus.console")
STATIC = Path(__file__).resolve().parent / "static"
ASSETS = {"/": ("index.html", "text/html"), "/console.js": ("console.js", "text/javascript"),
          "/console.css": ("console.css", "text/css"), "/favicon.svg": ("favicon.svg", "image/svg+xml")}
COOKIE = "clusterbus_console"
MAX_BODY = 64 * 1024
SEND_TIMEOUT_S = 10.0
HEALTH_EVERY_S = 0.25
MIN_GAP_S = 0.02  # pushes at most 50 a second, however fast poses come
RECORDINGS_EVERY_S = 1.0
BIND_RETRY_S = 5.0
REPORT_TIMEOUT_S = 300.0
PAGE_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
               "frame-ancestors 'none'; form-action 'none'; base-uri 'none'")
REPORT_POLICY = "default-src 'none'; style-src 'unsafe-inline'; img-src data:; frame-ancestors 'none'"
DUMMY_HASH = auth.hash_password("a password nobody has")  # a bad name costs what a bad password does


class WebServer:
    def __init__(self, bus, config, passwords, ssl_files: tuple[Path, Path] | None) -> None:
        self.bus = bus
        self.config = config
        self.passwords = passwords
        self.topics = schemas.topics()
        self.view = LiveView()
        self.health = HealthTable(schemas.services())
        self.logins = auth.Sessions(config.session_h * 3600.0)
        self.throttle = auth.LoginThrottle()
        self.ssl = None
        if ssl_files is not None:
            self.ssl = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            self.ssl.load_cert_chain(str(ssl_files[0]), str(ssl_files[1]))
        self.scheme = "https" if self.ssl else "http"
        self.counts = {"pages": 0, "pushes": 0, "pages_cut_off": 0, "logins": 0, "logins_refused": 0, "actions": 0,
                       "actions_refused": 0, "actions_failed": 0, "estops": 0, "reports": 0}
        self.problem: str | None = None
        self.url: str | None = None
        self._frame = b'{"type":"frame"}'
        self._wakers: set[asyncio.Event] = set()
        self._poke = asyncio.Event()  # set on the loop only (`poke`)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="console-web", daemon=True)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="console-act")
        self._runner: web.AppRunner | None = None
        self._bound = False
        self._binding = False
        self._tried_at = -1e9
        self._report_lock: asyncio.Lock | None = None
        self._pusher: asyncio.Task | None = None

    # --- life cycle (called from the service's thread) ---------------------------------------------

    def start(self) -> None:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._setup(), self._loop).result(10.0)
        self.check()

    def check(self) -> None:
        """Bind the server if it is not bound (a port in use leaves the console degraded, trying
        again every BIND_RETRY_S, never dead: under `lab up` a dead child stops the lab)."""
        if self._bound or self._binding or time.monotonic() - self._tried_at < BIND_RETRY_S:
            return
        self._binding = True
        self._tried_at = time.monotonic()
        asyncio.run_coroutine_threadsafe(self._bind(), self._loop)

    def stop(self) -> None:
        if self._thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(3.0)
            except Exception as exc:  # a page that hangs on: the process is leaving anyway
                log.debug("shutdown: %r", exc)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def status(self) -> dict:
        out = {"url": self.url, "pages_open": len(self._wakers), "logged_in": len(self.logins), **self.counts,
               **self.view.counts}
        problems = [p for p in (self.problem, self.passwords.problem, *self.bus.cannot.values()) if p]
        if problems:
            out["problem"] = "; ".join(problems)
        self.bus.node.health = "degraded" if self.problem or self.bus.cannot else "ok"
        return out

    # --- on the loop -------------------------------------------------------------------------------

    async def _setup(self) -> None:
        app = web.Application(client_max_size=MAX_BODY, middlewares=[self._guard])
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/me", self._me)
        app.router.add_post("/api/login", self._login)
        app.router.add_post("/api/logout", self._logout)
        app.router.add_post("/api/estop", self._estop)
        for action in ("release", "path", "params", "tare", "record"):
            app.router.add_post(f"/api/{action}", self._action)
        app.router.add_get("/recordings/{file}", self._download)
        app.router.add_get("/reports/{file}", self._report)
        for route in ASSETS:
            app.router.add_get(route, self._asset)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        self._report_lock = asyncio.Lock()
        self._pusher = asyncio.create_task(self._push())

    async def _bind(self) -> None:
        try:
            site = web.TCPSite(self._runner, self.config.host, self.config.port, ssl_context=self.ssl, reuse_address=True)
            await site.start()
        except OSError as exc:
            self.problem = f"cannot serve on {self.config.host}:{self.config.port} (CONSOLE_HOST, CONSOLE_PORT): {exc.strerror or exc}"
            log.warning("%s; trying again every %g s", self.problem, BIND_RETRY_S)
        else:
            self._bound, self.problem = True, None
            self.url = f"{self.scheme}://{self.config.host}:{self.config.port}"
            log.info("serving the console on %s", self.url)
        finally:
            self._binding = False

    async def _shutdown(self) -> None:
        if self._pusher is not None:
            self._pusher.cancel()
        if self._runner is not None:
            await self._runner.cleanup()

    def _drain(self, now: float) -> None:
        inbox = self.bus.inbox
        while inbox:
            item = inbox.popleft()
            kind = item[0]
            if kind == "sample":
                self.view.update(item[1], item[2], item[3])
            elif kind == "status":
                self.health.status(item[1], item[2])
            elif kind == "token":
                self.health.token(item[1], item[2])
            elif kind == "latch":
                self.view.holders(item[1])

    async def _push(self) -> None:
        """Take in what came, build the push once, wake every page: at once when a box pose
        arrives (what the map is watched for; at most every MIN_GAP_S), and every
        1/CONSOLE_PUSH_HZ in any case."""
        period = 1.0 / self.config.push_hz
        health_at = recordings_at = 0.0
        while True:
            pushed = time.monotonic()
            now = time.time()
            self._drain(now)
            frame = self.view.frame(now)
            if pushed >= health_at:
                health_at = pushed + HEALTH_EVERY_S
                frame["health"] = self.health.rows(now)
            if pushed >= recordings_at:
                recordings_at = pushed + RECORDINGS_EVERY_S
                frame["recordings"] = self.bus.recording_rows()
            self._frame = orjson.dumps(frame)
            self.counts["pushes"] += 1
            for wake in self._wakers:
                wake.set()
            self._poke.clear()
            try:
                await asyncio.wait_for(self._poke.wait(), max(0.0, pushed + period - time.monotonic()))
            except (asyncio.TimeoutError, TimeoutError):
                continue
            await asyncio.sleep(max(0.0, pushed + MIN_GAP_S - time.monotonic()))

    def poke(self) -> None:
        """From any thread: a box pose came, push it now."""
        self._loop.call_soon_threadsafe(self._poke.set)

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if request.method == "POST":
            origin = request.headers.get("Origin")
            if origin is not None and origin != f"{self.scheme}://{request.host}":
                return _json({"ok": False, "error": f"refused: a request from {origin}, not this page"}, 403)
            if request.content_type != "application/json":
                return _json({"ok": False, "error": "refused: send JSON (Content-Type: application/json)"}, 415)
        response = await handler(request)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Content-Security-Policy", PAGE_POLICY)
        response.headers.setdefault("Cache-Control", "no-store")
        return response

    async def _asset(self, request: web.Request) -> web.StreamResponse:
        name, kind = ASSETS[request.path]
        return web.Response(body=(STATIC / name).read_bytes(), content_type=kind, charset="utf-8" if kind != "image/svg+xml" else None)

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{self.scheme}://{request.host}":  # a page of another site reading the lab
            return _json({"ok": False, "error": f"refused: a page from {origin}, not this one"}, 403)
        ws = web.WebSocketResponse(max_msg_size=4096, compress=False)
        await ws.prepare(request)
        wake = asyncio.Event()
        wake.set()
        self._wakers.add(wake)
        self.counts["pages"] += 1
        reader = asyncio.create_task(self._read_until_closed(ws))
        cursor = None
        try:
            await ws.send_str(orjson.dumps({"type": "hello", "series": SERIES, "geometry": GEOMETRY,
                                            "push_hz": self.config.push_hz}).decode())
            first = True
            while not ws.closed and not reader.done():
                await wake.wait()
                wake.clear()
                frame = self._frame
                if first:  # the first push carries the tables, whenever they were last refreshed
                    first = False
                    extra = {"health": self.health.rows(time.time()), "recordings": self.bus.recording_rows()}
                    frame = orjson.dumps({**orjson.loads(frame), **extra})
                charts = self.view.charts.since(cursor)
                cursor = charts["last"]
                text = b'{"charts":' + orjson.dumps(charts) + b"," + frame[1:]
                await asyncio.wait_for(ws.send_str(text.decode()), SEND_TIMEOUT_S)
        except (asyncio.TimeoutError, TimeoutError):
            self.counts["pages_cut_off"] += 1
            if request.transport is not None:
                request.transport.abort()
        except (ConnectionError, RuntimeError):  # the page went away mid-send
            pass
        finally:
            self._wakers.discard(wake)
            reader.cancel()
        return ws

    @staticmethod
    async def _read_until_closed(ws: web.WebSocketResponse) -> None:
        async for _msg in ws:  # a page sends nothing; reading answers pings and sees the close
            pass

    # --- logins ----------------------------------------------------------------------------------

    def _login_of(self, request: web.Request) -> auth.Login | None:
        return self.logins.get(request.cookies.get(COOKIE), time.time())

    def _who(self, request: web.Request) -> str:
        login = self._login_of(request)
        return login.name if login else f"{auth.ANONYMOUS}@{request.remote}"

    async def _me(self, request: web.Request) -> web.Response:
        login = self._login_of(request)
        return _json({"name": login.name if login else None, "role": login.role if login else None,
                      "logins": self.passwords.path is not None,
                      "may": {a: auth.may(self.topics, a, login) for a in auth.ACTIONS}})

    async def _login(self, request: web.Request) -> web.Response:
        address = request.remote or "?"
        wait = self.throttle.blocked_for(address, time.monotonic())
        if wait > 0:
            self.counts["logins_refused"] += 1
            return _json({"ok": False, "error": f"refused: too many bad logins from {address}; try again in {wait:.0f} s"}, 429)
        body = await _body(request)
        name, password = body.get("name"), body.get("password")
        if not isinstance(name, str) or not isinstance(password, str):
            return _json({"ok": False, "error": "give a name and a password"}, 400)
        person = await self._loop.run_in_executor(self._pool, self._check_login, name.strip(), password)
        if person is None:
            self.throttle.failed(address, time.monotonic())
            self.counts["logins_refused"] += 1
            log.warning("bad login for %r from %s", name[:64], address)
            why = self.passwords.problem or "bad name or password"
            return _json({"ok": False, "error": f"refused: {why}"}, 401)
        self.throttle.succeeded(address)
        self.counts["logins"] += 1
        log.info("%s (%s) logged in from %s", person.name, person.role, address)
        response = _json({"ok": True, "name": person.name, "role": person.role})
        response.set_cookie(COOKIE, self.logins.start(person, time.time()), httponly=True, samesite="Strict",
                            secure=self.ssl is not None, path="/", max_age=int(self.logins.lifetime_s))
        return response

    def _check_login(self, name: str, password: str) -> auth.Person | None:
        person = self.passwords.find(name)
        ok = auth.check_password(password, person.hashed if person else DUMMY_HASH)
        return person if person is not None and ok else None

    async def _logout(self, request: web.Request) -> web.Response:
        self.logins.end(request.cookies.get(COOKIE))
        response = _json({"ok": True})
        response.del_cookie(COOKIE, path="/")
        return response

    # --- actions ---------------------------------------------------------------------------------

    async def _estop(self, request: web.Request) -> web.Response:
        """Anyone who can open the page may stop the robots: no login, no body needed."""
        self.counts["estops"] += 1
        who = self._who(request)
        engage_id = await self._loop.run_in_executor(self._pool, self.bus.engage, who, request.remote or "?")
        log.warning("e-stop engaged from the console by %s (%s)", who, engage_id)
        return _json({"ok": True, "message": f"E-STOP sent ({engage_id}); the latch holders' answers show above"})

    async def _action(self, request: web.Request) -> web.Response:
        action = request.path.rsplit("/", 1)[-1]
        login = self._login_of(request)
        why = auth.refusal(self.topics, action, login)
        if why:
            self.counts["actions_refused"] += 1
            return _json({"ok": False, "error": why}, 401 if login is None else 403)
        body = await _body(request)
        now = time.time()
        try:
            work = self._work(action, body, login, now)
        except actions.ActionError as exc:
            self.counts["actions_failed"] += 1
            return _json({"ok": False, "error": str(exc)}, 400)
        try:
            message = await self._loop.run_in_executor(self._pool, work)
        except (CommandError, QueryError, actions.ActionError) as exc:
            self.counts["actions_failed"] += 1
            return _json({"ok": False, "error": str(exc)}, 409)
        self.counts["actions"] += 1
        log.info("%s by %s: %s", action, login.name, message)
        return _json({"ok": True, "message": message})

    def _work(self, action: str, body: dict, login: auth.Login, now: float):
        """The blocking call that carries ``action`` out (checked here first: a bad form never
        reaches the bus)."""
        bus, source = self.bus, actions.source(login.name)
        if action == "release":
            return lambda: bus.release(login.name)
        if action == "path":
            msg = actions.path_message(body, now)
            return lambda: bus.put_path(msg)
        if action == "params":
            values = actions.params_values(body)
            return lambda: bus.put_params(actions.params_message(values, bus.params_known(), time.time()))
        if action == "tare":
            key, msg = actions.tare_message(body, now)
            return lambda: bus.tare(key, msg)
        msg = actions.record_message(body, source, now)
        return lambda: bus.record(msg)

    # --- state, recordings and reports -------------------------------------------------------------

    async def _state(self, request: web.Request) -> web.Response:
        now = time.time()
        return _json({**self.view.frame(now), "charts": self.view.charts.since(None), "health": self.health.rows(now),
                      "recordings": self.bus.recording_rows()})

    def _recording(self, request: web.Request) -> Path:
        name = file_name(request.match_info["file"])
        path = Path(self.config.recordings_dir) / name if name else None
        if path is None or name not in self.bus.present or not path.is_file():
            raise web.HTTPNotFound(text="no such recording in the console's recordings directory")
        return path

    async def _download(self, request: web.Request) -> web.StreamResponse:
        path = self._recording(request)
        return web.FileResponse(path, headers={"Content-Disposition": f'attachment; filename="{path.name}"',
                                               "Content-Type": "application/octet-stream"})

    async def _report(self, request: web.Request) -> web.StreamResponse:
        """The `lab report` page of a recording, made once per version of the file (in a child
        process: the figures take seconds and matplotlib, which the console never loads)."""
        path = self._recording(request)
        st = path.stat()
        tag = hashlib.sha1(f"{path.name}:{st.st_mtime_ns}:{st.st_size}".encode()).hexdigest()[:12]
        out = Path(self.config.reports_dir) / f"{path.stem}-{tag}"
        page = out / "report.html"
        async with self._report_lock:
            if not page.is_file():
                proc = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "ops.cli", "report", str(path), "--out", str(out),
                    stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE, env=dict(os.environ))
                try:
                    _out, err = await asyncio.wait_for(proc.communicate(), REPORT_TIMEOUT_S)
                except (asyncio.TimeoutError, TimeoutError):
                    proc.kill()
                    raise web.HTTPServiceUnavailable(text=f"lab report {path.name} took over {REPORT_TIMEOUT_S:g} s") from None
                self.counts["reports"] += 1
                if proc.returncode != 0:
                    lines = err.decode(errors="replace").strip().splitlines() or ["no output"]
                    raise web.HTTPUnprocessableEntity(text=f"lab report {path.name} failed: {lines[-1]}")
        response = web.FileResponse(page, headers={"Content-Type": "text/html; charset=utf-8"})
        response.headers["Content-Security-Policy"] = REPORT_POLICY
        return response


async def _body(request: web.Request) -> dict:
    try:
        body = await request.json(loads=orjson.loads)
    except (orjson.JSONDecodeError, UnicodeDecodeError, ValueError):
        raise web.HTTPBadRequest(text="not JSON") from None
    if not isinstance(body, dict):
        raise web.HTTPBadRequest(text="send a JSON object")
    return body


def _json(doc: dict, status: int = 200) -> web.Response:
    return web.Response(body=orjson.dumps(doc), status=status, content_type="application/json")
