"""u-blox ZED-F9P configuration over UBX (`seetree flash gnss`): build, send, wait for ACK/NAK.

The configuration is three CFG-VALSET messages (pyubx2 `UBXMessage.config_set`), sent one
at a time, each waiting for its UBX-ACK-ACK or UBX-ACK-NAK (all three acknowledge as class
0x06 id 0x8a, so they cannot be told apart if several are in flight):

1. measurement rate: CFG_RATE_MEAS = 1000 / rate_hz ms, CFG_RATE_NAV = 1 (a solution per
   measurement);
2. NMEA messages: CFG_MSGOUT_NMEA_ID_<MSG>_<IF> = N (output every N-th epoch) for each
   requested message, and 0 (off) for the other standard ones the receiver can send
   (GGA, GLL, GSA, GSV, RMC, VTG, GST, ZDA), on every interface asked for (USB, UART1);
3. NMEA high precision: CFG_NMEA_HIGHPREC = 1 (7 decimals of minutes, 1.7e-9 deg, instead
   of 5; the GNSS driver keeps every digit).

The layers are RAM + BBR + Flash (a save to flash: the settings survive a power cycle) or,
with `save=False`, RAM only (lost at the next power cycle).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pyubx2.exceptions import (
    UBXMessageError,
    UBXParseError,
    UBXStreamError,
    UBXTypeError,
)

# what pyubx2 raises on a frame it cannot decode (bad checksum, unknown type, odd payload)
UBX_ERRORS = (UBXMessageError, UBXParseError, UBXStreamError, UBXTypeError, ValueError, KeyError, IndexError,
              TypeError)
LAYER_RAM, LAYER_BBR, LAYER_FLASH = 1, 2, 4
LAYERS_SAVE = LAYER_RAM | LAYER_BBR | LAYER_FLASH
STANDARD_NMEA = ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG", "GST", "ZDA")
INTERFACES = ("USB", "UART1", "UART2")
DEFAULT_NMEA = {"GGA": 1, "RMC": 1, "VTG": 1, "GST": 1}
ACK_CLASS = 0x05
ACK_ID, NAK_ID = 0x01, 0x00
# rough sentence sizes (bytes, high-precision NMEA) for the bandwidth estimate
SENTENCE_BYTES = {"GGA": 90, "GLL": 65, "GSA": 70, "GSV": 280, "RMC": 85, "VTG": 45, "GST": 70, "ZDA": 40}


def layer_names(layers: int) -> str:
    return "+".join(name for bit, name in ((LAYER_RAM, "RAM"), (LAYER_BBR, "BBR"), (LAYER_FLASH, "Flash"))
                    if layers & bit)


def parse_nmea_spec(spec: str) -> dict[str, int]:
    """"GGA,RMC,GSV:5" -> {"GGA": 1, "RMC": 1, "GSV": 5} (every N-th epoch). ValueError if bad."""
    out: dict[str, int] = {}
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        name, _, every = part.partition(":")
        name = name.strip().upper()
        if name not in STANDARD_NMEA:
            raise ValueError(f"unknown NMEA message {name!r} (known: {', '.join(STANDARD_NMEA)})")
        try:
            n = int(every) if every else 1
        except ValueError:
            raise ValueError(f"{part!r}: the rate after ':' must be a whole number of epochs") from None
        if not 1 <= n <= 255:
            raise ValueError(f"{part!r}: the rate must be 1..255 epochs")
        out[name] = n
    if not out:
        raise ValueError("no NMEA message given")
    return out


def parse_interfaces(spec: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(p.strip().upper() for p in spec.split(",") if p.strip()))
    bad = [n for n in names if n not in INTERFACES]
    if bad or not names:
        raise ValueError(f"unknown interface(s) {', '.join(bad) or '(none)'} (known: {', '.join(INTERFACES)})")
    return names


@dataclass(frozen=True)
class PlannedMessage:
    label: str
    items: tuple[tuple[str, int], ...]  # (pyubx2 key name, value)
    layers: int

    def ubx(self):
        from pyubx2 import UBXMessage

        return UBXMessage.config_set(self.layers, 0, list(self.items))

    def serialize(self) -> bytes:
        return self.ubx().serialize()


@dataclass(frozen=True)
class GnssConfigPlan:
    rate_hz: float = 10.0
    nmea: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_NMEA))
    interfaces: tuple[str, ...] = ("USB", "UART1")
    save: bool = True
    high_precision: bool = True

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 25.0:
            raise ValueError(f"rate must be 1..25 Hz (got {self.rate_hz:g}); the ZED-F9P measures at most 25 Hz")
        bad = [k for k in self.nmea if k not in STANDARD_NMEA]
        if bad:
            raise ValueError(f"unknown NMEA message(s) {', '.join(bad)}")
        bad = [i for i in self.interfaces if i not in INTERFACES]
        if bad or not self.interfaces:
            raise ValueError(f"unknown interface(s) {', '.join(bad) or '(none)'}")

    @property
    def meas_ms(self) -> int:
        return int(round(1000.0 / self.rate_hz))

    @property
    def layers(self) -> int:
        return LAYERS_SAVE if self.save else LAYER_RAM

    def messages(self) -> list[PlannedMessage]:
        out = [PlannedMessage("measurement rate", (("CFG_RATE_MEAS", self.meas_ms), ("CFG_RATE_NAV", 1)),
                              self.layers)]
        items = tuple((f"CFG_MSGOUT_NMEA_ID_{name}_{iface}", int(self.nmea.get(name, 0)))
                      for iface in self.interfaces for name in STANDARD_NMEA)
        out.append(PlannedMessage("NMEA messages", items, self.layers))
        if self.high_precision:
            out.append(PlannedMessage("NMEA high precision", (("CFG_NMEA_HIGHPREC", 1),), self.layers))
        return out

    def expected_config(self) -> dict[str, int]:
        """Every key and value the receiver should end up with."""
        return {k: v for m in self.messages() for k, v in m.items}

    def nmea_bytes_per_s(self) -> float:
        return sum(SENTENCE_BYTES[k] / n for k, n in self.nmea.items()) * 1000.0 / self.meas_ms


@dataclass(frozen=True)
class MessageResult:
    message: PlannedMessage
    outcome: str  # "ACK", "NAK" or "timeout"
    elapsed_s: float


class AckReader:
    """Scans what the receiver sends (NMEA and UBX interleaved) for UBX-ACK-ACK/NAK frames."""

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[tuple[str, int, int]]:
        """[("ACK"|"NAK", acknowledged class, acknowledged id), ...] completed by `data`."""
        from pyubx2 import UBXReader

        self._buf += data
        out = []
        while True:
            i = self._buf.find(b"\xb5\x62")
            if i < 0:
                self._buf = self._buf[-1:] if self._buf.endswith(b"\xb5") else b""
                return out
            self._buf = self._buf[i:]
            if len(self._buf) < 6:
                return out
            length = int.from_bytes(self._buf[4:6], "little")
            if length > 4096:
                self._buf = self._buf[2:]
                continue
            if len(self._buf) < 8 + length:
                return out
            frame, self._buf = self._buf[:8 + length], self._buf[8 + length:]
            if frame[2] != ACK_CLASS or frame[3] not in (ACK_ID, NAK_ID) or length != 2:
                continue
            try:
                msg = UBXReader.parse(frame)  # checksum validated
            except UBX_ERRORS:  # a corrupted frame: as if it never came
                continue
            out.append(("ACK" if msg.identity == "ACK-ACK" else "NAK", frame[6], frame[7]))


def send_and_wait(port, message: PlannedMessage, timeout_s: float,
                  clock: Callable[[], float] = time.monotonic) -> MessageResult:
    """Write one CFG-VALSET and wait up to `timeout_s` for its ACK/NAK. `port`: a pyserial Serial."""
    raw = message.serialize()
    reader = AckReader()
    t0 = clock()
    port.write(raw)
    port.flush()
    while True:
        left = timeout_s - (clock() - t0)
        if left <= 0:
            return MessageResult(message, "timeout", clock() - t0)
        data = port.read(max(1, getattr(port, "in_waiting", 0) or 1))
        for outcome, cls_id, msg_id in reader.feed(data or b""):
            if (cls_id, msg_id) == (raw[2], raw[3]):
                return MessageResult(message, outcome, clock() - t0)


def apply_plan(port, plan: GnssConfigPlan, timeout_s: float = 1.5,
               on_result: Callable[[int, MessageResult], Any] | None = None) -> list[MessageResult]:
    """Send every message of `plan`, one at a time; report each through `on_result`."""
    try:
        port.reset_input_buffer()
    except (AttributeError, OSError):
        pass
    results = []
    for i, message in enumerate(plan.messages()):
        result = send_and_wait(port, message, timeout_s)
        results.append(result)
        if on_result is not None:
            on_result(i, result)
    return results


def decode_valset(frames: Iterable[bytes]) -> dict[str, Any]:
    """The keys and values of CFG-VALSET frames (what a receiver would apply), decoded by pyubx2."""
    from pyubx2 import SET, UBXReader

    out: dict[str, Any] = {}
    for raw in frames:
        msg = UBXReader.parse(raw, msgmode=SET)
        if msg.identity == "CFG-VALSET":
            out.update({k: v for k, v in vars(msg).items() if k.startswith("CFG_")})
    return out
