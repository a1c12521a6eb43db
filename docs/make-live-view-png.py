"""Regenerates docs/live-view.png: the shipped model (vldrive-mini) serving the 10 simulator
scenarios, the live view in headless Chromium. Run from the repository root:
    PYTHONPATH=$PWD python docs/make-live-view-png.py docs/live-view.png"""
import base64, socket, sys, threading, time
sys.path.insert(0, "tests")
import httpx, torch, uvicorn
from service.engine import Engine
from service.metrics import Metrics
from service.rest import create_app
from service.settings import ServerSettings
from vldrive.checkpoint import load_checkpoint
from sim.client import Client
from sim.drive import VehicleSim
from sim.scenarios import SCENARIOS
from test_live_view import Browser

torch.set_num_threads(1)
model, tok = load_checkpoint("checkpoints/vldrive-mini", dtype="fp32")
eng = Engine(model, tok, ServerSettings(warmup=False, workers=1, threads=1, max_wait_ms=5.0, api_key="k").validate(), Metrics()).start()
sock = socket.socket(); sock.bind(("127.0.0.1", 0)); port = sock.getsockname()[1]
srv = uvicorn.Server(uvicorn.Config(create_app(eng), host="127.0.0.1", port=port, log_level="warning", lifespan="off"))
threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True).start()
url = f"http://127.0.0.1:{port}"
while True:
    try:
        if httpx.get(url + "/readyz").status_code == 200: break
    except Exception: pass
    time.sleep(0.1)
c = Client(url, api_key="k")
spec = c.model_info().sensor_spec
sims = [VehicleSim(s, seed=i, sensor_spec=spec) for i, s in enumerate(SCENARIOS)]
sids = [c.create_session(s.instruction, vehicle_id=f"{n}-{i}").session_id for i, (s, n) in enumerate(zip(sims, SCENARIOS))]
stop = threading.Event()
def run():
    while not stop.is_set():
        for s, sid in zip(sims, sids):
            if s.done: continue
            fr = s.frame(); ins, no = s.pending_text()
            r = c.step(sid, s.step_index, fr, instruction=ins, notice=no)
            s.apply(r.steer, r.throttle, r.brake, waypoints=r.waypoints)
t = threading.Thread(target=run, daemon=True); t.start()
time.sleep(40)
import pathlib; tmp = pathlib.Path("/tmp/shotprof"); import shutil; shutil.rmtree(tmp, ignore_errors=True); tmp.mkdir()
b = Browser(tmp, url + "/ui?key=k")
b.wait("document.querySelectorAll('#rows tr').length === 10 && [...document.querySelectorAll('#rows img')].every(i => i.naturalWidth > 0)", timeout=60)
time.sleep(3)
shot = base64.b64decode(b.call("Page.captureScreenshot", format="png")["data"])
open(sys.argv[1], "wb").write(shot)
b.close(); stop.set(); t.join(30)
print("ok", [s.step_index for s in sims])
