"""Input faults (issue #8, docs/reliability.md): fuzzed NMEA and SHTP on the running appliance's
simulated lines, malformed maps, configs and models given to `seetree run`, and property tests of
the NMEA and SHTP parsers on arbitrary bytes (hypothesis)."""

from __future__ import annotations

import contextlib
import math
import random
import signal
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from faults_live import results
from seetree_appliance.errors import ModelError
from seetree_appliance.selftest import input_faults as inputs
from seetree_appliance.sensors.bno08x import Bno08xSource, ShtpUart, _uart_library
from seetree_appliance.sensors.gnss_nmea import EpochMerger, GnssNmeaSource
from seetree_appliance.sensors.samples import GnssFix, Orientation

pytestmark = pytest.mark.faults

HANG_S = 2.0  # one example taking this long is a hang
REASONS = ("bad_checksums", "unparsable", "garbage_lines", "garbage_prefixes")


@contextlib.contextmanager
def no_hang(seconds: float = HANG_S):
    """TimeoutError in this (the main) thread if the block runs longer than `seconds`."""
    def expired(signum, frame):
        raise TimeoutError(f"still running after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


VALID_NMEA = [
    "$GNGGA,120000.00,4616.83070,N,11940.80740,W,4,12,0.60,250.0,M,-19.0,M,1.0,0000*7D",
    "$GNRMC,120000.00,A,4616.83070,N,11940.80740,W,0.78,32.0,131226,,,R,V*0A",
    "$GNVTG,32.0,T,,M,0.78,N,1.44,K,R*2A",
    "$GNGST,120000.00,0.02,0.02,0.02,0.0,0.01,0.01,0.02*43",
]
VALID_NMEA = [f"${b}*{inputs.nmea_checksum(b)}" for b in (s[1:s.rindex('*')] for s in VALID_NMEA)]


def test_the_valid_sentences_parse_into_one_fix():
    merger = EpochMerger()
    fixes = [f for line in VALID_NMEA for f in merger.feed(line, 1.0, 1.0)]
    fixes += [f for f in [merger.poll_idle(10.0)] if f is not None]
    assert len(fixes) == 1 and fixes[0].fix_quality == 4 and abs(fixes[0].lat_deg - 46.280512) < 1e-5
    assert sum(merger.counts[k] for k in REASONS) == 0


def _check_fix(fix: GnssFix) -> None:
    assert isinstance(fix, GnssFix)
    for v in (fix.lat_deg, fix.lon_deg, fix.speed_mps, fix.hdop):
        assert v is None or isinstance(v, float)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=800))
def test_the_nmea_driver_takes_any_bytes(data):
    """Arbitrary bytes on the line: the driver never raises (its documented behaviour: count and
    skip), never hangs, and what it hands on is a GnssFix."""
    source = GnssNmeaSource("/dev/fuzz")
    with no_hang():
        source._take(data, 5.0, 5.0)
        idle = source._merger.poll_idle(1e9)
    for fix in list(source._ready) + ([idle] if idle else []):
        _check_fix(fix)
    st_ = source.stats()
    assert st_["bytes"] == len(data) and st_["fixes"] <= st_["lines"] + 1


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(VALID_NMEA))
def test_every_invalid_mutation_of_a_sentence_is_counted(seed, sentence):
    """The fault suite's oracle (`nmea_valid`) and the driver agree: a mutated sentence that cannot
    pass the checksum test is counted among the skipped lines; none raises."""
    kind, line = inputs.mutate_nmea(sentence, random.Random(seed))
    merger = EpochMerger()
    source = GnssNmeaSource("/dev/fuzz")
    source._merger = merger
    with no_hang():
        source._take(line, 1.0, 1.0)
    counted = sum(merger.counts[k] for k in REASONS) + source._overlong
    if not inputs.nmea_valid(line):
        assert counted >= 1, (kind, line)
    for fix in source._ready:
        _check_fix(fix)


# -- SHTP ------------------------------------------------------------------------------------------------
def shtp_parser() -> tuple[Bno08xSource, ShtpUart]:
    """The driver's SHTP stack with its real parsing (ShtpUart framing, adafruit_bno08x's packet
    reader and batch splitter, the driver's report decoding) and no device: the bytes a test puts
    into the UART buffer are what it reads. Only the library's power-on handshake is left out."""
    class NoHandshake(_uart_library()):
        def initialize(self) -> None:  # the reset / product-id exchange needs a device
            pass

    source = Bno08xSource(interface="uart", port="/dev/fuzz", stall_timeout_s=1e6)
    uart = ShtpUart("/dev/fuzz")
    uart.frame_mode = True
    source._uart, source._bno = uart, NoHandshake(uart)
    source._last_report_s = time.monotonic()
    return source, uart


def feed(uart: ShtpUart, data: bytes) -> None:
    """What ShtpUart._fill does with bytes read from the port."""
    uart._rx += data
    uart._fills.append((uart._rx_base + len(uart._rx), time.monotonic()))


def drain(source: Bno08xSource, uart: ShtpUart, limit: int) -> list[Orientation]:
    out = []
    for _ in range(limit):
        sample = source.read(0.0)
        if sample is None and not source._pending and uart._find_frame() is None:
            break
        if sample is not None:
            out.append(sample)
    return out


def _check_orientation(s: Orientation) -> None:
    assert isinstance(s, Orientation)
    norm2 = sum(q * q for q in s.quaternion_ijkr)
    assert 0.8 < norm2 < 1.2 and math.isfinite(s.heading_map_rad) and -math.pi <= s.heading_map_rad < math.pi


RAW_IJKR = (0, 0, 6270, 15137)  # yaw about 45 degrees, Q14


def test_a_valid_frame_gives_one_report():
    source, uart = shtp_parser()
    feed(uart, inputs.shtp_frame(3, 1, inputs.rotation_report(RAW_IJKR, 1)))
    got = drain(source, uart, 5)
    assert len(got) == 1 and abs(math.degrees(got[0].yaw_rad) - 45.0) < 0.5
    assert source.stats()["malformed_packets"] == 0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=1500))
def test_the_shtp_driver_takes_any_bytes(data):
    """Arbitrary bytes on the IMU line: no exception (a DeviceError would be the documented one:
    none comes from bytes alone), no hang, and every report handed on is a unit quaternion."""
    source, uart = shtp_parser()
    with no_hang():
        feed(uart, data)
        got = drain(source, uart, data.count(0x7E) + 3)
    for s in got:
        _check_orientation(s)
    assert uart._find_frame() is None  # everything complete was taken


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.binary(max_size=40))
def test_every_frame_that_cannot_be_a_packet_is_counted_malformed(seed, tail):
    """The fault suite's SHTP mutations: those that cannot be a packet (cut, wrong length, unknown
    channel, wrong protocol byte, huge length) are each counted as one malformed packet; a valid
    frame after them still reads."""
    kind, item, certain = inputs.mutate_shtp(RAW_IJKR, random.Random(seed))
    source, uart = shtp_parser()
    with no_hang():
        feed(uart, item + bytes((0x7E,)))
        drain(source, uart, item.count(0x7E) + 3)
        malformed = source.stats()["malformed_packets"]
        feed(uart, inputs.shtp_frame(3, 2, inputs.rotation_report(RAW_IJKR, 2)))
        after = drain(source, uart, 5)
    if certain:
        assert malformed == 1, (kind, item.hex())
    assert after and all(_check_orientation(s) is None for s in after), (kind, item.hex())


# -- the load-time trial run ---------------------------------------------------------------------------------
def test_a_model_that_computes_other_shapes_than_it_declares_is_refused_at_load(tmp_path):
    from seetree_appliance.perception import Segmenter, SegmenterConfig

    path = inputs._onnx_model(tmp_path / "liar.onnx", [1, 3, 64, 96], [("logits", [1, 3, 64, 96])],
                              actual={"logits": [1, 3, 0, 7]})
    with pytest.raises(ModelError, match=r"liar.onnx: for a \[64, 96\] px input it returned logits \[1, 3, 0, 7\]"):
        Segmenter(path, SegmenterConfig(providers=("cpu",)))
    good = inputs._onnx_model(tmp_path / "good.onnx", [1, 3, 64, 96], [("logits", [1, 3, 64, 96])])
    assert Segmenter(good, SegmenterConfig(providers=("cpu",))).segment(np.zeros((64, 96, 3), np.uint8)) == ()


# -- against the appliance (one run for this file and test_faults_network.py) ---------------------------
@pytest.mark.parametrize("name", ["nmea_fuzz", "shtp_fuzz"])
def test_fuzz_on_the_live_lines_is_skipped_and_localization_kept(name):
    r = results()[name]
    assert r.survived, r.detail
    assert r.localization_kept and r.worst_error_m <= 0.5, (r.worst_error_m, r.recovery_s, r.detail)
    assert not r.data_lost, r.detail


@pytest.mark.parametrize("name", ["malformed_map", "malformed_config", "wrong_shape_model"])
def test_bad_files_are_refused_cleanly_and_the_recording_is_untouched(name):
    r = results()[name]
    assert r.survived and r.localization_kept, r.detail
    assert not r.data_lost, r.detail
    assert r.recovery_s <= inputs.REFUSE_LIMIT_S
