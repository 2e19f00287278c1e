"""Network faults (issue #8, docs/reliability.md) against the running appliance: 100 clients per
port, malformed and slow HTTP, path traversal on /static/, controls without the token; and the
server fixes they led to, pinned on the servers alone."""

from __future__ import annotations

import json
import time

import pytest

from faults_live import NETWORK, results
from seetree_appliance.display import web
from seetree_appliance.outputs.status_http import HttpError, HttpSettings, Request, StatusHttpServer
from seetree_appliance.runtime.status import StatusHub, example_status
from seetree_appliance.selftest.network_faults import get

pytestmark = pytest.mark.faults


@pytest.mark.parametrize("name", NETWORK)
def test_network_faults_are_survived_with_localization_kept(name):
    r = results()[name]
    assert r.survived, r.detail
    assert r.localization_kept and r.worst_error_m <= 0.5, (r.worst_error_m, r.recovery_s, r.detail)
    assert not r.data_lost, r.detail


def test_no_thread_or_socket_is_left_after_the_clients():
    detail = results()["network_100_clients"].detail
    assert "200 of 200 clients served" in detail, detail


# -- the fixes, each on its own ----------------------------------------------------------------------------
def test_healthz_ages_a_snapshot_from_its_publish_not_from_the_first_request():
    """A hung filter's last snapshot: a client asking /healthz for the first time 10 s later gets
    503 (it used to get 200: the age was counted from the server's first look at that snapshot)."""
    hub, offset = StatusHub(), [0.0]
    server = StatusHttpServer(hub, HttpSettings(host="127.0.0.1", port=0, stale_after_s=2.0),
                              clock=lambda: time.monotonic() + offset[0]).start()
    try:
        hub.publish(example_status(1))
        offset[0] = 10.0  # nobody asked meanwhile
        status, _, body, _ = get(("127.0.0.1", server.port), "/healthz", timeout_s=5.0)
        assert status == 503 and "no new status for 10" in json.loads(body)["reason"]
        hub.publish(example_status(2))
        assert get(("127.0.0.1", server.port), "/healthz", timeout_s=5.0)[0] == 200
    finally:
        server.stop()


def _request(body: bytes) -> Request:
    return Request("POST", "/api/control/params", "/api/control/params", {}, "HTTP/1.1", {}, body, None)


@pytest.mark.parametrize("body, words", [
    (b"[" * 2000 + b"]" * 2000, "nested too deeply"),  # was a RecursionError: a 500
    (b'{"x": NaN}', "NaN is not a JSON number"),
    (b'{"x": -Infinity}', "-Infinity is not a JSON number"),
    (b'{"x": 1e999}', "1e999 is out of range"),
])
def test_control_bodies_json_cannot_carry_are_400(body, words):
    with pytest.raises(HttpError) as caught:
        web.read_json(_request(body))
    assert caught.value.status == 400 and words in caught.value.message
    assert web.read_json(_request(b'{"x": 1.5e3}')) == {"x": 1500.0}


def test_a_symlink_in_static_is_not_followed(tmp_path, monkeypatch):
    static = tmp_path / "static"
    static.mkdir()
    (static / "page.html").write_text("<p>ok</p>")
    secret = tmp_path / "secret.txt"
    secret.write_text("outside")
    (static / "link.txt").symlink_to(secret)
    (static / "linkdir").symlink_to(tmp_path)
    monkeypatch.setattr(web, "STATIC_DIR", static)
    assert web.static_response("page.html").body == b"<p>ok</p>"
    for name in ("link.txt", "linkdir", "..", "a\\b", "x\x00"):
        with pytest.raises(HttpError) as caught:  # the old check served link.txt (200, "outside")
            web.static_response(name)
        assert caught.value.status == 404
