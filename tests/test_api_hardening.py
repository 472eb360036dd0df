"""The REST control plane's front door against a real `lowfc serve` on loopback: body size and time,
slow headers, Host, Origin and Content-Type checks, model paths, OpenAPI's error responses.

One server for the module, with no token (the cross-site case of the security review), the
body timeout at 1.5 s and the header timeout at 2 s to keep the run short.
"""

import json
import select
import socket
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.safety import Serve, serve_env
from tests.test_service_processes import exe

ROOT = Path(__file__).resolve().parents[1]
BODY_TIMEOUT_S, HEADER_TIMEOUT_S, MAX_BODY = 1.5, 2.0, 65536


def _env(tmp: Path, **settings) -> dict:
    env = serve_env(tmp, "guard", **settings)
    env.pop("LOWFC_OVERRIDES")
    return env


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("guard")
    (tmp / "models").mkdir()
    s = Serve(_env(tmp, api_body_timeout_s=BODY_TIMEOUT_S, api_header_timeout_s=HEADER_TIMEOUT_S))
    yield {"base": s.base, "port": int(s.env["LOWFC_API_PORT"]), "pid": s.proc.pid, "tmp": tmp}
    s.stop()


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _connect(server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server["port"]), timeout=10)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _head(server, method, path, **headers) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{server['port']}"]
    lines += [f"{k.replace('_', '-')}: {v}" for k, v in headers.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _response(s: socket.socket, timeout: float = 10.0) -> tuple[int, dict, bytes]:
    """(status, headers, body) of one response read from the socket (Content-Length framed)."""
    s.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        assert chunk, f"connection closed before a response: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    while len(body) < int(headers.get("content-length", 0)):
        chunk = s.recv(65536)
        if not chunk:
            break
        body += chunk
    return int(lines[0].split()[1]), headers, body


def _closed(s: socket.socket, timeout: float) -> bool:
    """True when the server closes the connection within ``timeout`` (after any response bytes)."""
    s.settimeout(timeout)
    try:
        while s.recv(65536):
            pass
        return True
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def _status(server) -> dict:
    return httpx.get(server["base"] + "/status").json()


def test_a_100_mb_body_is_refused_from_its_content_length_before_any_of_it_is_sent(server):
    rss0 = _rss_kib(server["pid"])
    results = []

    def attempt():
        with _connect(server) as s:
            t0 = time.perf_counter()
            s.sendall(_head(server, "PUT", "/loop", Content_Type="application/json", Content_Length=100 * 2 ** 20,
                            Expect="100-continue"))
            code, headers, body = _response(s)  # not one byte of the body sent (and no 100 Continue asked it)
            results.append((code, headers, json.loads(body), time.perf_counter() - t0, _closed(s, 5)))

    threads = [threading.Thread(target=attempt) for _ in range(4)]  # four at once, as in the review
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    rss1 = _rss_kib(server["pid"])
    print(f"\n100 MB Content-Length x4: RSS {rss0 / 1024:.1f} -> {rss1 / 1024:.1f} MiB; answered in "
          f"{max(r[3] for r in results) * 1e3:.1f} ms")
    assert len(results) == 4
    for code, headers, doc, dt, closed in results:
        assert code == 413 and str(MAX_BODY) in doc["detail"] and "LOWFC_API_MAX_BODY_BYTES" in doc["detail"]
        assert headers["connection"] == "close" and closed and dt < 2
    assert rss1 - rss0 < 4 * 1024, (rss0, rss1)
    assert _status(server)["state"] == "open"


def test_a_chunked_body_over_the_limit_is_cut_at_the_limit(server):
    with _connect(server) as s:
        s.sendall(_head(server, "PUT", "/loop", Content_Type="application/json", Transfer_Encoding="chunked"))
        chunk = b"2000\r\n" + b" " * 0x2000 + b"\r\n"  # 8 KiB of JSON whitespace a chunk
        sent = 0
        while sent < 4 * MAX_BODY and not select.select([s], [], [], 0.02)[0]:
            s.sendall(chunk)
            sent += 0x2000
        code, _, body = _response(s)
        assert code == 413 and str(MAX_BODY) in json.loads(body)["detail"]
        assert MAX_BODY < sent <= MAX_BODY + 8 * 0x2000, sent
    # a chunked body under the limit reaches the route whole
    r = httpx.put(server["base"] + "/loop", content=iter([b'{"state":', b' "paused"}']),
                  headers={"Content-Type": "application/json"})
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert httpx.put(server["base"] + "/loop", json={"state": "open"}).json()["state"] == "open"


def test_a_body_that_never_arrives_gets_408_after_the_body_timeout(server):
    with _connect(server) as s:
        s.sendall(_head(server, "PUT", "/loop", Content_Type="application/json", Content_Length=20) + b'{"sta')
        t0 = time.perf_counter()
        code, headers, body = _response(s, timeout=BODY_TIMEOUT_S + 5)
        dt = time.perf_counter() - t0
        assert _closed(s, 2)
    print(f"\nbody timeout {BODY_TIMEOUT_S} s: 408 after {dt:.2f} s")
    assert code == 408 and "LOWFC_API_BODY_TIMEOUT_S" in json.loads(body)["detail"]
    assert BODY_TIMEOUT_S * 0.9 < dt < BODY_TIMEOUT_S + 1.0 and headers["connection"] == "close"


def test_slow_headers_are_cut_after_the_header_timeout(server):
    with _connect(server) as s:
        t0 = time.perf_counter()
        dt = None
        for b in _head(server, "GET", "/health", X_Slow="1" * 40):  # a byte every 0.1 s: 10 s in all
            try:
                s.sendall(bytes([b]))
            except (BrokenPipeError, ConnectionResetError):
                break
            if select.select([s], [], [], 0.1)[0]:
                break
        code, _, body = _response(s, timeout=HEADER_TIMEOUT_S + 3)
        dt = time.perf_counter() - t0
        assert _closed(s, 2)
    print(f"\nheader timeout {HEADER_TIMEOUT_S} s: cut after {dt:.2f} s")
    assert code == 408 and "LOWFC_API_HEADER_TIMEOUT_S" in json.loads(body)["detail"]
    assert HEADER_TIMEOUT_S * 0.9 < dt < HEADER_TIMEOUT_S + 1.0
    with _connect(server) as s:  # the next request of a kept-alive connection has the same deadline
        s.sendall(_head(server, "GET", "/health"))
        assert _response(s)[0] == 200
        s.sendall(b"GET /health HTTP/1.1\r\nHost: 127")
        t0 = time.perf_counter()
        assert _response(s, timeout=HEADER_TIMEOUT_S + 3)[0] == 408
        assert time.perf_counter() - t0 < HEADER_TIMEOUT_S + 1.0
    with _connect(server) as s:  # a header block over 16 KiB, whole in one write
        s.sendall(_head(server, "GET", "/health", X_Big="a" * 20000))
        assert _response(s)[0] == 431


def test_a_cross_site_simple_post_cannot_reset_the_loop(server):
    before = _status(server)["commands_out"]
    url = server["base"] + "/loop/reset"
    evil = {"Origin": "http://evil.example"}
    r = httpx.post(url, content=b"{}", headers={**evil, "Content-Type": "text/plain"})
    assert r.status_code == 403 and "evil.example" in r.json()["detail"]
    r = httpx.post(url, content=b"{}", headers={"Referer": "http://evil.example/page", "Content-Type": "text/plain"})
    assert r.status_code == 403
    for ct in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", None):
        r = httpx.post(url, content=b"x=1", headers={"Content-Type": ct} if ct else {})
        assert r.status_code == 415 and "application/json" in r.json()["detail"], (ct, r.text)
    r = httpx.post(url, content=b"", headers={"Content-Type": "text/plain"})  # an empty form
    assert r.status_code == 415
    assert _status(server)["commands_out"] == before  # nothing changed
    same = {"Origin": server["base"], "Content-Type": "application/json"}  # what the dashboard's fetch sends
    assert httpx.post(url, headers=same).status_code == 200
    assert _status(server)["commands_out"] == before + 1


def test_a_foreign_origin_cannot_close_the_loop_and_a_foreign_host_is_refused(server):
    url = server["base"] + "/loop"
    for h in ({"Origin": "http://evil.example"}, {"Origin": "null"}, {"Referer": "https://evil.example/x"}):
        r = httpx.put(url, json={"state": "closed"}, headers=h)
        assert r.status_code == 403 and "cross-site" in r.json()["detail"], h
    assert _status(server)["state"] == "open"
    r = httpx.get(server["base"] + "/status", headers={"Host": "rebind.evil.example"})
    assert r.status_code == 400 and "LOWFC_API_ALLOWED_HOSTS" in r.json()["detail"]
    r = httpx.put(url, json={"state": "closed"}, headers={"Host": f"attacker.example:{server['port']}"})
    assert r.status_code == 400 and _status(server)["state"] == "open"
    for host in ("localhost", f"localhost:{server['port']}", f"127.0.0.1:{server['port']}", socket.gethostname()):
        assert httpx.get(server["base"] + "/health", headers={"Host": host}).status_code == 200, host
    # the telemetry stream goes through the guard untouched
    with httpx.stream("GET", server["base"] + "/telemetry/stream", timeout=10) as r:
        lines = r.iter_lines()
        assert r.status_code == 200 and next(lines) == "event: status"


def test_odd_model_names_get_422_and_symlinks_out_of_the_models_directory_are_refused(server):
    base = server["base"]
    r = httpx.post(base + "/models/load", json={"name": "m" * 5000})
    assert r.status_code == 422 and any("name" in e["loc"] for e in r.json()["detail"])
    r = httpx.put(base + "/estimator", json={"algorithm": "td", "model": "m" * 5000})
    assert r.status_code == 422
    tmp = server["tmp"]
    outside = tmp / "outside"
    outside.mkdir(exist_ok=True)
    (outside / "card.json").write_text(json.dumps({"format": "lowfc-td-model/1"}))
    models = tmp / "models"
    (models / "escape").symlink_to(outside, target_is_directory=True)
    (models / "inner").mkdir()
    (models / "inner" / "card.json").symlink_to(outside / "card.json")
    st0 = _status(server)
    for name in ("escape", "inner"):
        for r in (httpx.post(base + "/models/load", json={"name": name}),
                  httpx.put(base + "/estimator", json={"algorithm": "td", "model": name})):
            assert r.status_code == 409 and "outside" in r.json()["detail"] and "unchanged" in r.json()["detail"], r.text
    listed = {m["name"]: m for m in httpx.get(base + "/models").json()["models"]}
    assert set(listed) == {"escape", "inner"} and all("outside" in m["error"] for m in listed.values())
    st1 = _status(server)
    assert (st1["algorithm"], st1["model"]) == (st0["algorithm"], st0["model"])


def test_serve_refuses_a_non_loopback_address_without_a_token(tmp_path):
    env = _env(tmp_path, api_host="0.0.0.0")
    res = subprocess.run([exe(), "serve"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "LOWFC_API_TOKEN" in lines[0] and "Traceback" not in res.stderr


def _valid(doc, schema: dict, spec: dict) -> bool:
    """``doc`` against the subset of JSON Schema that FastAPI writes ($ref, anyOf, object, array, scalars)."""
    if "$ref" in schema:
        return _valid(doc, spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]], spec)
    if "anyOf" in schema:
        return any(_valid(doc, s, spec) for s in schema["anyOf"])
    kind = schema.get("type")
    if kind == "object":
        return (isinstance(doc, dict) and all(k in doc for k in schema.get("required", []))
                and all(_valid(doc[k], s, spec) for k, s in schema.get("properties", {}).items() if k in doc))
    if kind == "array":
        return isinstance(doc, list) and all(_valid(d, schema.get("items", {}), spec) for d in doc)
    checks = {"string": lambda d: isinstance(d, str), "integer": lambda d: isinstance(d, int) and not isinstance(d, bool),
              "number": lambda d: isinstance(d, (int, float)), "boolean": lambda d: isinstance(d, bool),
              None: lambda d: True}
    return checks.get(kind, lambda d: True)(doc)


def test_openapi_documents_the_error_responses_and_the_bodies_match_them(server):
    base = server["base"]
    spec = httpx.get(base + "/openapi.json").json()
    for path, method in (("/models/load", "post"), ("/estimator", "put")):
        responses = spec["paths"][path][method]["responses"]
        for code in ("400", "401", "403", "404", "408", "409", "413", "415", "422"):
            assert "schema" in responses[code]["content"]["application/json"], (path, code)
    for path, method in (("/loop", "put"), ("/gains", "put"), ("/averaging", "put"), ("/loop/reset", "post")):
        assert {"401", "403", "413", "415"} <= set(spec["paths"][path][method]["responses"]), path
    assert "400" in spec["paths"]["/status"]["get"]["responses"]

    def schema(path, method, code):
        return spec["paths"][path][method]["responses"][code]["content"]["application/json"]["schema"]

    r = httpx.put(base + "/estimator", json={"algorithm": "2f2f", "model": "any"})
    doc = r.json()
    assert r.status_code == 422 and "'td' or 'hybrid'" in doc["detail"][0]["msg"]
    assert _valid(doc, schema("/estimator", "put", "422"), spec), doc
    assert not _valid({"detail": "a string"}, schema("/estimator", "put", "422"), spec)  # the old body
    r = httpx.post(base + "/models/load", json={"name": "missing"})
    assert r.status_code == 404 and _valid(r.json(), schema("/models/load", "post", "404"), spec)
    r = httpx.put(base + "/estimator", json={"algorithm": "ff"})
    assert r.status_code == 409 and _valid(r.json(), schema("/estimator", "put", "409"), spec)
    r = httpx.put(base + "/loop", content=b"x" * (MAX_BODY + 1), headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and _valid(r.json(), schema("/loop", "put", "413"), spec)


def test_the_guard_refuses_changes_from_off_loopback_without_a_token_and_checks_the_token_first():
    """The middleware alone, in-process: client addresses a loopback test server cannot have."""
    import asyncio

    from lowfc.api.guard import RequestGuard
    from lowfc.config import Settings

    seen = []

    async def app(scope, receive, send):
        seen.append((await receive())["body"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    def call(settings, client, headers, body=b"{}"):
        out = []

        async def receive():
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message):
            out.append(message)

        hs = [(b"host", b"10.0.0.5:8000"), (b"content-type", b"application/json"),
              (b"content-length", str(len(body)).encode()), *headers]
        scope = {"type": "http", "method": "PUT", "path": "/loop", "headers": hs, "client": (client, 40000),
                 "server": ("10.0.0.5", 8000)}
        asyncio.run(RequestGuard(app, settings)(scope, receive, send))
        return out[0]["status"], json.loads(out[1]["body"]) if out[0]["status"] != 200 else None

    open_ = Settings(api_host="0.0.0.0")
    code, doc = call(open_, "10.0.0.9", [])
    assert code == 403 and "LOWFC_API_TOKEN" in doc["detail"]
    assert call(open_, "127.0.0.1", [])[0] == 200 and call(open_, "::ffff:127.0.0.1", [])[0] == 200
    tok = Settings(api_host="0.0.0.0", api_token="t0k")
    assert call(tok, "10.0.0.9", [])[0] == 401
    assert call(tok, "10.0.0.9", [(b"authorization", b"Bearer nope")])[0] == 403
    assert call(tok, "10.0.0.9", [(b"authorization", b"Bearer t0k")])[0] == 200
    assert seen == [b"{}"] * 3  # the body reached the application whole, only when accepted
    named = Settings(api_allowed_hosts="lowfc.example.org, ")
    assert named.api_allowed_hosts == ["lowfc.example.org"]
    assert call(named, "127.0.0.1", [(b"origin", b"https://lowfc.example.org")])[0] == 200
    assert call(named, "127.0.0.1", [(b"origin", b"https://evil.example.org")])[0] == 403
    defaults = Settings()
    assert (defaults.api_max_body_bytes, defaults.api_body_timeout_s, defaults.api_header_timeout_s) == (65536, 5, 10)
