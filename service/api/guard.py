"""The control plane's front door: a pure ASGI middleware, and uvicorn's h11 protocol with a header deadline.

``RequestGuard`` runs before FastAPI sees a request and answers refusals itself, with a JSON
``{"detail": ...}`` body and ``Connection: close``. In this order:

0. Headers (with the path) over ``H11_MAX_HEADER_BYTES``: 431 (h11's own limit only holds for
   headers that arrive in pieces; a large block in one read is parsed whole).
1. ``Host`` (every method): one header naming an allowed host (``allowed_hosts``), else 400.
   This is what defeats DNS rebinding: a page on an attacker's name resolved to 127.0.0.1 still
   sends that name as its Host.
2. Mutating methods (everything but GET, HEAD, OPTIONS):
   a. an ``Origin`` (or, without one, a ``Referer``) that is present and names a host that is not
      allowed (``Origin: null`` included): 403 (cross-site request forgery);
   b. no token configured and a client that is not on loopback: 403 (a token is required off
      loopback);
   c. a token configured: ``Authorization: Bearer <token>``, 401 without, 403 wrong, checked here
      before any body is read (the routes check it again);
   d. a body (or a declared ``Content-Type``) that is not ``application/json``: 415, so that a
      cross-site "simple" request (text/plain, form, multipart, or no type at all) never
      changes state.
3. ``Content-Length`` above ``api_max_body_bytes``: 413 at once, nothing read (no ``100
   Continue`` is sent either).
4. A body is read whole here, within ``api_body_timeout_s`` of the first read and never past
   ``api_max_body_bytes`` (a chunked body is counted as it streams): 408 or 413, and the
   connection closed. The application is then handed the body from memory (at most the limit),
   and the server's own ``receive`` afterwards (disconnects).

Requests without a body (every GET, the SSE stream included) go through untouched.

``guarded_h11_protocol(seconds)`` is uvicorn's ``H11Protocol`` with one more timer: a connection
whose request line and headers have not all arrived within ``seconds`` of its opening (or of the
first byte of its next request, on a kept-alive connection) gets a 408 and is closed. Uvicorn's
own timer (keep-alive) only starts after a first response, so without this a client that sends
a header a minute holds its connection forever.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import secrets
import socket
from urllib.parse import urlsplit

__all__ = ["RequestGuard", "allowed_hosts", "bearer_refusal", "guarded_h11_protocol", "is_loopback_host",
           "H11_MAX_HEADER_BYTES"]

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("", "0.0.0.0", "::", "*")
H11_MAX_HEADER_BYTES = 16 * 1024  # request line and headers, what h11 buffers before it gives up (400)


def _host_name(authority: str) -> str:
    """The host of a Host header value or a configured name: lower case, no port, no brackets, no final dot."""
    a = authority.strip().lower()
    if a.startswith("["):  # [v6]:port
        end = a.find("]")
        a = a[1:end] if end > 0 else a[1:]
    elif a.count(":") == 1:  # name:port (a bare v6 address has several colons)
        a = a.split(":", 1)[0]
    return a.rstrip(".")


def _loopback_ip(text: str) -> bool:
    try:
        ip = ipaddress.ip_address(text.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def is_loopback_host(host: str) -> bool:
    """True for a bind address that only this machine reaches: ``localhost`` or a loopback address."""
    h = _host_name(host)
    return h == "localhost" or _loopback_ip(h)


def allowed_hosts(api_host: str, extra=()) -> frozenset[str] | None:
    """The host names the control plane answers to (None: any, where ``extra`` holds ``*``): the
    loopback names, the bound host (unless a wildcard), this machine's hostname and FQDN, and ``extra``."""
    names = set(LOOPBACK_NAMES)
    if _host_name(api_host) not in WILDCARD_HOSTS:
        names.add(_host_name(api_host))
    for name in (socket.gethostname, socket.getfqdn):
        try:
            names.add(_host_name(name()))
        except OSError:
            pass
    for h in extra:
        if h.strip() == "*":
            return None
        names.add(_host_name(h))
    names.discard("")
    return frozenset(names)


def bearer_refusal(token: str | None, authorization: str | None) -> tuple[int, str] | None:
    """(status, reason) when ``authorization`` does not carry ``token`` (None: accepted, or no token configured)."""
    if not token:
        return None
    if authorization is None or not authorization.startswith("Bearer "):
        return 401, "this control plane needs 'Authorization: Bearer <token>' on mutating requests"
    if not secrets.compare_digest(authorization[7:].encode(), token.encode()):
        return 403, "the bearer token is not the configured one"
    return None


class _Refused(Exception):
    def __init__(self, status: int, detail: str, headers=()):
        super().__init__(detail)
        self.status, self.detail, self.headers = status, detail, list(headers)


async def _answer(send, status: int, detail: str, headers=()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": body, "more_body": False})


class RequestGuard:
    """Pure ASGI middleware: the checks of this module's docstring, in its order, before the application."""

    def __init__(self, app, settings):
        self.app = app
        self.settings = settings
        self.hosts = allowed_hosts(settings.api_host, settings.api_allowed_hosts)

    def _host_allowed(self, host: str | None, scope) -> bool:
        if self.hosts is None:
            return True
        if not host:
            return False
        server = scope.get("server")
        # the address the connection reached (a literal IP under uvicorn) is never a rebinding name
        return host in self.hosts or (server is not None and server[0] is not None and host == _host_name(str(server[0])))

    def _check(self, scope, headers: dict[bytes, list[bytes]]) -> int | None:
        """Raise _Refused for a request to refuse; else the body's declared length (None: chunked or none)."""
        s = self.settings
        size = len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"")
        size += sum(len(k) + len(v) + 4 for k, vs in headers.items() for v in vs)
        if size > H11_MAX_HEADER_BYTES:
            raise _Refused(431, f"the request line and headers are over {H11_MAX_HEADER_BYTES} bytes")
        hosts = headers.get(b"host", [])
        if len(hosts) > 1:
            raise _Refused(400, "more than one Host header")
        if hosts:  # HTTP/1.0 may omit it; browsers never do
            host = _host_name(hosts[0].decode("latin-1"))
            if not self._host_allowed(host, scope):
                raise _Refused(400, f"Host {host!r} is not one this control plane answers to; add it to "
                                    "LOWFC_API_ALLOWED_HOSTS (api_allowed_hosts) if it is this service's name")
        lengths = headers.get(b"content-length", [])
        chunked = any(b"chunked" in v.lower() for v in headers.get(b"transfer-encoding", []))
        try:
            length = int(lengths[0]) if lengths else None
        except ValueError:
            raise _Refused(400, "Content-Length is not a number") from None
        if len(set(lengths)) > 1 or (length is not None and length < 0):
            raise _Refused(400, "conflicting or negative Content-Length")
        has_body = chunked or bool(length)

        if scope["method"] not in SAFE_METHODS:
            for name in (b"origin", b"referer"):
                if name in headers:
                    value = headers[name][0].decode("latin-1")
                    try:
                        site = urlsplit(value).hostname
                    except ValueError:
                        site = None
                    if site is None or not self._host_allowed(_host_name(site), scope):
                        raise _Refused(403, f"cross-site request refused: {name.decode().capitalize()} {value!r} "
                                            "is not an allowed host (LOWFC_API_ALLOWED_HOSTS)")
                    break  # the Origin, when there is one, decides; the Referer only without it
            client = scope.get("client")
            if not s.api_token and client is not None and not _loopback_ip(str(client[0])):
                raise _Refused(403, "no token is configured, so this control plane takes changes from loopback only: "
                                    "set LOWFC_API_TOKEN to control it from another machine")
            auth = headers.get(b"authorization")
            refusal = bearer_refusal(s.api_token, auth[0].decode("latin-1") if auth else None)
            if refusal is not None:
                raise _Refused(*refusal, headers=[(b"www-authenticate", b"Bearer")] if refusal[0] == 401 else ())
            types = headers.get(b"content-type")
            if has_body or types:
                media = types[0].decode("latin-1").split(";", 1)[0].strip().lower() if types else ""
                if media != "application/json":
                    raise _Refused(415, f"a mutating request's body is JSON, with Content-Type: application/json "
                                        f"(got {media or 'none'!r})")
        if length is not None and length > s.api_max_body_bytes:
            raise _Refused(413, f"the request body ({length} bytes) is over the limit of {s.api_max_body_bytes} bytes "
                                "(LOWFC_API_MAX_BODY_BYTES)")
        return -1 if chunked else (length or 0)

    async def _read_body(self, receive) -> bytes | None:
        """The whole body, within the time and size limits (None: the client went away)."""
        s = self.settings
        loop = asyncio.get_running_loop()
        deadline = loop.time() + s.api_body_timeout_s
        chunks, size = [], 0
        while True:
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except asyncio.TimeoutError:
                raise _Refused(408, f"the request body did not arrive within {s.api_body_timeout_s:g} s "
                                    "(LOWFC_API_BODY_TIMEOUT_S)") from None
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > s.api_max_body_bytes:
                raise _Refused(413, f"the request body is over the limit of {s.api_max_body_bytes} bytes "
                                    "(LOWFC_API_MAX_BODY_BYTES)")
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers: dict[bytes, list[bytes]] = {}
        for k, v in scope["headers"]:
            headers.setdefault(k.lower(), []).append(v)
        try:
            length = self._check(scope, headers)
            if length == 0:
                return await self.app(scope, receive, send)
            body = await self._read_body(receive)
        except _Refused as r:
            return await _answer(send, r.status, r.detail, r.headers)
        if body is None:
            return None
        replayed = False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)


def guarded_h11_protocol(header_timeout_s: float):
    """A subclass of uvicorn's H11Protocol (pass it as ``http=``) that closes a connection whose request
    line and headers take longer than ``header_timeout_s`` (with a 408 written first)."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    body = json.dumps({"detail": f"the request line and headers did not arrive within {header_timeout_s:g} s "
                                 "(LOWFC_API_HEADER_TIMEOUT_S)"}).encode()
    answer = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
              b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body)

    class GuardedH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            # IDLE: no complete request line and headers yet (the first request, or the next one on a
            # kept-alive connection, whose first bytes just came): the deadline runs (from its first arming)
            if self.conn.their_state is h11.IDLE:
                self._arm_header_timer()
            else:
                self._disarm_header_timer()

        def connection_lost(self, exc) -> None:
            self._disarm_header_timer()
            super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(header_timeout_s, self._headers_too_slow)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_too_slow(self) -> None:
            self._header_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.write(answer)  # h11 cannot answer a request it has not seen: written raw
                self.transport.close()

    GuardedH11Protocol.__qualname__ = GuardedH11Protocol.__name__
    return GuardedH11Protocol
