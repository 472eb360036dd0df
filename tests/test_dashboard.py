"""The dashboard in a real headless Chromium (Debian's), against `lowfc serve` and `lowfc sim` processes."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.net import free_port

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions"]

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (.ci/run installs it)")


def exe():
    return shutil.which("lowfc") or str(Path(sys.executable).with_name("lowfc"))


def _wait_http(url, proc, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
        if proc.poll() is not None:
            break
    raise AssertionError(f"{url} did not come up: {proc.stderr.read() if proc.stderr else ''}")


@pytest.fixture()
def stack(tmp_path):
    zport, aport = free_port(), free_port()
    env = {**os.environ, "LOWFC_INSTRUMENT": "dash", "LOWFC_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
           "LOWFC_API_PORT": str(aport), "LOWFC_STATE_FILE": str(tmp_path / "state.json"),
           "LOWFC_API_TOKEN": "tok", "LOWFC_OVERRIDES": "detector.photons_per_frame=1e8",
           "LOWFC_MODELS_DIR": str(tmp_path / "models")}
    procs = [subprocess.Popen([exe(), "serve"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)]
    base = f"http://127.0.0.1:{aport}"
    try:
        _wait_http(base + "/health", procs[0])
        procs.append(subprocess.Popen([exe(), "sim", "--instrument", "dash", "--rate", "20", "--rms", "0.4",
                                       "--connect", f"tcp/127.0.0.1:{zport}"],
                                      env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        yield base, procs, env
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def test_the_dashboard_shows_the_loop_and_steers_it(stack, tmp_path):
    from playwright.sync_api import sync_playwright

    base, procs, env = stack
    errors = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(base + "/")
            # frames and telemetry arrive through the SSE stream and are drawn
            page.wait_for_function("Number(document.body.dataset.frames || 0) >= 2", timeout=30_000)
            page.wait_for_function("document.getElementById('conn').dataset.ok === 'true'", timeout=10_000)
            assert page.inner_text("#v-algorithm") == "2f2f" and page.inner_text("#state") == "open"
            page.wait_for_function("document.getElementById('v-camera').textContent.startsWith('ok')", timeout=10_000)
            assert "last frame" in page.inner_text("#v-camera")  # the camera watchdog's view: state and frame age
            assert errors == [], errors  # the page loads and draws with no console error
            # a wrong token: the refusal is shown, the loop stays open
            page.fill("#token", "wrong")
            page.click("#btn-close")
            page.wait_for_function("document.body.dataset.refused === '403'", timeout=10_000)
            assert "refused" in page.inner_text("#refusal") and "403" in page.inner_text("#refusal")
            assert httpx.get(base + "/status").json()["state"] == "open"
            # the right token closes the loop: GET /status says so, the residual plot fills
            page.fill("#token", "tok")
            page.click("#btn-close")
            page.wait_for_function("document.body.dataset.state === 'closed'", timeout=10_000)
            assert httpx.get(base + "/status").json()["state"] == "closed"
            t0 = int(page.evaluate("Number(document.body.dataset.telemetry || 0)"))
            page.wait_for_function(f"Number(document.body.dataset.telemetry || 0) >= {t0 + 10}", timeout=30_000)
            page.wait_for_function("document.getElementById('v-residual').textContent.includes('rad')", timeout=10_000)
            drawn = page.evaluate("""() => {
                const cv = document.getElementById('residual');  // the newest point at the right edge
                const c = cv.getContext('2d').getImageData(0, 0, cv.width, cv.height).data;
                let curve = 0;  // pixels of the curve's colour (#5fb3ff), not the grey floor line or the labels
                for (let i = 0; i < c.length; i += 4) if (c[i + 2] > 200 && c[i] < 150 && c[i + 1] > 120) curve++;
                return curve; }""")
            assert drawn > 20  # the residual curve is on the canvas
            frame_px = page.evaluate("""() => {
                const c = document.getElementById('frame').getContext('2d').getImageData(0, 0, 320, 320).data;
                const seen = new Set(); for (let i = 0; i < c.length; i += 4 * 97) seen.add(c[i] * 65536 + c[i + 1] * 256 + c[i + 2]);
                return seen.size; }""")
            assert frame_px > 5  # an image, not a blank canvas
            # the controls show the values the service runs, set elsewhere (REST), not the page's defaults
            auth = {"Authorization": "Bearer tok"}
            assert httpx.put(base + "/gains", json={"gain": 0.35, "leak": 0.995}, headers=auth).status_code == 200
            page.wait_for_function("document.getElementById('gain').value === '0.35' && "
                                   "document.getElementById('leak').value === '0.995'", timeout=10_000)
            page.fill("#gain", "0.3")
            page.click("#btn-gains")
            page.wait_for_function("document.getElementById('v-gains').textContent.startsWith('0.3')", timeout=10_000)
            assert httpx.get(base + "/status").json()["gain"] == 0.3
            page.click("#btn-open")
            page.wait_for_function("document.body.dataset.state === 'open'", timeout=10_000)
            page.wait_for_function("document.getElementById('v-opened').textContent.startsWith('operator')",
                                   timeout=10_000)  # why the loop last opened
            assert page.input_value("#leak") == "0.995"  # a gain sent keeps the leak (PUT /gains with both)
            page.fill("#frames-per-estimate", "4")
            page.click("#btn-averaging")
            page.wait_for_function("document.getElementById('v-averaging').textContent.startsWith('4')", timeout=10_000)
            assert httpx.get(base + "/status").json()["frames_per_estimate"] == 4
            assert page.locator("#events li").count() >= 2
            page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
            shot = os.environ.get("LOWFC_DASHBOARD_SCREENSHOT")
            if shot:
                page.screenshot(path=shot, full_page=True)
            # a page opened later draws what happened before it from GET /telemetry/history, against time
            hist = httpx.get(base + "/telemetry/history").json()["points"]
            assert len(hist) > 20 and all(b["t_ns"] - a["t_ns"] >= 1e8 for a, b in zip(hist, hist[1:]))
            assert any(p["residual_rms_rad"] is not None for p in hist)
            late = browser.new_page(viewport={"width": 1400, "height": 1100})
            late.goto(base + "/")
            late.wait_for_function("Number(document.body.dataset.history || 0) > 20", timeout=20_000)
            first_ms, span_s = late.evaluate("[hist.t[0], (hist.t[hist.t.length - 1] - hist.t[0]) / 1000]")
            assert first_ms <= hist[0]["t_ns"] / 1e6 + 200 and span_s > 2, (first_ms, span_s)  # from before it opened
            late.close()
            # the service goes away with the page open: it still stops promptly, and the page says so
            serve = procs[0]
            serve.terminate()
            serve.wait(timeout=15)
            page.wait_for_function("document.getElementById('conn').dataset.ok === 'false'", timeout=15_000)
            # ... and when it comes back on the same address, the page reconnects by itself
            procs[0] = subprocess.Popen([exe(), "serve"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.PIPE, text=True)
            _wait_http(base + "/health", procs[0])
            page.wait_for_function("document.getElementById('conn').dataset.ok === 'true'", timeout=30_000)
            n = int(page.evaluate("Number(document.body.dataset.frames || 0)"))
            page.wait_for_function(f"Number(document.body.dataset.frames || 0) > {n}", timeout=30_000)
        finally:
            browser.close()
    # after load, the only console messages are Chromium's notes of the refused (403) request we made
    # and of the requests that found the service gone at the end
    assert all("status of 403" in e or "ERR_CONNECTION_REFUSED" in e or "ERR_INCOMPLETE_CHUNKED" in e
               or "EventSource" in e for e in errors), errors


def test_the_api_docs_render_offline_and_declare_the_bearer_scheme(stack):
    """/docs with every request off this machine refused (an observatory network without internet)."""
    from playwright.sync_api import sync_playwright

    base, _, _ = stack
    outside = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            page = browser.new_page()

            def local_only(route):
                if route.request.url.startswith(base):
                    route.continue_()
                else:
                    outside.append(route.request.url)
                    route.abort()

            page.route("**/*", local_only)
            page.goto(base + "/docs")
            page.wait_for_selector(".swagger-ui .info .title", timeout=20_000)
            assert "lowfc control plane" in page.inner_text(".swagger-ui .info .title")
            page.wait_for_selector(".opblock-summary-path[data-path='/gains']", timeout=10_000)
            assert page.locator("button.authorize").count() == 1  # the bearer scheme: an Authorize button
        finally:
            browser.close()
    assert outside == [], outside
    doc = httpx.get(base + "/openapi.json").json()
    assert doc["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer", "description": doc["components"]["securitySchemes"]["bearer"]["description"]}
    assert doc["paths"]["/gains"]["put"]["security"] == [{"bearer": []}] and "security" not in doc["paths"]["/status"]["get"]
