"""The live view (/ui, service/live.py) in a real headless Chromium, driven over the Chrome
DevTools protocol, against a real server (REST, behind an API key) with sessions stepping:
the page lists the sessions, pages the table, shows thumbnails, and a value changes live
without reloading. The screenshot it takes is docs/live-view.png's source
(LIVE_VIEW_SCREENSHOT=path copies it there)."""
import base64
import json
import os
import shutil
import subprocess
import threading
import time

import httpx
import pytest

from service_helpers import arrays
from sim.client import Client, Frame
from test_sim_client import servers

websocket = pytest.importorskip("websocket", reason="websocket-client (test extra) missing")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
KEY = "live-view-key"


def _frames(n: int = 4) -> list[Frame]:
    out = []
    for t in range(n):
        cams, pts = arrays(t)
        out.append(Frame(cameras=cams, lidar=pts, speed=3.0))
    return out


class Fleet:
    """`n` sessions stepping round robin in a thread until stopped."""

    def __init__(self, url: str, n: int):
        self.client = Client(url, api_key=KEY)
        self.ids = [self.client.create_session("Turn left at the next intersection.",
                                               vehicle_id=f"car-{i:02d}").session_id
                    for i in range(n)]
        self.client.add_notice(self.ids[0], "Please watch out for the bicycle up ahead.")
        self.frames = _frames()
        self.index = {s: -1 for s in self.ids}
        self.stop = threading.Event()
        self.errors: list[Exception] = []
        self.thread = threading.Thread(target=self.run, daemon=True)

    def step_all(self) -> None:
        for s in self.ids:
            self.index[s] += 1
            i = self.index[s]
            self.client.step(s, i, self.frames[i % len(self.frames)])

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.step_all()
                time.sleep(0.05)
        except Exception as e:          # noqa: BLE001 (reported by the test)
            self.errors.append(e)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(10)
        self.client.close()


class Browser:
    """Headless Chromium with one page, over the DevTools protocol."""

    def __init__(self, tmp_path, url: str):
        self.profile = tmp_path / "profile"
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu",
             "--disable-dev-shm-usage", "--no-first-run", "--remote-debugging-port=0",
             "--remote-allow-origins=*", f"--user-data-dir={self.profile}",
             "--window-size=1500,1000", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        t0 = time.monotonic()
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            assert self.proc.poll() is None, "chromium exited"
            assert time.monotonic() - t0 < 30, "chromium did not open its DevTools port"
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        t0 = time.monotonic()
        while True:
            pages = [t for t in httpx.get(f"http://127.0.0.1:{port}/json/list").json()
                     if t["type"] == "page"]
            if pages:
                break
            assert time.monotonic() - t0 < 10, "no page target"
            time.sleep(0.1)
        self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=30,
                                              suppress_origin=True)
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                assert "error" not in msg, msg
                return msg["result"]

    def js(self, expression: str, raise_errors: bool = True):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                      awaitPromise=True)
        if "exceptionDetails" in r:
            assert not raise_errors, r
            return None
        return r["result"].get("value")

    def wait(self, expression: str, timeout: float = 30.0, what: str = ""):
        t0 = time.monotonic()
        while True:
            v = self.js(expression, raise_errors=False)     # (the page may still be loading)
            if v:
                return v
            assert time.monotonic() - t0 < timeout, f"timed out waiting for {what or expression}"
            time.sleep(0.2)

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


ROWS = """[...document.querySelectorAll('#rows tr')].map(tr => ({
  key: tr.dataset.key, vehicle: tr.querySelector('.vehicle b').textContent,
  frame: +tr.querySelector('.frame').textContent,
  instruction: tr.querySelector('.instruction').textContent,
  kept: tr.querySelector('.kept').textContent, latency: tr.querySelector('.latency').textContent,
  thumb: tr.querySelector('img').naturalWidth}))"""


def test_live_endpoints_are_behind_the_key_and_publish_no_session_ids():
    with servers(api_key=KEY) as srv:
        fleet = Fleet(srv.rest, 2)
        assert httpx.get(srv.rest + "/ui").status_code == 200           # the page is static
        for path in ("/v1/live/sessions", "/v1/live/stream"):
            assert httpx.get(srv.rest + path).status_code == 401
        h = {"authorization": f"Bearer {KEY}"}
        assert httpx.get(srv.rest + "/v1/live/sessions", headers=h).json()["total"] == 0
        fleet.step_all()                  # (watched now: the front images are kept)
        snap = httpx.get(srv.rest + "/v1/live/sessions", headers=h).json()
        assert [s["vehicle_id"] for s in snap["sessions"]] == ["car-00", "car-01"]
        assert snap["sessions"][0]["notices"] == ["Please watch out for the bicycle up ahead."]
        assert not any(sid in json.dumps(snap) for sid in fleet.ids)
        key = snap["ids"][0]
        r = httpx.get(srv.rest + f"/v1/live/sessions/{key}/thumb.jpg", headers=h)
        assert r.status_code == 200 and r.content[:2] == b"\xff\xd8" and len(r.content) < 20_000
        assert httpx.get(srv.rest + f"/v1/live/sessions/{key}/thumb.jpg").status_code == 401
        # a closed session drops out
        fleet.client.close_session(fleet.ids[1])
        assert httpx.get(srv.rest + "/v1/live/sessions", headers=h).json()["total"] == 1
        fleet.close()


def test_thumbnails_are_throttled_per_vehicle_and_kept_only_while_watched():
    with servers() as srv:
        live = srv.engine.observers[0].__self__
        c = Client(srv.rest)
        sid = c.create_session(vehicle_id="v").session_id
        frames = _frames()
        c.step(sid, 0, frames[0])
        (e,) = live._entries.values()
        assert e.front is None and e.state["thumb"] == 0       # nobody watches: no image kept
        live.snapshot(None)                                      # a watcher
        for t in range(1, 5):
            c.step(sid, t, frames[t % 4])
        (st,) = live.snapshot(None)["sessions"]
        assert st["frame_index"] == 4 and st["thumb"] == 1   # 4 steps within 1 s: one image
        live.thumb_period_s = 0.0
        c.step(sid, 5, frames[0])
        assert live.snapshot(None)["sessions"][0]["thumb"] == 2
        # a closed session's entry goes with the next observed step, watched or not
        other = c.create_session(vehicle_id="w").session_id
        c.close_session(sid)
        c.step(other, 0, frames[0])
        assert [x.state["vehicle_id"] for x in live._entries.values()] == ["w"]


NO_CHROMIUM = pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary "
                                 "(scripts/ensure-test-tools.sh installs Debian's chromium)")


@NO_CHROMIUM
def test_live_view_in_headless_chromium(tmp_path):
    with servers(api_key=KEY) as srv:
        fleet = Fleet(srv.rest, 12)
        fleet.step_all()
        fleet.thread.start()
        # without the key: the page asks for it
        b = Browser(tmp_path / "nokey", srv.rest + "/ui")
        try:
            b.wait("document.getElementById('keyform').classList.contains('shown')",
                   what="the key form")
        finally:
            b.close()
        b = Browser(tmp_path, srv.rest + f"/ui?key={KEY}")
        try:
            b.wait("document.getElementById('count').textContent === '12 sessions'",
                   what="12 sessions listed")
            b.js("document.getElementById('pagesize').value = '10';"
                 "document.getElementById('pagesize').dispatchEvent(new Event('change')); 1")
            rows = b.wait(f"(r => r.length === 10 && r)({ROWS})", what="a page of 10 rows")
            assert b.js("document.getElementById('page').textContent") == "page 1 / 2"
            assert [r["vehicle"] for r in rows] == [f"car-{i:02d}" for i in range(10)]
            assert all(r["instruction"].startswith("Turn left at the next intersection.")
                       for r in rows)
            assert "bicycle" in rows[0]["instruction"]
            assert all(int(r["kept"]) > 0 and "model" in r["latency"] for r in rows)
            # live: frame indices move on without a reload
            before = {r["key"]: r["frame"] for r in rows}
            b.wait(f"{ROWS}.every(r => r.frame > ({json.dumps(before)})[r.key])",
                   what="every row's frame index to advance")
            rows = b.wait(f"(r => r.every(x => x.thumb > 0) && r)({ROWS})",
                          what="thumbnails on the page")
            assert all(0 < r["thumb"] <= 160 for r in rows)
            assert b.js("window.performance.getEntriesByType('navigation').length") == 1
            shot = base64.b64decode(b.call("Page.captureScreenshot", format="png")["data"])
            (tmp_path / "live-view.png").write_bytes(shot)
            if os.environ.get("LIVE_VIEW_SCREENSHOT"):
                shutil.copy(tmp_path / "live-view.png", os.environ["LIVE_VIEW_SCREENSHOT"])
            # the second page
            b.js("document.getElementById('next').click(); 1")
            rows = b.wait(f"(r => r.length === 2 && r)({ROWS})", what="page 2's two rows")
            assert [r["vehicle"] for r in rows] == ["car-10", "car-11"]
            # a closed session leaves the table live
            fleet.stop.set()
            fleet.thread.join(10)
            assert not fleet.errors, fleet.errors
            fleet.client.close_session(fleet.ids[11])
            b.wait("document.getElementById('count').textContent === '11 sessions'",
                   what="the closed session to drop out")
        finally:
            b.close()
            fleet.close()
        assert not fleet.errors, fleet.errors


@NO_CHROMIUM
def test_a_hundred_vehicles_page_and_only_the_shown_rows_fetch_thumbnails(tmp_path):
    with servers(api_key=KEY, max_sessions=128) as srv:
        live = srv.engine.observers[0].__self__
        fleet = Fleet(srv.rest, 100)
        live.snapshot(None)                 # watched: the front images are kept
        fleet.step_all()
        b = Browser(tmp_path, srv.rest + f"/ui?key={KEY}")
        try:
            b.wait("document.getElementById('count').textContent === '100 sessions'",
                   what="100 sessions listed")
            assert b.js("document.getElementById('page').textContent") == "page 1 / 5"
            rows = b.wait(f"(r => r.length === 20 && r.every(x => x.thumb > 0) && r)({ROWS})",
                          what="20 rows with thumbnails")
            assert [r["vehicle"] for r in rows] == [f"car-{i:02d}" for i in range(20)]
            encoded = sorted(e.state["vehicle_id"] for e in live._entries.values()
                             if e.thumb_jpeg is not None)
            assert encoded == [f"car-{i:02d}" for i in range(20)]     # the page's rows only
            b.js("document.getElementById('pagesize').value = '100';"
                 "document.getElementById('pagesize').dispatchEvent(new Event('change')); 1")
            b.wait(f"{ROWS}.length === 100", what="all 100 rows on one page")
        finally:
            b.close()
            fleet.close()
