"""The live view's HTTP server: the page, its assets, and Server-Sent Events.

Standard library only (``http.server.ThreadingHTTPServer``): one thread per connection,
which for a handful of browsers on loopback is plenty and adds no dependency. Routes:

* ``/`` and ``/static/<file>``: the page and its scripts, read from the package
  (``gateway/view/static``, shipped as package data: no CDN, gateways are often offline);
* ``/events``: an SSE stream of JSON frames (:meth:`ViewModel.frame_since`), pushed at
  most ``max_hz`` times a second: between two pushes every pose is coalesced into the
  newest, so a fast pose rate never queues up in the server or the browser;
* ``/api/state``: a JSON snapshot (counts per gateway, malformed samples, errors the page
  reported), for scripts and tests;
* ``POST /api/client-error``: the page reports its own JavaScript errors here.

:class:`ViewServer` also owns the Zenoh side: one session, the validating subscription
of :func:`gateway.client.subscribe` per ``--id``, and a thread fetching each gateway's
body from ``uwb/<id>/info`` (retried until it answers; again after a gateway restarts).
:meth:`ViewServer.close` stops everything and joins every thread it started.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import socket
import threading
import time
from collections.abc import Sequence
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

import orjson

from gateway.client import SampleError, Subscription, parse_info_body, subscribe
from gateway.errors import GatewayError
from gateway.view.model import ViewModel
from gateway.zenoh_io import info_key, open_session, zenoh_message

_log = logging.getLogger(__name__)

#: Content types of the shipped assets, by suffix.
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}

#: Seconds between two ``info`` attempts for a gateway that has not answered.
INFO_RETRY_S = 2.0
#: An SSE comment is sent after this many idle seconds, so proxies and the browser see
#: the connection alive and a closed tab is noticed (the write fails).
HEARTBEAT_S = 10.0
#: The largest request body accepted on ``/api/client-error``, bytes.
MAX_ERROR_BODY = 16384


class ViewError(GatewayError):
    """The view cannot start (address in use, bad address); the message says which."""


def parse_http_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) as (host, port); port 0 picks a free one.

    Raises:
        ViewError: not HOST:PORT or the port is not 0..65535.
    """
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ViewError(f"--http {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine reaches."""
    return host in ("localhost", "::1") or host.startswith("127.")


def asset(name: str) -> bytes:
    """A file of ``gateway/view/static`` (the package data).

    Raises:
        FileNotFoundError: no such asset (also for names with a path separator).
    """
    if "/" in name or "\\" in name or name.startswith("."):
        raise FileNotFoundError(name)
    return (resources.files("gateway.view") / "static" / name).read_bytes()


class _Server(ThreadingHTTPServer):
    # Connection threads are joined by server_close() (block_on_close), so close()
    # leaves none behind. SSE loops end on their own once ``stopping`` is set; a browser's
    # idle keep-alive or pre-connected socket would block its thread in a read, so close()
    # shuts every open connection down first (``drop_connections``).
    daemon_threads = False
    block_on_close = True
    view: ViewServer

    def __init__(self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler]
                 ) -> None:
        self._open: set[socket.socket] = set()
        self._open_lock = threading.Lock()
        super().__init__(address, handler)

    def finish_request(self, request: Any, client_address: Any) -> None:
        with self._open_lock:
            self._open.add(request)
        try:
            super().finish_request(request, client_address)
        finally:
            with self._open_lock:
                self._open.discard(request)

    def drop_connections(self) -> None:
        """Shut down every open connection (their threads then finish)."""
        with self._open_lock:
            for sock in self._open:
                with contextlib.suppress(OSError):  # already gone
                    sock.shutdown(socket.SHUT_RDWR)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        _log.debug("%s %s", self.address_string(), format % args)

    def _send(self, code: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _host_refused(self) -> bool:
        # DNS rebinding: a web page elsewhere could point its own name at 127.0.0.1 and
        # read the poses; on loopback only requests naming a loopback host are served.
        allowed = self.server.view.allowed_hosts
        if allowed is None or self.headers.get("Host", "").lower() in allowed:
            return False
        self._send(403, b"unexpected Host header\n", "text/plain; charset=utf-8")
        return True

    def do_GET(self) -> None:
        if self._host_refused():
            return
        path = self.path.split("?", 1)[0]
        view = self.server.view
        if path == "/events":
            view.stream(self)
            return
        if path == "/api/state":
            self._send(200, orjson.dumps(view.state()), "application/json")
            return
        name = "index.html" if path in ("/", "/index.html") else (
            path[len("/static/"):] if path.startswith("/static/") else "")
        try:
            body = asset(name)
        except (FileNotFoundError, IsADirectoryError):
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        suffix = name[name.rfind("."):]
        self._send(200, body, _TYPES.get(suffix, "application/octet-stream"),
                   cache=name != "index.html")

    def do_POST(self) -> None:
        if self._host_refused():
            return
        if self.path != "/api/client-error":
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        try:
            n = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            n = -1
        if not 0 <= n <= MAX_ERROR_BODY:
            self._send(413, b"too large\n", "text/plain; charset=utf-8")
            return
        text = self.rfile.read(n).decode("utf-8", "replace")
        self.server.view.model.note_client_error(text)
        _log.warning("the page reported: %s", text[:500])
        self._send(204, b"", "text/plain; charset=utf-8")


class ViewServer:
    """The live view: Zenoh subscription, info fetcher and HTTP server.

    Args:
        host, port: where the HTTP server listens (port 0: a free one, see ``url``).
        gateways: gateway ids or globs to subscribe to (``["*"]``: every gateway).
        zenoh_config: the ``zenoh.Config`` of the session to open.
        max_hz: the most frames a browser connection receives per second.

    Raises:
        ViewError: the address is in use or cannot be bound (the session is closed again).
        gateway.errors.ZenohError: the Zenoh session cannot be opened.
    """

    def __init__(self, host: str, port: int, gateways: Sequence[str], zenoh_config: Any,
                 *, max_hz: float = 30.0) -> None:
        self.model = ViewModel()
        self.max_hz = max_hz
        # The same id twice would deliver every sample twice (and count it twice).
        self.gateways = list(dict.fromkeys(gateways))
        self.stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        try:
            self.httpd = _Server((host, port), _Handler)
        except OSError as exc:
            what = ("is in use (another view? choose another with --http HOST:PORT)"
                    if exc.errno == errno.EADDRINUSE else f"cannot be bound: {exc.strerror}")
            raise ViewError(f"view: http://{host}:{port}/ {what}") from exc
        except (OverflowError, ValueError) as exc:
            raise ViewError(f"view: bad HTTP address {host}:{port}: {exc}") from exc
        self.httpd.view = self
        self.session: Any = None
        self.subscriptions: list[Subscription] = []
        try:
            self.session = open_session(zenoh_config, "view")
            for gid in self.gateways:
                self.subscriptions.append(subscribe(
                    gid, self.model.on_pose, on_status=self.model.on_status,
                    on_liveliness=self.model.on_liveliness, session=self.session))
        except Exception:
            self._close_zenoh()
            self.httpd.server_close()
            raise
        h, p = self.httpd.server_address[:2]
        self.host, self.port = str(h), int(p)
        #: Host headers served (None: any, when bound beyond loopback on purpose).
        self.allowed_hosts: frozenset[str] | None = frozenset(
            f"{name}:{self.port}" for name in
            ("localhost", "127.0.0.1", "[::1]", self.host, f"[{self.host}]")
        ) if is_loopback(self.host) else None

    @property
    def url(self) -> str:
        """The page's address."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> None:
        """Serve and fetch bodies in background threads (returns at once)."""
        for target, name in ((self.httpd.serve_forever, "view-http"),
                             (self._fetch_info, "view-info")):
            t = threading.Thread(target=target, name=name)
            t.start()
            self._threads.append(t)

    # --- Zenoh ------------------------------------------------------------------------------
    def _refresh_counts(self) -> None:
        malformed = sum(s.counts.malformed for s in self.subscriptions)
        last = next((s.counts.last_error for s in self.subscriptions if s.counts.last_error),
                    None)
        self.model.set_malformed(malformed, last)

    def _fetch_info(self) -> None:
        tried: dict[str, float] = {}
        while not self.stopping.wait(0.2):
            self._refresh_counts()
            now = time.monotonic()
            for gid in self.model.gateways_without_body():
                if now - tried.get(gid, -INFO_RETRY_S) < INFO_RETRY_S:
                    continue
                tried[gid] = now
                body, error = self.fetch_body(gid)
                if body is not None or error is not None:
                    self.model.set_body(gid, body, error)
                if body is not None:
                    _log.info("gateway %s: body %s (%d anchors, %d agents)", gid, body["name"],
                              len(body["anchors"]), len(body["agents"]))

    def fetch_body(self, gid: str, timeout_s: float = 2.0
                   ) -> tuple[dict[str, Any] | None, str | None]:
        """Ask ``uwb/<gid>/info`` for the body: (body, None), (None, why it is unusable),
        or (None, None) when nobody answered (retried later)."""
        try:
            replies = list(self.session.get(info_key(gid), timeout=timeout_s))
        except Exception as exc:  # a closing session during shutdown
            return None, f"info query failed: {zenoh_message(exc)}"
        error = None
        for r in replies:
            ok = getattr(r, "ok", None)
            if ok is None:
                error = "info query answered with an error"
                continue
            try:
                return parse_info_body(ok.payload.to_bytes()), None
            except SampleError as exc:
                error = str(exc)
        return None, error

    def _close_zenoh(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.subscriptions.clear()
        if self.session is not None:
            try:
                self.session.close()
            except Exception as exc:
                _log.debug("closing the session: %s", exc)
            self.session = None

    # --- HTTP -------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The ``/api/state`` document."""
        self._refresh_counts()
        return {"subscribed": self.gateways, "max_hz": self.max_hz, **self.model.snapshot()}

    def stream(self, h: _Handler) -> None:
        """Serve one ``/events`` connection until the browser leaves or the view stops."""
        h.send_response(HTTPStatus.OK)
        h.send_header("Content-Type", "text/event-stream")
        h.send_header("Cache-Control", "no-store")
        h.send_header("Connection", "close")  # the stream ends the connection
        h.end_headers()
        h.close_connection = True
        sent: dict[str, tuple[int, int, int, int]] = {}
        period = 1.0 / self.max_hz
        seen = -1
        last_write = time.monotonic()
        try:
            h.wfile.write(b"retry: 1000\n\n")
            h.wfile.flush()
            while not self.stopping.is_set():
                seen = self.model.wait(seen, min(HEARTBEAT_S, 0.5))
                frame = self.model.frame_since(sent)
                now = time.monotonic()
                if frame is not None:
                    h.wfile.write(b"data: " + orjson.dumps(frame) + b"\n\n")
                elif now - last_write >= HEARTBEAT_S:
                    h.wfile.write(b": alive\n\n")
                else:
                    continue
                h.wfile.flush()
                last_write = now
                # At most max_hz frames: whatever arrives meanwhile waits here and is
                # coalesced into the newest by the model.
                self.stopping.wait(period)
        except OSError:
            return  # the tab closed (or close() shut the connection down)

    def close(self) -> None:
        """Stop serving, end the SSE streams, close Zenoh; joins every thread."""
        self.stopping.set()
        if self._threads:
            self.httpd.shutdown()
        for t in self._threads:
            t.join()
        self._threads.clear()
        self.httpd.drop_connections()
        self.httpd.server_close()  # joins the connection threads
        self._close_zenoh()

    def __enter__(self) -> ViewServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
