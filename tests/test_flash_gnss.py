"""`seetree flash gnss` against the simulated ZED-F9P: what the receiver got, decoded, and its ACKs."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import make_block_map

from seetree_appliance.cli import main
from seetree_appliance.sensors.gnss_nmea import GnssNmeaSource
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sensors.ubx_config import (
    AckReader,
    GnssConfigPlan,
    decode_valset,
    parse_interfaces,
    parse_nmea_spec,
)
from seetree_appliance.sim import SimConfig, World, row_traversal, simulate_run
from seetree_appliance.sim.gnss_device import SimulatedZedF9P, nmea_sentence



def _frames_sent(dev):
    return [r.raw for r in dev.received]


def test_flash_sends_the_intended_configuration_and_reports_each_ack(capsys):
    with SimulatedZedF9P() as dev:  # streaming "no fix" NMEA at 10 Hz while it is configured
        rc = main(["flash", "gnss", "--port", dev.path, "--rate-hz", "5", "--nmea", "GGA,RMC,VTG,GST"])
        out = capsys.readouterr().out
        period = dev.meas_period_ms
    assert rc == 0
    plan = GnssConfigPlan(rate_hz=5.0, nmea={"GGA": 1, "RMC": 1, "VTG": 1, "GST": 1})
    intended = plan.expected_config()
    # what the receiver received, decoded again from the raw bytes with pyubx2
    raw = _frames_sent(dev)
    assert raw == [m.serialize() for m in plan.messages()]
    assert decode_valset(raw) == intended
    assert intended["CFG_RATE_MEAS"] == 200 and intended["CFG_RATE_NAV"] == 1 and intended["CFG_NMEA_HIGHPREC"] == 1
    for iface in ("USB", "UART1"):
        for name in ("GGA", "RMC", "VTG", "GST"):
            assert intended[f"CFG_MSGOUT_NMEA_ID_{name}_{iface}"] == 1
        for name in ("GLL", "GSA", "GSV", "ZDA"):
            assert intended[f"CFG_MSGOUT_NMEA_ID_{name}_{iface}"] == 0
    for r in dev.received:
        assert r.identity == "CFG-VALSET" and r.reply == "ACK" and not r.error
        assert (r.parsed.ram, r.parsed.bbr, r.parsed.flash) == (1, 1, 1)  # saved to flash
    assert dev.layers["Flash"] == dev.layers["BBR"] == dev.layers["RAM"] == intended
    assert period == 200 and dev.msg_rates["GSV"] == 0 and dev.msg_rates["GGA"] == 1
    # the report: one line per message with its outcome, and the exact keys
    assert out.count(" ACK ") == 3 and "1/3 measurement rate" in out and "3/3 NMEA high precision" in out
    assert "CFG_RATE_MEAS=200" in out and "CFG_MSGOUT_NMEA_ID_GST_UART1=1" in out
    assert "saved to flash" in out


def test_no_save_writes_the_ram_layer_only(capsys):
    with SimulatedZedF9P() as dev:
        rc = main(["flash", "gnss", "--port", dev.path, "--no-save", "--nmea", "GGA,GSV:5", "--interfaces", "usb"])
    assert rc == 0
    assert all((r.parsed.ram, r.parsed.bbr, r.parsed.flash) == (1, 0, 0) for r in dev.received)
    assert dev.layers["Flash"] == {} and dev.layers["BBR"] == {}
    assert dev.layers["RAM"]["CFG_MSGOUT_NMEA_ID_GSV_USB"] == 5
    assert not any(k.endswith("_UART1") for k in dev.layers["RAM"])
    assert "RAM only" in capsys.readouterr().out


def test_after_flashing_the_driver_streams_at_the_new_rate():
    rng = np.random.default_rng(11)
    world = World.from_map(make_block_map(), SimConfig.default(), rng)
    run = simulate_run(world, row_traversal(world, 1, 1, rng), world.config, rng)
    with SimulatedZedF9P(run) as dev:
        assert main(["flash", "gnss", "--port", dev.path, "--rate-hz", "5", "--nmea", "GGA,RMC"]) == 0
        source = GnssNmeaSource(dev.path)
        thread = SensorThread(source)
        fixes, enough = [], threading.Event()
        thread.add_listener(lambda f: (fixes.append(f), len(fixes) >= 12 and enough.set()))
        thread.start()
        assert enough.wait(6.0)
        assert thread.stop()
        sent = {round(s.epoch.device_time_s, 3): s for s in dev.sent}
    times = np.array([f.device_time_s for f in fixes[1:]])
    assert np.allclose(np.diff(times), 0.2, atol=1e-6)  # 5 Hz
    receipts = np.array([f.receipt_s for f in fixes[1:]])
    assert 4.0 <= (len(receipts) - 1) / (receipts[-1] - receipts[0]) <= 6.0
    for f in fixes:
        e = sent[round(f.device_time_s, 3)].epoch
        assert abs(f.lat_deg - e.lat_deg) <= 1e-7 and abs(f.lon_deg - e.lon_deg) <= 1e-7
        assert f.lat_sd_m is None  # GST turned off
    assert set(source.stats()["sentences"]) <= {"GGA", "RMC"}


def test_a_nak_is_reported_and_exits_non_zero_without_a_traceback(capsys):
    with SimulatedZedF9P(nak_keys={"CFG_MSGOUT_NMEA_ID_GST_UART1"}) as dev:
        rc = main(["flash", "gnss", "--port", dev.path])
    cap = capsys.readouterr()
    assert rc == 3
    replies = [r.reply for r in dev.received]
    assert replies == ["ACK", "NAK", "ACK"]
    assert "refused" in dev.received[1].error
    lines = [ln for ln in cap.out.splitlines() if ln.lstrip()[:2] in ("1/", "2/", "3/")]
    assert [ln.split()[-3] for ln in lines] == ["ACK", "NAK", "ACK"]
    assert "refused 1 of 3 configuration messages (NAK: NMEA messages)" in cap.err
    assert "Traceback" not in cap.err + cap.out
    # nothing of the refused message was applied
    assert not any(k.startswith("CFG_MSGOUT") for k in dev.layers["Flash"])
    assert dev.layers["Flash"]["CFG_RATE_MEAS"] == 100


def test_a_silent_receiver_times_out_with_a_clear_error_from_the_real_cli():
    with SimulatedZedF9P(respond=False) as dev:
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "seetree_appliance", "flash", "gnss", "--port", dev.path,
                               "--timeout-s", "0.3"], capture_output=True, text=True, timeout=60, check=False)
        elapsed = time.monotonic() - t0
        received = len(dev.received)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.count(" timeout ") == 3
    assert "no answer within 0.3 s to 3 of 3 configuration messages" in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("seetree: error: gnss ")
    assert received == 3 and elapsed < 20.0


def test_a_missing_port_and_bad_arguments_are_clear_errors(tmp_path, capsys):
    assert main(["flash", "gnss", "--port", str(tmp_path / "ttyNOPE")]) == 3
    assert "port not found" in capsys.readouterr().err
    assert main(["flash", "gnss", "--port", "x", "--rate-hz", "50"]) == 2
    assert "1..25 Hz" in capsys.readouterr().err
    assert main(["flash", "gnss", "--port", "x", "--nmea", "GGA,FOO"]) == 2
    assert "unknown NMEA message 'FOO'" in capsys.readouterr().err
    assert main(["flash", "gnss"]) == 2
    assert "--port is required" in capsys.readouterr().err


def test_dry_run_prints_the_exact_keys_and_bytes(capsys):
    assert main(["flash", "gnss", "--dry-run", "--rate-hz", "8"]) == 0
    out = capsys.readouterr().out
    assert "CFG_RATE_MEAS=125" in out and "CFG_NMEA_HIGHPREC=1" in out and "b5 62 06 8a" in out


def test_the_simulated_receiver_answers_legacy_messages_and_naks_the_rest():
    import serial
    from pyubx2 import POLL, SET, UBXMessage

    messages = [
        ("ACK", UBXMessage("CFG", "CFG-RATE", SET, measRate=250, navRate=1, timeRef=0).serialize()),
        ("ACK", UBXMessage("CFG", "CFG-MSG", SET, msgClass=0xF0, msgID=0x07, rateUSB=0).serialize()),
        ("ACK", UBXMessage("CFG", "CFG-CFG", SET, saveMask=b"\x1f\x1f\x00\x00", devBBR=1, devFlash=1).serialize()),
        ("NAK", UBXMessage("MON", "MON-VER", POLL).serialize()),                              # not simulated
        ("NAK", UBXMessage.config_set(1, 0, [(0x20FF0001, b"\x03")]).serialize()),                   # unknown key
        ("NAK", UBXMessage.config_set(1, 0, [("CFG_RATE_MEAS", 5)]).serialize()),               # out of range
    ]
    corrupt = bytearray(UBXMessage.config_set(1, 0, [("CFG_RATE_MEAS", 100)]).serialize())
    corrupt[-1] ^= 0xFF
    messages.append(("NAK", bytes(corrupt)))                                                     # bad checksum
    with SimulatedZedF9P() as dev:
        port = serial.Serial(dev.path, 115200, timeout=0.05)
        try:
            reader = AckReader()
            port.write(b"$PUBX,40,GLL,0,0,0,0*5C\r\n")  # text a host may send: ignored, no reply
            for i, (_, raw) in enumerate(messages):
                port.write(raw)
                assert dev.wait_received(i + 1, 2.0)
            replies = []
            deadline = time.monotonic() + 3.0
            while len(replies) < len(messages) and time.monotonic() < deadline:
                replies += reader.feed(port.read(256))
        finally:
            port.close()
    assert [r[0] for r in replies] == [want for want, _ in messages]
    assert [(r.identity, r.reply) for r in dev.received][:4] == [
        ("CFG-RATE", "ACK"), ("CFG-MSG", "ACK"), ("CFG-CFG", "ACK"), ("MON-VER", "NAK")]
    assert dev.meas_period_ms == 250 and dev.msg_rates["GST"] == 0
    assert dev.layers["Flash"]["CFG_RATE_MEAS"] == 250
    assert dev.ignored_bytes > 0


def test_the_ack_reader_finds_acks_among_nmea_and_skips_corrupt_frames():
    from pyubx2 import GET, UBXMessage

    ack = UBXMessage("ACK", "ACK-ACK", GET, clsID=0x06, msgID=0x8A).serialize()
    nak = UBXMessage("ACK", "ACK-NAK", GET, clsID=0x06, msgID=0x8A).serialize()
    bad = bytearray(ack)
    bad[-2] ^= 1
    stream = nmea_sentence("GNGGA,,,,,,0,00,99.99,,,,,,") + bytes(bad) + ack[:5]
    r = AckReader()
    assert r.feed(stream) == []
    assert r.feed(ack[5:] + nmea_sentence("GNRMC,,V,,,,,,,,,,N,V") + nak) == [("ACK", 6, 0x8A), ("NAK", 6, 0x8A)]


def test_plan_parsing():
    assert parse_nmea_spec("gga, RMC:2,") == {"GGA": 1, "RMC": 2}
    assert parse_interfaces("usb,UART1,usb") == ("USB", "UART1")
    for bad in ("", "GGA:0", "GGA:x", "XYZ"):
        with pytest.raises(ValueError):
            parse_nmea_spec(bad)
    with pytest.raises(ValueError):
        parse_interfaces("USB,SPI9")
    plan = GnssConfigPlan(rate_hz=10.0, save=False, high_precision=False)
    assert [m.label for m in plan.messages()] == ["measurement rate", "NMEA messages"]
    assert plan.layers == 1 and plan.meas_ms == 100


def test_flashing_a_port_the_driver_holds_says_so(capsys):
    with SimulatedZedF9P() as dev:
        source = GnssNmeaSource(dev.path)
        source.open(time.monotonic)
        try:
            assert main(["flash", "gnss", "--port", dev.path]) == 3
        finally:
            source.close()
    err = capsys.readouterr().err
    assert "port is in use by another program" in err and "seetree service" in err
