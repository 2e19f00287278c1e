"""A simulated vehicle bridge: sends a simulated drive's wheel odometry as $SEEWO lines over UDP.

    sender = WheelUdpSender(sim_run.wheel, ("127.0.0.1", port)).start()   # paced at the sim's rate
    ...
    sender.stop()

The lines are exactly what `sensors.wheel` documents, so the real driver reads them. Pacing
follows the drive's own sample times from when the sender starts (`realtime=True`), or
sends everything at once (`realtime=False`, for tests that only check content).
`count` limits the drive to its first samples; `start_s` starts it at that drive time (a
restarted appliance on a vehicle that carries on from where it was). `unplug(samples)` drops
the next `samples` samples, as a disconnected bridge would (the driver sees silence). `inject(raw)` sends arbitrary bytes as one datagram (garbage, a bad checksum).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from seetree_appliance.sensors.wheel import format_line
from seetree_appliance.sim.sensors import WheelOdometry as SimWheel


class WheelUdpSender:
    def __init__(self, wheel: SimWheel, target: tuple[str, int], *, realtime: bool = True,
                 lines_per_datagram: int = 1, count: int | None = None, start_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.wheel = wheel
        self.count = len(wheel.t_s) if count is None else min(int(count), len(wheel.t_s))
        self.first = min(self.count, int(np.searchsorted(wheel.t_s, start_s - 1e-9)))  # the first sample sent
        self.target = target
        self.realtime = realtime
        self.lines_per_datagram = max(1, int(lines_per_datagram))
        self._clock = clock
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.sent = 0
        self.dropped = 0
        self._drop_next = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="sim:wheel", daemon=True)

    def start(self) -> "WheelUdpSender":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> bool:
        self._stop.set()
        self._thread.join(timeout_s)
        self._sock.close()
        return not self._thread.is_alive()

    def unplug(self, samples: int) -> None:
        """Send nothing for the next `samples` samples of the drive (a pulled cable)."""
        with self._lock:
            self._drop_next += max(0, int(samples))

    def inject(self, raw: bytes) -> None:
        self._sock.sendto(raw, self.target)

    def line(self, i: int) -> bytes:
        w = self.wheel
        return format_line(float(w.t_s[i]), float(w.v_mps[i]), float(w.yaw_rate_rps[i]))

    def _run(self) -> None:
        t0 = self._clock()
        n = self.count
        i = first = self.first
        try:
            while i < n and not self._stop.is_set():
                if self.realtime:
                    wait = t0 + float(self.wheel.t_s[i] - self.wheel.t_s[first]) - self._clock()
                    if wait > 0 and self._stop.wait(wait):
                        break
                j = min(n, i + self.lines_per_datagram)
                with self._lock:
                    drop = min(self._drop_next, j - i)
                    self._drop_next -= drop
                if drop:
                    self.dropped += drop
                    i += drop
                    continue
                self._sock.sendto(b"".join(self.line(k) for k in range(i, j)), self.target)
                self.sent += j - i
                i = j
        except OSError:
            pass  # the socket was closed by stop()
        finally:
            self.finished.set()
