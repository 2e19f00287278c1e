"""Input faults (issue #8): fuzzed NMEA and SHTP on the running appliance's simulated lines, and
malformed maps, configs and models given to `seetree run`. docs/reliability.md has what each
one checks.

Live (the suite's one appliance):

- `nmea_fuzz`: seeded mutations of valid sentences of the vehicle's position (bit flips,
  truncations, wrong field counts and random fields with a recomputed checksum, over-long
  lines, binary bytes), written between its sentences on the GNSS line for `FUZZ_HOLD_S`. The
  driver must skip what does not parse and count why: every mutation whose checksum is wrong
  or missing, or that has no '$', or is longer than a line may be, must show up in the driver's
  counters; its thread must neither fail nor reopen the port.
- `shtp_fuzz`: seeded mutations of valid SHTP-over-UART frames (a rotation-vector report with
  the emulator's current orientation): bit flips, truncations, wrong length fields, random
  channels and report ids, huge length fields, and flag-free garbage, written between the
  emulator's frames on the IMU line. Every frame that cannot be an SHTP packet (wrong length,
  cut, unknown channel, bad protocol byte) must be counted as malformed, every garbage byte
  as garbage or inside a packet counted malformed, and the IMU must keep reporting (SHTP has
  no checksum: a flip inside a quaternion makes another valid report, which the filter absorbs).

Standalone (`seetree run` in a child process per bad file): `malformed_map`,
`malformed_config` and `wrong_shape_model`. Each bad file must be refused with exit code 2, a
one-paragraph message (`seetree: error: ...`) naming the file and, where there is one, the
field, no traceback, within `REFUSE_LIMIT_S`; a recording directory already on disk must be
left exactly as it was. For these, `localization_kept` means the refusal was clean (exit code,
message, time); `data_lost` that the recording directory changed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import re
import struct
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from seetree_appliance.selftest.common import (
    REPO_ROOT,
    FaultContext,
    LiveScenario,
    ScenarioResult,
    StandaloneScenario,
    sim_config_text,
)

FUZZ_SEED = 8
FUZZ_HOLD_S = 2.5  # how long the fuzz is fed
NMEA_MAX_LINE_BYTES = 256  # sensors/gnss_nmea.py MAX_LINE_BYTES
REFUSE_LIMIT_S = 10.0  # "within a few seconds" on a loaded 2-core machine (imports take 1-2 s)
PARALLEL_RUNS = 3  # bad-file runs at once


# -- NMEA ----------------------------------------------------------------------------------------------
def nmea_checksum(body: str) -> str:
    """The two hex digits of an NMEA sentence body (between '$' and '*')."""
    c = 0
    for ch in body.encode("ascii", "replace"):
        c ^= ch
    return f"{c:02X}"


def nmea_valid(line: bytes) -> bool:
    """Whether a line could pass the driver's checksum test: '$', a body, '*', two hex digits
    matching the XOR of the body (hex case-insensitive, as pynmea2 compares them)."""
    text = line.strip(b"\r\n")
    start = text.rfind(b"$")
    if start < 0 or len(text) > NMEA_MAX_LINE_BYTES:
        return False
    text = text[start + 1:]
    body, star, given = text.rpartition(b"*")
    if not star or len(given) != 2:
        return False
    try:
        return int(given, 16) == int(nmea_checksum(body.decode("ascii")), 16)
    except (ValueError, UnicodeDecodeError):
        return False


JUNK_FIELDS = ("", "x", "12x", "-", "nan", "inf", "-0", "99999999999999999999", "1e999", "9" * 40, "A",
               "235960.00", "9999.99999", "0000.0000", "N", "Z", ",", "*", "$", "\x7f")


def mutate_nmea(sentence: str, rng: random.Random) -> tuple[str, bytes]:
    """(kind, bytes ending in CRLF) of one mutation of a valid sentence ("$...*hh")."""
    raw = sentence.strip().encode("ascii")
    kind = rng.choice(("bitflip", "bitflip", "truncate", "fields", "random_field", "random_field", "huge",
                       "binary", "bad_checksum"))
    if kind == "bitflip":
        b = bytearray(raw)
        i = rng.randrange(1, len(b))  # not the '$': a line without one is the binary case
        b[i] ^= 1 << rng.randrange(7)  # ASCII stays 7-bit: a flip of bit 7 is the binary case
        out = bytes(b).replace(b"\n", b"\x0b").replace(b"\r", b"\x0c")  # one line stays one line
    elif kind == "truncate":
        out = raw[:rng.randrange(1, len(raw) - 1)]
    elif kind in ("fields", "random_field"):
        body = raw[1:raw.rindex(b"*")].decode("ascii").split(",")
        i = rng.randrange(1, len(body)) if len(body) > 1 else 0
        if kind == "fields":  # a field too many or too few, checksum recomputed
            if rng.random() < 0.5 and len(body) > 2:
                del body[i]
            else:
                body.insert(i, body[i])
        else:
            body[i] = rng.choice(JUNK_FIELDS) if rng.random() < 0.7 else str(rng.uniform(-1e4, 1e4))
        text = ",".join(body)
        out = f"${text}*{nmea_checksum(text)}".encode("ascii", "replace")
    elif kind == "huge":
        filler = bytes(rng.choice(b"0123456789,.") for _ in range(rng.randrange(300, 5000)))
        out = raw[:-3] + filler + raw[-3:]  # an endless sentence with its checksum at the end
    elif kind == "binary":
        out = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b"").replace(b"$", b"")
    else:  # a wrong checksum
        good = raw[-2:].decode()
        bad = f"{(int(good, 16) + rng.randrange(1, 255)) % 256:02X}"
        out = raw[:-2] + bad.encode()
    return kind, out + b"\r\n"


def nmea_fuzz_lines(sentences: list[str], n: int, seed: int = FUZZ_SEED) -> list[tuple[str, bytes]]:
    rng = random.Random(seed)
    return [mutate_nmea(rng.choice(sentences), rng) for _ in range(n)]


def _gnss_counts(ctx: FaultContext) -> dict:
    st = ctx.app.threads["gnss"].stats()
    d = st.get("driver", {})
    return {"reasons": sum(int(d.get(k, 0)) for k in ("bad_checksums", "unparsable", "garbage_lines",
                                                       "garbage_prefixes", "overlong_lines")),
            "fixes": int(d.get("fixes", 0)), "opens": int(st["opens"]), "thread_errors": int(st["errors"]),
            "dropped_bytes": int(ctx.rig.gnss.dropped_bytes)}


def _feed(ctx: FaultContext, chunks: list[bytes], write: Callable[[bytes], None]) -> None:
    """Write `chunks` spread over FUZZ_HOLD_S in a thread (the device's line is a pty: a burst
    would overflow it and the device would drop the bytes)."""
    stop = threading.Event()
    period = FUZZ_HOLD_S / max(1, len(chunks))

    def run() -> None:
        for chunk in chunks:
            if stop.is_set():
                return
            try:
                write(chunk)
            except Exception as exc:  # noqa: BLE001 -- the device refused: say so in the verdict
                ctx.state["feed_error"] = f"{type(exc).__name__}: {exc}"
                return
            stop.wait(period)  # the injection's pace, not synchronisation

    thread = threading.Thread(target=run, name="fault-fuzz-feed", daemon=True)
    ctx.state["feed"] = (thread, stop)
    thread.start()


def _stop_feed(ctx: FaultContext) -> None:
    thread, stop = ctx.state.get("feed", (None, None))
    if thread is not None:
        thread.join(FUZZ_HOLD_S + 5.0)
        stop.set()


def valid_sentences(ctx: FaultContext) -> list[str]:
    """Valid GGA, RMC, VTG and GST sentences of where the vehicle is now (the appliance's own NMEA
    encoder on its latest snapshot, as the receiver would put them), to mutate."""
    from seetree_appliance.outputs.nmea import sentences

    status = ctx.app.hub.latest()
    if status is None or status.lat_deg is None:
        raise RuntimeError("no position yet to make sentences of")
    return sentences(status, talker="GN", quality=4, types=("GGA", "RMC", "VTG", "GST"))


def _nmea_inject(ctx: FaultContext) -> None:
    lines = nmea_fuzz_lines(valid_sentences(ctx), 400)
    ctx.state["lines"] = lines
    ctx.state["before"] = _gnss_counts(ctx)
    chunks, cur = [], b""
    for _, line in lines:  # about 1 KiB per write, whole lines only
        if cur and len(cur) + len(line) > 1024:
            chunks.append(cur)
            cur = b""
        cur += line
    chunks.append(cur)
    _feed(ctx, chunks, ctx.rig.gnss.inject_garbage)


def _nmea_verdict(ctx: FaultContext) -> str | None:
    before, after = ctx.state["before"], _gnss_counts(ctx)
    lines = ctx.state["lines"]
    invalid = sum(1 for _, line in lines if not nmea_valid(line))
    kinds = {}
    for k, line in lines:
        kinds[k] = kinds.get(k, 0) + 1
    counted = after["reasons"] - before["reasons"]
    problems = []
    if ctx.state.get("feed_error"):
        problems.append(f"the fuzz could not be written: {ctx.state['feed_error']}")
    if after["dropped_bytes"] > before["dropped_bytes"]:
        problems.append(f"the device dropped {after['dropped_bytes'] - before['dropped_bytes']} fuzz bytes "
                        "(the line was full): the count below is a lower bound")
    if counted < invalid:
        problems.append(f"the driver counted {counted} skipped lines for {invalid} invalid ones")
    if after["opens"] != before["opens"] or after["thread_errors"] != before["thread_errors"]:
        problems.append(f"the GNSS port was reopened ({after['opens'] - before['opens']}) or its thread failed "
                        f"({after['thread_errors'] - before['thread_errors']} errors)")
    if after["fixes"] <= before["fixes"]:
        problems.append("no GNSS fix during or after the fuzz")
    ctx.state["note"] = (f"{len(lines)} lines ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}); "
                         f"{invalid} invalid, {counted} counted skips; {after['fixes'] - before['fixes']} fixes "
                         "meanwhile")
    return "; ".join(problems) or None


# -- SHTP ----------------------------------------------------------------------------------------------
SHTP_FLAG, SHTP_ESCAPE = 0x7E, 0x7D
MAX_GARBAGE_RUN = 300  # bytes of one flag-free garbage item


def shtp_stuff(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        out += bytes((SHTP_ESCAPE, b ^ 0x20)) if b in (SHTP_FLAG, SHTP_ESCAPE) else bytes((b,))
    return bytes(out)


def shtp_frame(channel: int, seq: int, payload: bytes, *, length: int | None = None, protocol: int = 0x01,
               end_flag: bool = True) -> bytes:
    """One SHTP packet framed for UART (flag, protocol byte, stuffed header and payload, flag);
    `length` overrides the header's length field."""
    header = struct.pack("<HBB", (len(payload) + 4) if length is None else length, channel & 0xFF, seq & 0xFF)
    return bytes((SHTP_FLAG, protocol)) + shtp_stuff(header + payload) + (bytes((SHTP_FLAG,)) if end_flag else b"")


def rotation_report(raw_ijkr: tuple[int, int, int, int], seq: int = 0, accuracy_raw: int = 100,
                    delay_ticks: int = 3) -> bytes:
    """A 0xFB base timestamp followed by one rotation-vector (0x05) report, as the BNO085 sends them."""
    status = ((delay_ticks >> 8) << 2) | 3
    return (struct.pack("<BI", 0xFB, 120) + struct.pack("<BBBBhhhh", 0x05, seq & 0xFF, status, delay_ticks & 0xFF,
                                                       *raw_ijkr) + struct.pack("<h", accuracy_raw))


def mutate_shtp(raw_ijkr: tuple[int, int, int, int], rng: random.Random) -> tuple[str, bytes, bool]:
    """(kind, bytes, certainly malformed) of one mutation of a valid rotation-vector frame."""
    seq = rng.randrange(256)
    payload = rotation_report(raw_ijkr, seq)
    kind = rng.choice(("bitflip", "bitflip", "truncate", "length", "random_channel", "random_report",
                       "random_payload", "huge_length", "protocol", "garbage"))
    if kind == "bitflip":  # no checksum in SHTP: the result may still be a valid packet
        b = bytearray(shtp_frame(3, seq, payload))
        i = rng.randrange(2, len(b) - 1)
        b[i] ^= 1 << rng.randrange(8)
        if b[i] == SHTP_FLAG:  # a flag inside splits the frame: that is the truncation case
            b[i] ^= 0x01
        return kind, bytes(b), False
    if kind == "truncate":  # cut, without its end flag: the next frame's opening flag ends it
        full = shtp_frame(3, seq, payload, end_flag=False)
        return kind, full[:rng.randrange(3, len(full) - 2)] + bytes((SHTP_FLAG,)), True
    if kind == "length":  # the header's length disagrees with the bytes in the frame
        delta = rng.choice((-9, -3, -1, 1, 2, 7, 40))
        return kind, shtp_frame(3, seq, payload, length=max(5, len(payload) + 4 + delta)), True
    if kind == "random_channel":  # SHTP has six channels (0-5)
        return kind, shtp_frame(rng.randrange(6, 256), seq, payload), True
    if kind == "random_report":  # a report id the hub never sends, in a well-formed packet
        body = bytearray(payload)
        body[5] = rng.choice((0x00, 0x30, 0x7F, 0xA0, 0xEE))
        return kind, shtp_frame(3, seq, bytes(body)), False
    if kind == "random_payload":  # random bytes with a correct length
        return kind, shtp_frame(3, seq, bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))), False
    if kind == "huge_length":
        return kind, shtp_frame(3, seq, payload, length=rng.choice((0x7FFF, 0x4000, 1100, 600))), True
    if kind == "protocol":  # not the SHTP protocol byte
        return kind, shtp_frame(3, seq, payload, protocol=rng.choice((0x00, 0x02, 0x7D, 0xAA))), True
    garbage = bytes(rng.randrange(256) for _ in range(rng.randrange(1, MAX_GARBAGE_RUN)))
    garbage = garbage.replace(bytes((SHTP_FLAG,)), b"")
    return kind, garbage, False


def shtp_fuzz_items(raw_ijkr: tuple[int, int, int, int], n: int,
                    seed: int = FUZZ_SEED) -> list[tuple[str, bytes, bool]]:
    rng = random.Random(seed)
    return [mutate_shtp(raw_ijkr, rng) for _ in range(n)]


def _imu_counts(ctx: FaultContext) -> dict:
    st = ctx.app.threads["imu"].stats()
    d = st.get("driver", {})
    return {"malformed": int(d.get("malformed_packets", 0)), "garbage": int(d.get("garbage_bytes", 0)),
            "reports": int(d.get("reports", 0)), "opens": int(st["opens"]), "thread_errors": int(st["errors"]),
            "dropped_packets": int(ctx.rig.imu.stats()["dropped_packets"])}


def _shtp_inject(ctx: FaultContext) -> None:
    log = list(ctx.rig.imu.log)
    if not log:
        raise RuntimeError("the simulated BNO085 has sent no report to mutate")
    items = shtp_fuzz_items(log[-1].raw_ijkr, 300)
    ctx.state["items"] = items
    ctx.state["before"] = _imu_counts(ctx)
    # One frame or garbage run per write, each followed by an idle flag: SHTP frames may share
    # flags, and a write the emulator could not place whole is counted (dropped_packets).
    _feed(ctx, [item + bytes((SHTP_FLAG,)) if kind != "garbage" else item for kind, item, _ in items],
          ctx.rig.imu.inject_garbage)


def _shtp_verdict(ctx: FaultContext) -> str | None:
    before, after = ctx.state["before"], _imu_counts(ctx)
    items = ctx.state["items"]
    certain = sum(1 for _, _, bad in items if bad)
    garbage = sum(len(b) for k, b, _ in items if k == "garbage")
    malformed = after["malformed"] - before["malformed"]
    counted_garbage = after["garbage"] - before["garbage"]
    kinds = {}
    for k, _, _ in items:
        kinds[k] = kinds.get(k, 0) + 1
    problems = []
    if ctx.state.get("feed_error"):
        problems.append(f"the fuzz could not be written: {ctx.state['feed_error']}")
    lost = after["dropped_packets"] - before["dropped_packets"]
    if lost:
        problems.append(f"the emulator could not write {lost} fuzz items (the line was full)")
    if malformed < certain:
        problems.append(f"the driver counted {malformed} malformed packets for {certain} frames that cannot be one")
    # A garbage run is counted byte by byte, or, when flags frame it (after a rejected frame, whose
    # closing flag may open the next one), as one more malformed packet of at most MAX_GARBAGE_RUN bytes.
    uncounted = garbage - counted_garbage - max(0, malformed - certain) * MAX_GARBAGE_RUN
    if uncounted > 0:
        problems.append(f"{uncounted} of the {garbage} garbage bytes written were counted neither as garbage "
                        "nor inside a malformed packet")
    if after["opens"] != before["opens"] or after["thread_errors"] != before["thread_errors"]:
        problems.append(f"the IMU was reopened ({after['opens'] - before['opens']}) or its thread failed "
                        f"({after['thread_errors'] - before['thread_errors']} errors)")
    if after["reports"] <= before["reports"]:
        problems.append("no rotation-vector report during or after the fuzz")
    ctx.state["note"] = (f"{len(items)} items ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}); "
                         f"{malformed} malformed counted for {certain} certain, {counted_garbage} garbage bytes "
                         f"for {garbage} written; {after['reports'] - before['reports']} reports meanwhile")
    return "; ".join(problems) or None


# -- bad files given to `seetree run` ------------------------------------------------------------------
@dataclass(frozen=True)
class BadFile:
    label: str
    make: Callable[[Path], Path]  # writes the bad file under a directory, returns its path
    words: tuple[str, ...]  # the message must name these (besides the file)


def _write(name: str, data: str | bytes) -> Callable[[Path], Path]:
    def make(d: Path) -> Path:
        p = d / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p
    return make


def _garbage_bytes(n: int, seed: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n))


def _feature(i: int, lon: float, lat: float, **props) -> dict:
    base = {"id": i, "kind": "tree", "row": 1, "width_m": 0.07}
    base.update(props)
    return {"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": {k: v for k, v in base.items() if v is not _MISSING}}


_MISSING = object()


def _geojson(features: list) -> str:
    return json.dumps({"type": "FeatureCollection", "features": features})


def _row(n: int = 4, **override) -> list:
    feats = [_feature(i + 1, -119.68 + i * 3e-5, 46.28) for i in range(n)]
    for k, v in override.items():
        feats[1]["properties"][k] = v
        if v is _MISSING:
            del feats[1]["properties"][k]
    return feats


BAD_MAPS: tuple[BadFile, ...] = (
    BadFile("empty", _write("empty.geojson", b""), ()),
    BadFile("not JSON", _write("broken.geojson", '{"type": "FeatureCollection", "features": [{"type": '), ()),
    BadFile("binary", _write("binary.geojson", _garbage_bytes(4096, 3)), ()),
    BadFile("no objects", _write("none.geojson", _geojson([])), ()),
    BadFile("missing id", _write("noid.geojson", _geojson(_row(id=_MISSING))), ("id",)),
    BadFile("wrong type", _write("width.geojson", _geojson(_row(width_m="thin"))), ("width_m",)),
    BadFile("out of range", _write("wide.geojson", _geojson(_row(width_m=5.0))), ("width_m",)),
    BadFile("latitude out of range", _write("lat.geojson", _geojson(
        [_feature(1, -119.68, 46.28), _feature(2, -119.68, 146.28)])), ("coordinates",)),
)


def _config_with(section_key_value: str | None = None, *,
                 replace: dict[str, str] | None = None) -> Callable[[str], str]:
    def edit(text: str) -> str:
        for old, new in (replace or {}).items():
            if old not in text:
                raise ValueError(f"{old!r} is not in the config")
            text = text.replace(old, new)
        if section_key_value:
            section, kv = section_key_value.split("|", 1)
            text = re.sub(rf"(?m)^(\[{re.escape(section)}\]\n)", lambda m: m.group(1) + kv + "\n", text, count=1)
        return text
    return edit


# (label, the config text from a runnable one, the words the message must hold, the file it must
# name when not the config itself)
BAD_CONFIGS: tuple[tuple, ...] = (
    ("empty (every default: no such map)", b"", (), "/etc/seetree/orchard.geojson"),
    ("not TOML", lambda t: t + "\n[camera\nfps = 15\n", ("not valid TOML",)),
    ("binary", _garbage_bytes(2048, 4), ("UTF-8",)),
    ("wrong type", _config_with("camera|fps = \"fast\"", replace={"fps = 15\n": ""}), ("[camera]", "fps")),
    ("out of range", _config_with(replace={"rate_hz = 100.0": "rate_hz = 1000.0"}), ("[imu]", "rate_hz")),
    ("unknown key", _config_with("gnss|baudrate = 9600"), ("[gnss]", "baudrate")),
    ("across keys", lambda t: t + "\n[power]\nlow_voltage_warn_v = 12.0\nlow_voltage_shutdown_v = 13.0\n",
     ("[power]", "low_voltage_shutdown_v")),
    ("missing model file", _config_with(replace={"models/trunks.onnx": "models/no-such-model.onnx"}),
     (), str(REPO_ROOT / "models" / "no-such-model.onnx")),
    ("start past the drive's end", _config_with("simulation|start_s = 86000.0"), ("[simulation]", "start_s")),
)


def _onnx_model(path: Path, input_shape: list, outputs: list[tuple[str, list]], *, input_type: str = "float",
                actual: dict[str, list] | None = None) -> Path:
    """An ONNX graph with one input `images` and constant outputs of the declared shapes (or, in
    `actual`, of other shapes than declared: what a model exported wrongly computes)."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    elem = {"float": TensorProto.FLOAT, "double": TensorProto.DOUBLE}[input_type]
    nodes, inits, outs = [], [], []
    for name, shape in outputs:
        real = (actual or {}).get(name, shape)
        value = np.zeros([d if isinstance(d, int) else 1 for d in real], np.float32)
        inits.append(numpy_helper.from_array(value, f"{name}_value"))
        nodes.append(helper.make_node("Identity", [f"{name}_value"], [name]))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shape))
    graph = helper.make_graph(nodes, "wrong_shapes", [helper.make_tensor_value_info("images", elem, input_shape)],
                              outs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def _model(name: str, *args, **kwargs) -> Callable[[Path], Path]:
    return lambda d: _onnx_model(d / name, *args, **kwargs)


BAD_MODELS: tuple[BadFile, ...] = (
    BadFile("one input channel", _model("grey.onnx", [1, 1, 240, 432], [("logits", [1, 3, 240, 432])]),
            ("[1, 3, height, width]",)),
    BadFile("float64 input", _model("double.onnx", [1, 3, 240, 432], [("logits", [1, 3, 240, 432])],
                                    input_type="double"), ("float",)),
    BadFile("rank-2 output", _model("flat.onnx", [1, 3, 240, 432], [("scores", [1, 10])]), ("decoder",)),
    BadFile("declares one shape, computes another", _model(
        "liar.onnx", [1, 3, 240, 432], [("logits", [1, 3, 240, 432])], actual={"logits": [1, 3, 0, 7]}),
        ("logits",)),
    BadFile("truncated file", lambda d: (d / "cut.onnx").write_bytes((REPO_ROOT / "models" / "trunks.onnx")
                                                                    .read_bytes()[:4096]) and d / "cut.onnx", ()),
)


def _tree_digest(directory: Path) -> dict[str, str]:
    out = {}
    for p in sorted(directory.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(directory))] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[str(p.relative_to(directory)) + "/"] = "dir"
    return out


def _seed_recording(directory: Path) -> None:
    """A recording directory as a previous run left it: a closed segment and an open one."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "seetree-000001-20261213T120000Z.mcap").write_bytes(_garbage_bytes(20000, 5))
    (directory / "seetree-000002-20261213T120100Z.mcap.part").write_bytes(_garbage_bytes(5000, 6))


def refuse_check(cmd_config: Path, cwd: Path, bad: Path, words: tuple[str, ...]) -> tuple[bool, str, float]:
    """Run `seetree run --config cmd_config`; (refused cleanly, why not / the message, seconds)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SEETREE_FAULT_", "NOTIFY_SOCKET", "WATCHDOG_"))}
    t0 = time.monotonic()
    try:
        p = subprocess.run([sys.executable, "-m", "seetree_appliance.cli", "run", "--config", str(cmd_config),
                            "--quiet"], cwd=cwd, env=env, capture_output=True, text=True, errors="replace",
                           timeout=REFUSE_LIMIT_S * 3)
    except subprocess.TimeoutExpired:
        return False, f"still running after {REFUSE_LIMIT_S * 3:g} s", math.inf
    took = time.monotonic() - t0
    err = p.stderr.strip()
    message = next((line for line in err.splitlines() if line.startswith("seetree: error: ")), "")
    problems = []
    if p.returncode != 2:
        problems.append(f"exit code {p.returncode}")
    if "Traceback" in p.stderr or "Traceback" in p.stdout:
        problems.append("a traceback")
    if not message:
        problems.append(f"no 'seetree: error:' line ({err[-300:]!r})")
    elif "\n\n" in err or len(err.splitlines()) > 1:
        problems.append(f"more than one paragraph on stderr ({err[-300:]!r})")
    if message and str(bad) not in message:
        problems.append(f"the message does not name {bad}")
    missing = [w for w in words if w not in message]
    if message and missing:
        problems.append(f"the message does not say {', '.join(map(repr, missing))}")
    if took > REFUSE_LIMIT_S:
        problems.append(f"took {took:.1f} s (limit {REFUSE_LIMIT_S:g} s)")
    return not problems, ("; ".join(problems) + f" [{message[:200]}]" if problems else message), took


def _refusals(ctx: FaultContext, name: str, cases: list[tuple[str, Callable[[Path], tuple[Path, Path]],
                                                                   tuple[str, ...]]]) -> ScenarioResult:
    """Each case makes (config to run, the bad file to be named) under its own directory."""
    work = ctx.tmp / name
    work.mkdir(parents=True, exist_ok=True)
    recordings = work / "recordings"
    _seed_recording(recordings)
    before = _tree_digest(recordings)
    prepared = []
    for i, (label, make, words) in enumerate(cases):
        d = work / f"case{i:02d}"
        d.mkdir(exist_ok=True)
        try:
            cfg, bad = make(d)
        except ImportError as exc:
            return ScenarioResult(name, False, False, False, math.inf,
                                  f"needs {exc.name} to build its bad files (pip install {exc.name})")
        prepared.append((label, cfg, bad, words, d))
    with ThreadPoolExecutor(PARALLEL_RUNS) as pool:
        outcomes = list(pool.map(lambda c: (c[0], *refuse_check(c[1], c[4], c[2], c[3])), prepared))
    after = _tree_digest(recordings)
    bad_ones = [f"{label}: {why}" for label, ok, why, _ in outcomes if not ok]
    slowest = max(t for _, _, _, t in outcomes)
    lost = after != before
    clean = not bad_ones
    detail = ("; ".join(bad_ones) if bad_ones else
              f"{len(outcomes)} bad files refused with exit 2 and a one-paragraph message, slowest {slowest:.1f} s")
    if lost:
        detail += "; the recording directory changed"
    ctx.emit("    " + "\n    ".join(f"{'ok ' if ok else 'BAD'} {label} ({t:.1f} s): {why[:150]}"
                                     for label, ok, why, t in outcomes))
    return ScenarioResult(name, clean, clean, lost, slowest, detail)


def _base_config(d: Path, recordings: Path) -> str:
    """The laptop-soak config runnable here, recording into the scenario's seeded directory."""
    text = sim_config_text(None, d)
    current = tomllib.loads(text)["recording"]["directory"]
    return text.replace(f'directory = "{current}"', f'directory = "{recordings}"', 1)


def _file_case(bad: BadFile, recordings: Path, key_line: str, key: str):
    """A refusal case: the base config with the line matching `key_line` pointing `key` at the bad file."""
    def make(d: Path) -> tuple[Path, Path]:
        path = bad.make(d)
        cfg = d / "seetree.toml"
        cfg.write_text(re.sub(key_line, f'{key} = "{path}"', _base_config(d, recordings), count=1))
        return cfg, path
    return bad.label, make, bad.words


def _malformed_map(ctx: FaultContext) -> ScenarioResult:
    recordings = ctx.tmp / "malformed_map" / "recordings"
    return _refusals(ctx, "malformed_map",
                     [_file_case(b, recordings, r'(?m)^path = "[^"]*/maps/[^"]*"', "path") for b in BAD_MAPS])


def _malformed_config(ctx: FaultContext) -> ScenarioResult:
    recordings = ctx.tmp / "malformed_config" / "recordings"

    def case(label: str, edit, words, named: str | None = None):
        def make(d: Path) -> tuple[Path, Path]:
            cfg = d / "seetree.toml"
            if isinstance(edit, bytes):
                cfg.write_bytes(edit)
            else:
                cfg.write_text(edit(_base_config(d, recordings)))
            return cfg, Path(named) if named else cfg
        return label, make, words

    cases = [case(*c) for c in BAD_CONFIGS]
    return _refusals(ctx, "malformed_config", cases)


def _wrong_shape_model(ctx: FaultContext) -> ScenarioResult:
    recordings = ctx.tmp / "wrong_shape_model" / "recordings"
    return _refusals(ctx, "wrong_shape_model",
                     [_file_case(b, recordings, r'(?m)^model = "[^"]*"', "model") for b in BAD_MODELS])


SCENARIOS: dict[str, LiveScenario | StandaloneScenario] = {s.name: s for s in (
    LiveScenario("nmea_fuzz", "400 fuzzed NMEA sentences (flips, cuts, fields, huge, binary) on the GNSS line",
                 FUZZ_HOLD_S, _nmea_inject, _stop_feed, _nmea_verdict, category="input"),
    LiveScenario("shtp_fuzz", "300 fuzzed SHTP frames (flips, cuts, lengths, channels, garbage) on the IMU line",
                 FUZZ_HOLD_S, _shtp_inject, _stop_feed, _shtp_verdict, category="input"),
    StandaloneScenario("malformed_map", "seetree run with malformed maps: refused cleanly, recording untouched",
                       _malformed_map, category="input"),
    StandaloneScenario("malformed_config", "seetree run with malformed configs: refused cleanly, recording untouched",
                       _malformed_config, category="input"),
    StandaloneScenario("wrong_shape_model", "seetree run with ONNX models of the wrong shapes: refused cleanly",
                       _wrong_shape_model, category="input"),
)}
