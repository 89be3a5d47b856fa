"""Bus statistics: frames and bytes per second, and the load the frames would make on a real CAN FD bus
(each frame's time on the bus: ``machine.can.timing``; ``load`` without dynamic stuff bits, ``load_worst``
with their worst case).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from machine.can.timing import DATA_BITRATE, NOMINAL_BITRATE, frame_bits


@dataclass
class BusStatistics:
    """What a node has seen on the bus (its own frames and the others'), totals and over a window."""

    window_s: float
    tx_frames: int                  # totals since the bus was opened
    rx_frames: int
    tx_bytes: int
    rx_bytes: int
    malformed: int                  # transport payloads that were not frames (ignored)
    overruns: int                   # received frames dropped because the receive queue was full
    frames_per_s: float             # over the window, tx + rx
    bytes_per_s: float
    tx_frames_per_s: float
    rx_frames_per_s: float
    load: float                     # fraction of the nominal CAN FD bus (no dynamic stuffing)
    load_worst: float               # with worst-case dynamic stuffing
    latency_us_p50: float           # receive time minus the sender's timestamp, received frames in the window
    latency_us_p99: float
    latency_us_max: float
    bitrate: float
    data_bitrate: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class StatisticsCounter:
    """Thread-safe counters in buckets of ``bucket_s`` (kept for ``history_s``)."""

    def __init__(self, bitrate: float = NOMINAL_BITRATE, data_bitrate: float = DATA_BITRATE,
                 bucket_s: float = 0.1, history_s: float = 10.0):
        self.bitrate = float(bitrate)
        self.data_bitrate = float(data_bitrate)
        self.bucket_s = bucket_s
        self.n_buckets = max(2, int(round(history_s / bucket_s)))
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._buckets: dict[int, list] = {}
        self.tx_frames = self.rx_frames = self.tx_bytes = self.rx_bytes = 0
        self.malformed = 0
        self.overruns = 0
        self._times: dict[tuple, tuple[float, float]] = {}   # (length, ext, fd, brs) -> bus time, worst
        self._samples: dict[tuple, tuple] = {}                 # a sample's frames -> its totals

    def _time(self, length: int, extended: bool, fd: bool, brs: bool) -> tuple[float, float]:
        nb, db, nbw, dbw = frame_bits(length, extended, fd, brs)
        return nb / self.bitrate + db / self.data_bitrate, nbw / self.bitrate + dbw / self.data_bitrate

    def _bucket(self, now: float) -> list:
        k = int((now - self._t0) / self.bucket_s)
        b = self._buckets.get(k)
        if b is None:
            # [tx frames, rx frames, tx bytes, rx bytes, bus time, bus time worst, latencies]
            b = self._buckets[k] = [0, 0, 0, 0, 0.0, 0.0, []]
            old = k - self.n_buckets
            for key in [key for key in self._buckets if key <= old]:
                del self._buckets[key]
        return b

    def count(self, tx: bool, length: int, extended: bool, fd: bool, brs: bool,
              latency_s: float | None = None, now: float | None = None) -> None:
        """One frame sent (``tx``) or received (with its one-way latency)."""
        self.count_many(tx, ((int(length), bool(extended), bool(fd), bool(brs)),),
                        None if latency_s is None else (latency_s,), now)

    def count_many(self, tx: bool, frames, latencies=None, now: float | None = None) -> None:
        """``count`` for the frames of one transport sample: ``frames`` holds (length, extended, fd, brs) per
        frame, ``latencies`` (received frames) their one-way latencies [s]. Counted at once, the same small
        work every call (this runs every I/O period on both sides of the bus: work put off to every n-th call
        would make that period late): a sample's totals are computed once per kind of sample."""
        if now is None:
            now = time.monotonic()
        key = frames if type(frames) is tuple else tuple(frames)
        agg = self._samples.get(key)
        if agg is None:
            agg = self._sample_totals(key)
        n, nbytes, t, tw = agg
        with self._lock:
            b = self._bucket(now)
            if tx:
                b[0] += n
                b[2] += nbytes
                self.tx_frames += n
                self.tx_bytes += nbytes
            else:
                b[1] += n
                b[3] += nbytes
                self.rx_frames += n
                self.rx_bytes += nbytes
                if latencies:
                    b[6].extend(latencies)
            b[4] += t
            b[5] += tw

    def _sample_totals(self, key: tuple) -> tuple[int, int, float, float]:
        """(frames, bytes, bus time, worst-case bus time) of a sample of these frames (kept: a bus carries few
        kinds of sample)."""
        t = tw = 0.0
        nbytes = 0
        for f in key:
            tt = self._times.get(f)
            if tt is None:
                tt = self._times[f] = self._time(*f)
            t += tt[0]
            tw += tt[1]
            nbytes += f[0]
        if len(self._samples) >= 4096:
            self._samples.clear()
        agg = self._samples[key] = (len(key), nbytes, t, tw)
        return agg

    def count_malformed(self) -> None:
        with self._lock:
            self.malformed += 1

    def count_overrun(self) -> None:
        with self._lock:
            self.overruns += 1

    def snapshot(self, window_s: float = 1.0) -> BusStatistics:
        """Totals, and rates over the last ``window_s`` of completed buckets (or since opening, if shorter)."""
        now = time.monotonic()
        with self._lock:
            cur = int((now - self._t0) / self.bucket_s)
            n = max(1, min(int(round(window_s / self.bucket_s)), self.n_buckets - 1))
            first = max(0, cur - n)
            keys = [k for k in self._buckets if first <= k < cur]
            if cur == 0:                                  # younger than one bucket: use what there is
                keys, span = [0] if 0 in self._buckets else [], max(now - self._t0, 1e-9)
            else:
                span = (cur - first) * self.bucket_s
            acc = [0, 0, 0, 0, 0.0, 0.0]
            lat: list[float] = []
            for k in keys:
                b = self._buckets[k]
                for i in range(6):
                    acc[i] += b[i]
                lat.extend(b[6])
            totals = (self.tx_frames, self.rx_frames, self.tx_bytes, self.rx_bytes, self.malformed, self.overruns)
        if lat:
            a = np.asarray(lat) * 1e6
            p50, p99, pmax = float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())
        else:
            p50 = p99 = pmax = float("nan")
        return BusStatistics(
            window_s=span, tx_frames=totals[0], rx_frames=totals[1], tx_bytes=totals[2], rx_bytes=totals[3],
            malformed=totals[4], overruns=totals[5],
            frames_per_s=(acc[0] + acc[1]) / span, bytes_per_s=(acc[2] + acc[3]) / span,
            tx_frames_per_s=acc[0] / span, rx_frames_per_s=acc[1] / span,
            load=acc[4] / span, load_worst=acc[5] / span,
            latency_us_p50=p50, latency_us_p99=p99, latency_us_max=pmax,
            bitrate=self.bitrate, data_bitrate=self.data_bitrate)
