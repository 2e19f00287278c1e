"""The trunk-width tuning page: its HTTP API on a real server, the [width_pipeline] section, and
the page itself in headless Chromium (docs/display-tuning.md)."""

from __future__ import annotations

import contextlib
import json
import math
import time
import tomllib
import urllib.error
import urllib.request
from dataclasses import fields, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from browser import chrome  # noqa: F401  (the fixture)

from seetree_appliance.cli import main
from seetree_appliance.config import default_config, with_values
from seetree_appliance.display import tuning
from seetree_appliance.display.context import DisplayContext
from seetree_appliance.display.tuning import WidthPipelineConfig, pipeline_params
from seetree_appliance.display.web import TokenAuth, static_route
from seetree_appliance.errors import ConfigError
from seetree_appliance.orchard.importers import load_any
from seetree_appliance.outputs.status_http import HttpSettings, StatusHttpServer, json_response
from seetree_appliance.perception.width import WidthPipelineParams
from seetree_appliance.runtime.status import StatusHub

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-token"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Six rendered RGB-D images with ground truth (`seetree sim dataset --images 6 --seed 5`)."""
    out = tmp_path_factory.mktemp("tuning") / "ds"
    assert main(["sim", "dataset", "--out", str(out), "--images", "6", "--seed", "5"]) == 0
    return out


@pytest.fixture(scope="module")
def orchard_map():
    return load_any(ROOT / "maps" / "demo_orchard.geojson")


CONFIG_TEXT = """# appliance config (hand-written; the tuning page must keep every byte of this)
[vehicle]
name = "tractor 7"   # keep this comment
max_speed_mps = 2.5

[width_pipeline]
depth_percentile = 60.0 # an old tuning
width_correction_intercept_m = 0.002

# the camera: mounted on the right
[camera]
fps = 15
"""


@contextlib.contextmanager
def served(tmp_path, orchard_map, dataset=None, config_text=CONFIG_TEXT, page=False, config_path=True):
    """A real StatusHttpServer on port 0 with the tuning routes; `page` adds /static/ and the
    lead's /api/auth/check (the display core serves them in the appliance)."""
    path = None
    if config_path:
        path = tmp_path / "appliance.toml"
        path.write_bytes(config_text.encode())
    cfg = with_values(default_config(), perception={"model": str(ROOT / "models" / "trunks.onnx"), "providers": "cpu"})
    ctx = DisplayContext(StatusHub(), orchard_map, cfg, str(path) if path else None, TokenAuth(TOKEN))
    server = StatusHttpServer(ctx.hub, HttpSettings(host="127.0.0.1", port=0))
    service = tuning.register(server, ctx, dataset=str(dataset) if dataset else None)
    if page:
        def auth_check(request):
            ctx.auth.require(request)
            return json_response({"ok": True})
        server.add_route("/static/", static_route, prefix=True)
        server.add_route("/api/auth/check", auth_check, ("POST",))
    server.start()
    try:
        yield server, service, ctx
    finally:
        service.close()
        server.stop()


def call(server, path, body=None, token=TOKEN):
    """(status, headers, body bytes) of one request; a body makes it a POST with JSON."""
    headers = {"Content-Type": "application/json"}
    if token is not None:
        headers["X-SeeTree-Token"] = token
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(server.url + path, data=data, headers=headers, method="GET" if body is None else "POST")
    try:
        with urllib.request.urlopen(req, timeout=30) as res:
            return res.status, dict(res.headers), res.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


def call_json(server, path, body=None, token=TOKEN):
    status, _, raw = call(server, path, body, token)
    return status, json.loads(raw)


def wait_run(server, deadline_s=45.0):
    """Poll GET /api/tuning/run until it is no longer running; every status seen."""
    seen = []
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        status, run = call_json(server, "/api/tuning/run")
        assert status == 200
        seen.append(run)
        if run["state"] != "running":
            return seen
        time.sleep(0.05)
    raise AssertionError(f"the run did not finish in {deadline_s} s: {seen[-1]}")


# -- loading, pictures ------------------------------------------------------------------------------
def test_loading_needs_the_token_and_names_what_is_wrong(tmp_path, orchard_map, dataset):
    with served(tmp_path, orchard_map) as (server, _, _):
        status, state = call_json(server, "/api/tuning/state")
        assert status == 200 and state["dataset"] is None and len(state["operations"]) == 10
        status, err = call_json(server, "/api/tuning/frame?image=0")
        assert status == 404 and "no dataset" in err["error"]

        assert call_json(server, "/api/tuning/load", {"path": str(dataset)}, token=None)[0] == 401
        status, err = call_json(server, "/api/tuning/load", {"path": str(dataset)}, token="wrong")
        assert status == 403 and "wrong pairing token" in err["error"]
        status, err = call_json(server, "/api/tuning/load", {"path": str(tmp_path / "nowhere")})
        assert status == 404 and "'path'" in err["error"] and "nowhere" in err["error"]
        (tmp_path / "empty").mkdir()
        status, err = call_json(server, "/api/tuning/load", {"path": str(tmp_path / "empty")})
        assert status == 400 and "'path'" in err["error"] and "rgb/" in err["error"]
        status, err = call_json(server, "/api/tuning/load", {"paths": "x"})
        assert status == 400 and "'path'" in err["error"]
        assert call_json(server, "/api/tuning/state")[1]["dataset"] is None  # nothing loaded by those

        status, res = call_json(server, "/api/tuning/load", {"path": str(dataset)})
        assert status == 200 and res["images"] == 6 and res["names"][0] == "000000"
        status, state = call_json(server, "/api/tuning/state")
        assert state["dataset"]["images"] == 6 and state["savable"] is True

    with served(tmp_path, orchard_map, dataset=tmp_path / "gone") as (server, _, _):  # the config's, missing
        _, state = call_json(server, "/api/tuning/state")
        assert state["dataset"] is None and "does not exist" in state["dataset_error"]
        assert "gone" in state["dataset_error"]
        status, headers, html = call(server, "/tuning")
        assert status == 200 and headers["Content-Type"].startswith("text/html")
        assert b"/static/tuning.js" in html and b"/static/common.js" in html and b"//cdn" not in html


def test_every_operation_has_a_picture_and_an_explanation(tmp_path, orchard_map, dataset):
    with served(tmp_path, orchard_map, dataset) as (server, _, _):
        status, frame = call_json(server, "/api/tuning/frame?image=0")
        assert status == 200 and frame["name"] == "000000" and frame["images"] == 6
        names = [op["name"] for op in frame["operations"]]
        assert names == [op.name for op in tuning.OPERATIONS] and len(names) == 10
        assert all(len(op["explanation"]) > 40 for op in frame["operations"])
        assert frame["trunks"] and frame["ground_truth"]
        assert "data/000000.json intrinsics" in frame["intrinsics"]  # the export's own camera model
        for name in names:
            status, headers, body = call(server, f"/api/tuning/vis?image=0&op={name}")
            assert status == 200 and headers["Content-Type"] == "image/jpeg" and body[:3] == b"\xff\xd8\xff", name
            img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (480, 848, 3), name
        status, headers, body = call(server, "/api/tuning/vis?image=1&op=width&format=png")
        assert status == 200 and headers["Content-Type"] == "image/png" and body[:8] == b"\x89PNG\r\n\x1a\n"

        status, err = call_json(server, "/api/tuning/vis?image=6&op=width")
        assert status == 404 and "image 6 is out of range" in err["error"] and "6 images" in err["error"]
        status, err = call_json(server, "/api/tuning/frame?image=-1")
        assert status == 404 and "out of range" in err["error"]
        status, err = call_json(server, "/api/tuning/vis?image=0&op=sharpen")
        assert status == 404 and "'op'" in err["error"] and "sharpen" in err["error"]
        status, err = call_json(server, "/api/tuning/vis?image=x&op=width")
        assert status == 400 and "'image'" in err["error"]
        status, err = call_json(server, "/api/tuning/vis?image=0&op=width&format=gif")
        assert status == 400 and "'format'" in err["error"]


def test_a_parameter_change_re_runs_the_pipeline_and_changes_the_picture(tmp_path, orchard_map, dataset):
    with served(tmp_path, orchard_map, dataset) as (server, service, _):
        v0 = service.version
        _, _, before = call(server, "/api/tuning/vis?image=0&op=depth_filter")
        _, frame = call_json(server, "/api/tuning/frame?image=0")
        depth = frame["trunks"][0]["depth_m"]
        assert not next(op for op in frame["operations"] if op["name"] == "depth_filter")["removed"]

        status, res = call_json(server, "/api/tuning/params",
                                {"op": "depth_filter", "values": {"max_depth_m": round(depth - 0.05, 2)}})
        assert status == 200 and res["version"] == v0 + 1
        _, headers, after = call(server, "/api/tuning/vis?image=0&op=depth_filter")
        assert after != before and headers["X-Tuning-Version"] == str(v0 + 1)
        _, frame = call_json(server, "/api/tuning/frame?image=0")
        assert frame["version"] == v0 + 1 and frame["trunks"] == []
        removed = next(op for op in frame["operations"] if op["name"] == "depth_filter")["removed"]
        assert len(removed) == 1 and "max_depth_m" in removed[0]["reason"]

        status, res = call_json(server, "/api/tuning/params", {"op": "depth_filter", "values": {"include": False}})
        assert status == 200
        _, _, off = call(server, "/api/tuning/vis?image=0&op=depth_filter")
        assert off not in (before, after)
        _, frame = call_json(server, "/api/tuning/frame?image=0")
        step = next(op for op in frame["operations"] if op["name"] == "depth_filter")
        assert step["included"] is False and step["called"] is False and frame["trunks"]

        v = service.version  # the same value again changes nothing
        assert call_json(server, "/api/tuning/params", {"op": "depth_filter", "values": {"include": False}})[1][
            "version"] == v
        assert call_json(server, "/api/tuning/reset", {"to": "defaults"})[0] == 200
        assert service.config == WidthPipelineConfig() and service.version == v + 1


@pytest.mark.parametrize("body, status, words", [
    ({"op": "depth_filter", "values": {"max_depth_m": 50}}, 400, ["depth_filter.max_depth_m", "20", "50"]),
    ({"op": "depth_filter", "values": {"max_depth_m": 0}}, 400, ["depth_filter.max_depth_m", "exclusive"]),
    ({"op": "segmentation", "values": {"min_score": 1.5}}, 400, ["segmentation.min_score", "between 0 and 1"]),
    ({"op": "depth_percentile", "values": {"bottom_ignore_fraction": 0.6}}, 400,
     ["depth_percentile.bottom_ignore_fraction", "top_ignore_fraction + bottom_ignore_fraction"]),
    ({"op": "width", "values": {"min_rows": 1.5}}, 400, ["width.min_rows", "whole number"]),
    ({"op": "width", "values": {"percentile": "high"}}, 400, ["width.percentile", "number"]),
    ({"op": "edge_filter", "values": {"include": 1}}, 400, ["edge_filter.include", "true or false"]),
    ({"op": "largest_segment", "values": {"connectivity": 6}}, 400, ["largest_segment.connectivity", "4, 8"]),
    ({"op": "depth_filter", "values": {"max_depth": 1.0}}, 400, ["'values.max_depth'", "max_depth_m"]),
    ({"op": "width", "values": {"include": False}}, 400, ["'values.include'", "required"]),
    ({"op": "blur", "values": {"x": 1}}, 400, ["'op'", "blur", "width_correction"]),
    ({"op": "width", "values": {}}, 400, ["'values'"]),
    ({"op": "width"}, 400, ["'values'", "missing"]),
])
def test_bad_parameters_are_refused_with_a_message_naming_the_field(tmp_path, orchard_map, body, status, words):
    with served(tmp_path, orchard_map) as (server, service, _):
        before = (service.config, service.version)
        got, err = call_json(server, "/api/tuning/params", body)
        assert got == status and err["status"] == status
        for word in words:
            assert word in err["error"], (word, err["error"])
        assert (service.config, service.version) == before


def test_controls_need_the_token_and_viewing_does_not(tmp_path, orchard_map, dataset):
    with served(tmp_path, orchard_map, dataset) as (server, service, _):
        body = {"op": "width_correction", "values": {"intercept_m": 0.01}}
        for path, b in (("/api/tuning/params", body), ("/api/tuning/run", {}), ("/api/tuning/save", {}),
                        ("/api/tuning/reset", {"to": "defaults"}), ("/api/tuning/load", {"path": str(dataset)})):
            status, _, raw = call(server, path, b, token=None)
            assert status == 401 and "X-SeeTree-Token" in json.loads(raw)["error"], path
            assert call(server, path, b, token="not-it")[0] == 403, path
        assert service.config == WidthPipelineConfig() and call_json(server, "/api/tuning/run")[1]["state"] == "idle"
        for path in ("/api/tuning/state", "/api/tuning/frame?image=0", "/api/tuning/vis?image=0&op=width",
                     "/api/tuning/run", "/api/tuning/results", "/tuning"):
            assert call(server, path, token=None)[0] == 200, path


# -- the dataset run, filters, histograms ----------------------------------------------------------------
def test_a_run_shows_progress_and_reports_the_mean_width_error(tmp_path, orchard_map, dataset):
    with served(tmp_path, orchard_map, dataset) as (server, service, _):
        status, res = call_json(server, "/api/tuning/results")
        assert status == 200 and res["ran"] is False and res["count"] == 6
        status, res = call_json(server, "/api/tuning/run", {})
        assert status == 200 and res["started"] is True and res["total"] == 6
        seen = wait_run(server)
        run = seen[-1]
        assert run["state"] == "done" and run["done"] == run["total"] == 6
        assert all(0 <= s["done"] <= 6 for s in seen)
        e1 = run["mean_width_error_mm"]
        assert isinstance(e1, float) and math.isfinite(e1) and 0 <= e1 < 5.0
        assert run["summary"]["images"] == 6 and run["summary"]["matched"] >= 1 and run["stale"] is False

        _, res = call_json(server, "/api/tuning/results")
        assert res["ran"] and res["count"] == 6 and res["mean_width_error_mm"] == pytest.approx(e1)
        hist = res["histograms"]
        assert set(hist) == {"width_mm", "error_mm", "x_px", "depth_m"}
        for h in hist.values():
            assert sum(h["counts"]) == h["n"] and len(h["edges"]) == len(h["counts"]) + 1
        n_trunks = hist["width_mm"]["n"]
        assert n_trunks >= 6 and hist["depth_m"]["n"] == hist["x_px"]["n"] == n_trunks

        _, post = call_json(server, "/api/tuning/results?contains_post=1")
        _, seg = call_json(server, "/api/tuning/results?removed_by=segmentation")
        _, left = call_json(server, "/api/tuning/results?x_px_max=424")
        _, near = call_json(server, "/api/tuning/results?depth_m_min=0.5&depth_m_max=0.85")
        _, narrow = call_json(server, "/api/tuning/results?width_mm_min=60&width_mm_max=70")
        for sub in (post, seg, left, near, narrow):
            assert 0 < sub["count"] < 6 and set(sub["images"]) < set(range(6)), sub["filters"]
        _, none = call_json(server, "/api/tuning/results?width_mm_min=500")
        assert none["count"] == 0 and none["mean_width_error_mm"] is None
        for query, word in (("colour=red", "'colour'"), ("removed_by=blur", "'removed_by'"),
                            ("width_mm_min=wide", "'width_mm_min'"), ("x_px_min=500&x_px_max=100", "'x_px_min'")):
            status, err = call_json(server, "/api/tuning/results?" + query)
            assert status == 400 and word in err["error"], query

        call_json(server, "/api/tuning/params", {"op": "width_correction", "values": {"intercept_m": 0.01}})
        assert call_json(server, "/api/tuning/run")[1]["stale"] is True
        call_json(server, "/api/tuning/run", {})
        run = wait_run(server)[-1]
        assert run["state"] == "done" and run["params_version"] == service.version
        assert run["mean_width_error_mm"] > e1 + 5.0  # 10 mm added to every width


# -- saving ------------------------------------------------------------------------------------------
def test_save_writes_the_table_and_keeps_the_rest_of_the_file(tmp_path, orchard_map):
    with served(tmp_path, orchard_map) as (server, service, ctx):
        path = Path(ctx.config_path)
        for op, values in (("width_correction", {"intercept_m": -0.004, "include": True}),
                           ("depth_percentile", {"percentile": 70.0, "min_points": 300}),
                           ("edge_filter", {"include": False}), ("class_filter", {"keep_classes": "trunk"})):
            assert call_json(server, "/api/tuning/params", {"op": op, "values": values})[0] == 200
        status, res = call_json(server, "/api/tuning/save", {})
        assert status == 200 and res["section"] == "width_pipeline"
        text = path.read_text()
        start = CONFIG_TEXT.index("[width_pipeline]")
        end = CONFIG_TEXT.index("# the camera")
        assert text.startswith(CONFIG_TEXT[:start]) and text.endswith("\n" + CONFIG_TEXT[end:])
        doc = tomllib.loads(text)
        old = tomllib.loads(CONFIG_TEXT)
        assert {k: v for k, v in doc.items() if k != "width_pipeline"} == \
            {k: v for k, v in old.items() if k != "width_pipeline"}
        saved = WidthPipelineConfig.from_mapping(doc["width_pipeline"], str(path))
        assert saved == service.config and saved.depth_percentile == 70.0 and saved.edge_filter_include is False
        assert saved.overlap_filter_max_iou == WidthPipelineConfig().overlap_filter_max_iou  # 3/7 exactly
        assert text.count("[width_pipeline]") == 1 and "old tuning" not in text
        assert not [p for p in path.parent.iterdir() if p.name.startswith(".appliance.toml")]  # no temp file left

        call_json(server, "/api/tuning/params", {"op": "width", "values": {"percentile": 55.0}})
        assert call_json(server, "/api/tuning/save", {})[0] == 200  # again: replaced, not added
        text2 = path.read_text()
        assert text2.count("[width_pipeline]") == 1 and text2.startswith(CONFIG_TEXT[:start])
        assert text2.endswith("\n" + CONFIG_TEXT[end:])
        assert tomllib.loads(text2)["width_pipeline"]["width_percentile"] == 55.0


def test_save_appends_a_table_and_refuses_without_a_file(tmp_path, orchard_map):
    plain = '[vehicle]\r\nname = "x"\r\n'  # CRLF and no [width_pipeline] yet
    with served(tmp_path, orchard_map, config_text=plain) as (server, _, ctx):
        assert call_json(server, "/api/tuning/save", {})[0] == 200
        raw = Path(ctx.config_path).read_bytes()
        assert raw.startswith(plain.encode() + b"\r\n[width_pipeline]\r\n") and b"\n" not in raw.replace(b"\r\n", b"")
        assert WidthPipelineConfig.from_mapping(tomllib.loads(raw.decode())["width_pipeline"]) == WidthPipelineConfig()
    with served(tmp_path, orchard_map, config_text="[vehicle\n") as (server, _, ctx):
        status, err = call_json(server, "/api/tuning/save", {})
        assert status == 400 and "not valid TOML" in err["error"]
        assert Path(ctx.config_path).read_text() == "[vehicle\n"
    with served(tmp_path, orchard_map, config_path=False) as (server, _, _):
        status, err = call_json(server, "/api/tuning/save", {})
        assert status == 400 and "config file" in err["error"]


# -- the config section ------------------------------------------------------------------------------
def _without_source(obj):
    return {f.name: (_without_source(getattr(obj, f.name)) if hasattr(getattr(obj, f.name), "__dataclass_fields__")
                     else getattr(obj, f.name)) for f in fields(obj) if f.name != "source"}


def test_the_section_defaults_are_the_pipeline_defaults_and_every_bound_is_usable():
    assert _without_source(pipeline_params(WidthPipelineConfig())) == _without_source(WidthPipelineParams())
    specs = tuning._SCHEMA.specs(tuning.SECTION)
    assert set(specs) == {f.name for f in fields(WidthPipelineConfig)}
    for key, spec in specs.items():
        assert spec.doc, key
        for bound in (spec.lo, spec.hi):
            if bound is None or (bound == spec.lo and spec.lo_open):
                continue
            cfg = replace(WidthPipelineConfig(), depth_top_ignore_fraction=0.0, depth_bottom_ignore_fraction=0.0)
            pipeline_params(replace(cfg, **{key: type(spec.default)(bound)}))  # the pipeline accepts it
    with pytest.raises(ConfigError, match=r"\[width_pipeline\], key 'depth_bottom_ignore_fraction'"):
        WidthPipelineConfig.from_mapping({"depth_top_ignore_fraction": 0.6, "depth_bottom_ignore_fraction": 0.5}, "f")
    with pytest.raises(ConfigError, match=r"key 'depth_filter_max_m'.*did you mean"):
        WidthPipelineConfig.from_mapping({"depth_filter_max_m": 1.0}, "f")


# -- the page in Chromium ------------------------------------------------------------------------------
def test_the_page_re_renders_on_a_parameter_change_and_reports_the_error_of_a_run(
        chrome, tmp_path, orchard_map, dataset):  # noqa: F811  (the fixture imported above)
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support import expected_conditions as EC
    from selenium.webdriver.support.ui import Select, WebDriverWait

    with served(tmp_path, orchard_map, dataset, page=True) as (server, service, _):
        chrome.get(server.url + "/tuning")
        wait = WebDriverWait(chrome, 20)
        picture = (By.CSS_SELECTOR, 'img.frame[data-op="width_correction"]')

        def loaded(version):
            def check(driver):
                img = driver.find_element(*picture)
                v = img.get_attribute("data-version")
                return v == str(version) and img.get_attribute("data-loaded") == v and \
                    driver.execute_script("return arguments[0].naturalWidth", img) == 848
            return check

        wait.until(loaded(service.version))
        chrome.find_element(By.ID, "token").send_keys(TOKEN)
        chrome.find_element(By.ID, "pair").click()
        wait.until(EC.text_to_be_present_in_element((By.ID, "pair-msg"), "paired"))

        def finished(version):
            def check(driver):
                me = driver.find_element(By.ID, "mean-error")
                state = driver.find_element(By.ID, "run-status").get_attribute("data-state")
                return state == "done" and me.get_attribute("data-version") == str(version) and \
                    me.get_attribute("data-value")
            return check

        chrome.find_element(By.ID, "run").click()
        e1 = float(wait.until(finished(service.version)))
        assert e1 == pytest.approx(service.run_status()["mean_width_error_mm"])
        wait.until(lambda d: d.find_element(By.ID, "hist-width_mm").get_attribute("data-n") not in (None, "0"))

        src1 = chrome.find_element(*picture).get_attribute("src")
        bytes1 = call(server, src1[len(server.url):])[2]
        Select(chrome.find_element(By.ID, "op-select")).select_by_value("width_correction")
        field = wait.until(EC.element_to_be_clickable((By.ID, "param-intercept_m")))
        field.clear()
        field.send_keys("0.01", Keys.TAB)
        wait.until(lambda d: service.version > 1)
        wait.until(loaded(service.version))
        assert service.config.width_correction_intercept_m == 0.01
        src2 = chrome.find_element(*picture).get_attribute("src")
        assert src2 != src1 and call(server, src2[len(server.url):])[2] != bytes1
        assert "applied" in chrome.find_element(By.ID, "params-msg").text

        chrome.find_element(By.ID, "run").click()
        e2 = float(wait.until(finished(service.version)))
        assert e2 != e1 and e2 > e1 + 5.0
        assert "mm" in chrome.find_element(By.ID, "mean-error").text
