"""The filter test mode (issue "Display", part 3): the evaluation trials on a simulated drive or a
recording, from /api/test/* and from the /testmode page in Chromium.

Every HTTP test talks to a real StatusHttpServer on port 0 with urllib. The waits poll the status
with a deadline. Trial counts are small and the start area the 100 m2 one (20 000 particles), so
a trial takes about half a second on the 2-core development VM.
"""

from __future__ import annotations

import json
import math
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from browser import chrome  # noqa: F401

from seetree_appliance.config import default_config
from seetree_appliance.display.context import DisplayContext
from seetree_appliance.display.test_mode import register, rundata_from_recording
from seetree_appliance.display.web import TokenAuth, static_route
from seetree_appliance.evaluation import protocol
from seetree_appliance.evaluation.simulated import simulate_drives
from seetree_appliance.orchard.importers import load_any
from seetree_appliance.outputs.status_http import HttpSettings, StatusHttpServer, json_response
from seetree_appliance.runtime.status import StatusHub, example_status

REPO = Path(__file__).resolve().parents[1]
MAP_PATH = REPO / "maps" / "demo_orchard.geojson"
TOKEN = "test-token"
SMALL = {"source": "simulated", "odometry": "wheel", "scenario": "in_row_100", "starts": 2, "trials": 2,
         "traversals": 1, "seed": 3}
DEADLINE_S = 60.0


@pytest.fixture(scope="module")
def orchard_map():
    return load_any(str(MAP_PATH))


@pytest.fixture
def appliance(orchard_map):
    """(server, service) with the test mode registered, and the lead's static and auth-check routes
    stood in for (the display core serves them in the appliance)."""
    ctx = DisplayContext(StatusHub(), orchard_map, default_config(), None, TokenAuth(TOKEN))
    server = StatusHttpServer(ctx.hub, HttpSettings(host="127.0.0.1", port=0))
    service = register(server, ctx)
    server.add_route("/static/", static_route, prefix=True)

    def auth_check(request):
        ctx.auth.require(request)
        return json_response({"ok": True})

    server.add_route("/api/auth/check", auth_check, methods=("POST",))
    server.start()
    try:
        yield server, service
    finally:
        service.close()
        server.stop()


def call(server, path: str, body: dict | None = None, token: str | None = TOKEN, raw: bytes | None = None):
    """(status, JSON body) of one GET (body None) or POST."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(server.url + path, data=data, method="GET" if data is None else "POST")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token is not None:
        req.add_header("X-SeeTree-Token", token)
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, json.loads(res.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def wait_state(server, states: tuple[str, ...], deadline_s: float = DEADLINE_S, seen: list | None = None) -> dict:
    """Poll /api/test/status until its state is one of `states` (the progress seen in `seen`)."""
    end = time.monotonic() + deadline_s
    while True:
        code, st = call(server, "/api/test/status", token=None)
        assert code == 200
        if seen is not None:
            seen.append(st["progress"]["done"])
        if st["state"] in states:
            return st
        assert time.monotonic() < end, f"still {st['state']} after {deadline_s} s: {st['message']}"
        time.sleep(0.1)


# -- simulated ------------------------------------------------------------------------------------
def test_a_small_simulated_test_runs_to_finished_with_the_evaluation_figures(appliance, orchard_map):
    server, _ = appliance
    code, st = call(server, "/api/test/status", token=None)
    assert (code, st["state"]) == (200, "idle")
    code, st = call(server, "/api/test/start", SMALL)
    assert code == 202, st
    assert st["state"] in ("preparing", "running", "finished")
    seen: list[int] = []
    st = wait_state(server, ("finished", "failed", "cancelled"), seen=seen)
    assert st["state"] == "finished", st["message"]
    assert st["progress"] == {"done": 4, "total": 4, "fraction": 1.0}
    assert seen == sorted(seen) and seen[-1] == 4
    assert len(set(seen)) >= 2, f"the progress never moved while polled: {seen}"
    s = st["summary"]
    assert s["trials"] == 4 and len(st["trials"]) == 4
    assert 0.0 <= s["convergence_rate"] <= 1.0 and 0.0 <= s["converged_fraction"] <= 1.0
    assert s["convergence_rate"] >= 0.5  # the 100 m2 start on the demo orchard converges
    assert s["time_mean_s"] > 0 and s["time_median_s"] > 0 and s["distance_mean_m"] > 0
    assert s["distance_median_m"] > 0 and s["error_mean_m"] >= 0
    for t in st["trials"]:
        assert t["scenario"] == "in_row_100" and t["odometry"] == "wheel"
        assert t["n_particles_start"] > 0 and t["compute_s"] > 0
        if t["success"]:
            assert t["time_s"] > 0 and t["distance_m"] > 0 and t["error_m"] < 0.5
    assert st["truth"] == "simulation" and st["runs"] and st["runs"][0]["kind"] == "in_row"
    # the same trials as `seetree eval` (protocol.run_tasks) on the same drive and seed: the first one
    _, runs, _ = simulate_drives(orchard_map, None, SMALL["seed"], SMALL["traversals"], 0)
    cfg = protocol.ProtocolConfig(starts=2, trials=2, turns=2, odometry=("wheel",), scenarios=("in_row_100",),
                                  seed=SMALL["seed"])
    tasks = protocol.build_tasks(orchard_map, runs, cfg)
    (ref,) = protocol.run_tasks(orchard_map, runs, tasks[:1], cfg, workers=1).trials
    first = st["trials"][0]
    assert (first["start_frame"], first["converged"], first["frames"]) == (ref.start_frame, ref.converged, ref.frames)
    assert first["error_m"] == pytest.approx(ref.error_m, abs=1e-3)


def test_controls_need_the_token(appliance):
    server, _ = appliance
    code, st = call(server, "/api/test/start", SMALL, token=None)
    assert code == 401 and "token" in st["error"]
    code, st = call(server, "/api/test/start", SMALL, token="wrong")
    assert code == 403 and st["error"] == "wrong pairing token"
    code, _ = call(server, "/api/test/cancel", {}, token=None)
    assert code == 401
    code, _ = call(server, "/api/test/cancel", {}, token="wrong")
    assert code == 403
    code, st = call(server, "/api/test/status", token=None)
    assert (code, st["state"]) == (200, "idle")  # nothing was started


@pytest.mark.parametrize("body, field, status", [
    ({"odometry": "lidar"}, "odometry", 400),
    ({"scenario": "in_row_25"}, "scenario", 400),
    ({"trials": 0}, "trials", 400),
    ({"trials": 101}, "trials", 400),
    ({"trials": "5"}, "trials", 400),
    ({"starts": True}, "starts", 400),
    ({"starts": 40, "trials": 20}, "starts", 400),
    ({"seed": -1}, "seed", 400),
    ({"source": "bag"}, "source", 400),
    ({"trails": 3}, "trails", 400),
    ({"source": "recording"}, "path", 400),
    ({"source": "recording", "path": "/nonexistent/recordings"}, "path", 404),
])
def test_bad_parameters_are_refused_naming_the_field(appliance, body, field, status):
    server, _ = appliance
    code, st = call(server, "/api/test/start", {**SMALL, **body})
    assert code == status, st
    assert repr(field) in st["error"] or f"field '{field}'" in st["error"], st["error"]
    assert st["status"] == status
    code, st = call(server, "/api/test/status", token=None)
    assert st["state"] == "idle"


def test_not_json_and_not_a_recording_are_400(appliance, tmp_path):
    server, _ = appliance
    code, st = call(server, "/api/test/start", raw=b"trials=3")
    assert code == 400 and "JSON" in st["error"]
    (tmp_path / "notes.txt").write_text("not a recording")
    code, st = call(server, "/api/test/start", {**SMALL, "source": "recording", "path": str(tmp_path),
                                                "traversals": 2})
    assert code == 400 and "not a recording" in st["error"] and "'path'" in st["error"], st


def test_a_second_start_is_409_and_cancel_stops_the_test(appliance):
    server, service = appliance
    big = {**SMALL, "scenario": "in_row_900", "starts": 10, "trials": 10}  # 100 trials of 180 000 particles
    code, st = call(server, "/api/test/start", big)
    assert code == 202, st
    code, st = call(server, "/api/test/start", SMALL)
    assert code == 409 and "already running" in st["error"], st
    code, st = call(server, "/api/test/cancel", {})
    assert code == 200, st
    st = wait_state(server, ("finished", "failed", "cancelled"), deadline_s=10.0)
    assert st["state"] == "cancelled", st
    assert st["progress"]["total"] in (0, 100) and st["progress"]["done"] < 100
    assert not service._job.thread.is_alive()
    code, st = call(server, "/api/test/cancel", {})
    assert code == 409 and "no test is running" in st["error"]
    # a new test may start once the last one is over
    code, st = call(server, "/api/test/start", {**SMALL, "starts": 1, "trials": 1})
    assert code == 202, st
    st = wait_state(server, ("finished", "failed", "cancelled"))
    assert st["state"] == "finished" and st["id"] == 2 and st["progress"]["done"] == 1


# -- recordings -----------------------------------------------------------------------------------
def write_recording(directory: Path, orchard_map, *, rtk: bool, converge_after_s: float = 8.0) -> dict:
    """A recording of a simulated drive (a row, a headland turn, the next row) as the appliance
    writes it: wheel, IMU, GNSS (RTK-fixed at the truth, or none) and, per camera frame, the trunk
    observations and an estimate that is the truth plus 3 cm noise once 'converged'."""
    from seetree_appliance.runtime.events import TrunkObservations
    from seetree_appliance.runtime.recorder import Recorder, RecordingSettings
    from seetree_appliance.sensors.samples import GnssFix, Orientation, WheelOdometry
    from seetree_appliance.sim.config import SimConfig
    from seetree_appliance.sim.run import simulate_run
    from seetree_appliance.sim.trajectory import demo_drive
    from seetree_appliance.sim.world import World

    cfg = SimConfig.default()
    rng = np.random.default_rng(11)
    world = World.from_map(orchard_map, cfg, rng)
    sim = simulate_run(world, demo_drive(world, rng, row_lead_m=30.0, next_row_m=25.0), cfg, rng)
    t0 = 1000.0
    items: list = []
    w = sim.wheel
    items += [WheelOdometry(t0 + t, None, float(v), float(r)) for t, v, r in zip(w.t_s, w.v_mps, w.yaw_rate_rps)]
    imu = sim.imu
    items += [Orientation(t0 + t, None, (0.0, 0.0, math.sin(y / 2), math.cos(y / 2)), float(y), float(y), 0.05, 3)
              for t, y in list(zip(imu.t_s, imu.yaw_rad))[::2]]
    if rtk:
        g = sim.gnss
        truth = sim.truth.sample(g.t_s)
        lon, lat = orchard_map.frame.to_lonlat(truth["x_m"] + rng.normal(0, 0.01, len(g.t_s)),
                                               truth["y_m"] + rng.normal(0, 0.01, len(g.t_s)))
        items += [GnssFix(t0 + t, None, float(la), float(lo), 100.0, 4, 20, 0.6, None, None)
                  for t, la, lo in zip(g.t_s, lat, lon)]
    f = sim.frames
    truth = sim.truth.sample(f.t_s)
    for i, t in enumerate(f.t_s):
        o = f.observations(i)
        items.append(TrunkObservations(t0 + t, i, o["xy_m"], o["width_m"], o["cls"] == 1,
                                       float(f.vo_forward_m[i]), 20.0))
        conv = t >= converge_after_s
        items.append(example_status(seq=i + 1, monotonic_s=t0 + t + 0.02, converged=bool(conv),
                                    state="converged" if conv else "localizing",
                                    x_m=float(truth["x_m"][i] + rng.normal(0, 0.03)),
                                    y_m=float(truth["y_m"][i] + rng.normal(0, 0.03)),
                                    heading_rad=float(truth["heading_rad"][i]), frame_number=i))
    items.sort(key=lambda v: getattr(v, "receipt_s", getattr(v, "monotonic_s", 0.0)))
    settings = RecordingSettings(directory=str(directory), data_queue=1_000_000, foxglove_views=False,
                                 compression="lz4")
    # the config the drive was recorded with: the simulator's camera mount (the filter's view of it)
    config_toml = "[camera]\nlever_arm_x_m = 0.0\nlever_arm_y_m = -0.3\n"
    rec = Recorder(directory, settings, metadata={"config_toml": config_toml, "config_path": "sim.toml"}).start()
    assert rec.wait_ready(10.0)
    for item in items:
        rec.record(item)
    assert rec.close(timeout_s=60.0)
    return {"frames": len(f.t_s), "truth_xy": np.column_stack([truth["x_m"], truth["y_m"]]), "t0": t0,
            "frame_t": f.t_s}


@pytest.fixture(scope="module")
def recording(tmp_path_factory, orchard_map):
    d = tmp_path_factory.mktemp("recording")
    info = write_recording(d, orchard_map, rtk=True)
    return d, info


def test_run_data_from_a_recording(recording, orchard_map):
    path, info = recording
    est = rundata_from_recording(path, orchard_map, truth="estimates")
    assert est.truth == "estimates" and "agreement with the logged estimate" in est.truth_note
    assert est.frames == info["frames"]
    assert set(est.odometry) == {"wheel", "wheel_imu", "gnss", "visual"}
    kinds = [r.kind for r in est.runs]
    assert kinds.count("in_row") == 2 and kinds.count("turn") == 1, [(r.name, r.kind) for r in est.runs]
    for r in est.runs:
        # the truth is the logged estimate: within its noise of the simulated pose, and only once converged
        k = np.searchsorted(info["frame_t"] + info["t0"], r.frame_t_s)
        assert np.all(r.frame_t_s >= info["t0"] + 8.0 - 1e-9)
        assert np.max(np.hypot(*(r.truth_xy_m - info["truth_xy"][k]).T)) < 0.2
        assert r.obs_start[0] == 0 and r.obs_start[-1] == len(r.obs_xy_m) and len(r.obs_start) == len(r) + 1
        assert np.all(np.diff(r.truth_distance_m) >= 0)
    rtk = rundata_from_recording(path, orchard_map)  # auto: the RTK fixes cover every frame
    assert rtk.truth == "rtk"
    first = rtk.runs[0]
    assert first.frame_t_s[0] < info["t0"] + 1.0  # the RTK truth does not wait for the filter to converge
    k = np.searchsorted(info["frame_t"] + info["t0"], first.frame_t_s)
    assert np.median(np.hypot(*(first.truth_xy_m - info["truth_xy"][k]).T)) < 0.1


def test_a_test_on_a_recording_runs_with_the_logged_estimates_as_truth(appliance, recording):
    server, _ = appliance
    path, _ = recording
    body = {"source": "recording", "path": str(path), "truth": "estimates", "odometry": "wheel_imu",
            "scenario": "in_row_100", "starts": 2, "trials": 2, "seed": 1}
    code, st = call(server, "/api/test/start", body)
    assert code == 202, st
    st = wait_state(server, ("finished", "failed", "cancelled"))
    assert st["state"] == "finished", st["message"]
    assert st["truth"] == "estimates" and "logged estimate" in st["truth_note"]
    assert st["progress"]["done"] == 4 and 0.0 <= st["summary"]["convergence_rate"] <= 1.0
    assert st["summary"]["converged"] >= 1 and st["summary"]["time_mean_s"] > 0
    assert {r["kind"] for r in st["runs"]} == {"in_row", "turn"}
    assert all(t["odometry"] == "wheel_imu" for t in st["trials"])
    assert "recorded" in st["filter"]


def test_what_the_recording_lacks_fails_the_test_saying_so(appliance, tmp_path, orchard_map):
    server, _ = appliance
    write_recording(tmp_path, orchard_map, rtk=False)  # no GNSS at all
    body = {"source": "recording", "path": str(tmp_path), "odometry": "gnss", "starts": 1, "trials": 1}
    code, st = call(server, "/api/test/start", body)
    assert code == 202, st
    st = wait_state(server, ("finished", "failed", "cancelled"))
    assert st["state"] == "failed" and "'gnss' is not available" in st["message"], st["message"]
    code, st = call(server, "/api/test/start", {**body, "odometry": "wheel", "scenario": "in_row_100"})
    assert code == 202, st
    st = wait_state(server, ("finished", "failed", "cancelled"))
    assert st["state"] == "failed" and "first GNSS fix" in st["message"], st["message"]


# -- the page -----------------------------------------------------------------------------------
def test_the_page_runs_a_test_and_shows_the_convergence_rate(appliance, chrome):  # noqa: F811
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import Select, WebDriverWait

    server, _ = appliance
    chrome.get(server.url + "/testmode")
    wait = WebDriverWait(chrome, 30)
    wait.until(lambda d: len(Select(d.find_element(By.ID, "odometry")).options) == 4)
    chrome.find_element(By.ID, "token").clear()
    chrome.find_element(By.ID, "token").send_keys(TOKEN)
    chrome.find_element(By.ID, "pair").click()
    wait.until(ec.text_to_be_present_in_element((By.ID, "pair-msg"), "paired"))
    Select(chrome.find_element(By.ID, "scenario")).select_by_value("in_row_100")
    for name, value in (("starts", "2"), ("trials", "2"), ("traversals", "1"), ("seed", "5")):
        el = chrome.find_element(By.ID, name)
        el.clear()
        el.send_keys(value)
    chrome.find_element(By.ID, "start").click()
    wait = WebDriverWait(chrome, DEADLINE_S)
    wait.until(ec.text_to_be_present_in_element((By.ID, "state"), "finished"))
    rate = chrome.find_element(By.ID, "rate").text
    assert rate.endswith("%") and 0 <= float(rate.rstrip("%")) <= 100, rate
    assert chrome.find_element(By.ID, "progress").get_attribute("value") == "4"
    assert len(chrome.find_elements(By.CSS_SELECTOR, "#trials-table tbody tr")) == 4
    assert chrome.find_element(By.ID, "dist-mean").text.endswith("m")
    # the histogram was drawn: the canvas is not blank
    painted = chrome.execute_script(
        "const c = document.getElementById('plot'); const d = c.getContext('2d')"
        ".getImageData(0, 0, c.width, c.height).data; let n = 0;"
        "for (let i = 0; i < d.length; i += 4) if (d[i] + d[i + 1] + d[i + 2] > 60) n++; return n;")
    assert painted > 500
    assert chrome.find_element(By.ID, "cancel").get_attribute("disabled") is not None
