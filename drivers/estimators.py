"""Counter processing of the drivers: unwrapping the boards' 32-bit registers and M/T rate estimation.

Section 7.4: an incremental sensor's velocity uncertainty tends to infinity at zero speed and to zero at
infinite speed. The M/T method handles both ends: counts are divided by the time between edges (the board
latches each counter's last edge time), so a rate is exact to the 1 us edge timing instead of +-1 count per
window. The window (``window_s``) ends at the last edge; its start count is interpolated between the edge
records around it, so at low speed it effectively widens to the last count period. With no edge for
``timeout_s`` the rate is zero, and while no edge comes the rate is bounded by one count over the time since
the last edge (it decays when the motion stops instead of holding the last value). The estimate is the mean
rate over its window: the rate about half a window before the last edge.
"""

from __future__ import annotations

from collections import deque


class CounterUnwrap:
    """A wrapping ``bits``-bit counter register to an unbounded count (the register started at 0)."""

    def __init__(self, bits: int = 32):
        self.bits = bits
        self.mod = 1 << bits
        self.half = 1 << (bits - 1)
        self.raw = None
        self.count = 0

    def delta(self, raw_new: int, raw_old: int) -> int:
        """Signed difference of two register values (|difference| < 2^(bits-1))."""
        d = (int(raw_new) - int(raw_old)) % self.mod
        return d - self.mod if d >= self.half else d

    def update(self, raw: int) -> int:
        mod = self.mod
        raw = int(raw) % mod
        if self.raw is None:
            self.count = raw - mod if raw >= self.half else raw
        else:
            d = (raw - self.raw) % mod                       # delta(raw, self.raw), inline (every period)
            self.count += d - mod if d >= self.half else d
        self.raw = raw
        return self.count


class EdgeRate:
    """M/T rate [counts/s] of a counter from (count, time of its last edge) observations.

    ``update`` feeds one observation per poll and returns the rate over the default window; ``estimate``
    gives the rate over any window up to ``history_s`` (a 1 s window gives the mean of the second before
    the last edge).
    """

    def __init__(self, window_s: float, timeout_s: float, history_s: float = 2.0, max_history: int = 8192):
        if not 0.0 < window_s < timeout_s:
            raise ValueError(f"need 0 < window_s < timeout_s; got {window_s}, {timeout_s}")
        self.window_s = window_s
        self.timeout_s = timeout_s
        self.history_s = max(history_s, window_s + timeout_s)
        self.edges: deque[tuple[float, int]] = deque(maxlen=max_history)
        self.now = None
        self.rate = 0.0

    def reset(self) -> None:
        self.edges.clear()
        self.now = None
        self.rate = 0.0

    def update(self, count: int, edge_s: float | None, now_s: float) -> float:
        """Feed one observation: the count now, the time its last edge came (None: no edge yet), the time now."""
        e = self.edges
        if edge_s is not None and (not e or edge_s != e[-1][0] or count != e[-1][1]):
            if e and edge_s < e[-1][0]:          # the board restarted: forget the past
                e.clear()
            e.append((edge_s, int(count)))
        while len(e) > 1 and now_s - e[0][0] > self.history_s:
            e.popleft()
        self.now = now_s
        self.rate = self.estimate()
        return self.rate

    def estimate(self, window_s: float | None = None) -> float:
        """Rate over the ``window_s`` (default: the configured window) that ends at the last edge.

        The count at the window's start is interpolated between the two edge records around it (the motion
        taken as steady between records), so the window has its nominal length whatever the edge spacing;
        where edges are sparser than the window it reduces to the counts between the last two edges. Two
        records farther apart than the timeout mean the counter was at rest between them: the window then
        starts at the first edge after the rest (a single edge after rest gives no rate).
        """
        w = self.window_s if window_s is None else float(window_s)
        e = self.edges
        if len(e) < 2:
            return 0.0
        t_last, c_last = last = e[-1]
        since = self.now - t_last
        if since > self.timeout_s:
            return 0.0
        t_start = t_last - w
        # a: the newest record at or before the window start, b the one after it (a None: the history is
        # shorter than w); the records from the newest back, without indexing the deque
        a, b = None, last
        records = reversed(e)
        next(records)
        for r in records:
            if r[0] <= t_start:
                a = r
                break
            b = r
        if a is None:
            t_a, c_a = b
            rate = (c_last - c_a) / (t_last - t_a) if t_last > t_a else 0.0
        else:
            (t_a, c_a), (t_b, c_b) = a, b
            if t_b - t_a > self.timeout_s:                 # at rest before t_b: start there
                rate = (c_last - c_b) / (t_last - t_b) if t_last > t_b else 0.0
            else:
                c_start = c_a + (c_b - c_a) * (t_start - t_a) / (t_b - t_a)
                rate = (c_last - c_start) / w
        if since > 0.0 and abs(rate) * since > 1.0:      # no edge for longer than a count period: slower now
            rate = (1.0 if rate > 0 else -1.0) / since
        return rate
