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

from bisect import bisect_right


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
    the last edge). The edge records (``edges``: (time, count), oldest first, at most ``max_history``) are
    kept as two lists from ``_lo`` on, so that a window's start is one binary search (``bisect``).
    """

    def __init__(self, window_s: float, timeout_s: float, history_s: float = 2.0, max_history: int = 8192):
        if not 0.0 < window_s < timeout_s:
            raise ValueError(f"need 0 < window_s < timeout_s; got {window_s}, {timeout_s}")
        self.window_s = window_s
        self.timeout_s = timeout_s
        self.history_s = max(history_s, window_s + timeout_s)
        self.max_history = int(max_history)
        self._t: list[float] = []                 # edge times [s], non-decreasing (an earlier one clears them)
        self._c: list[int] = []                   # the count at each
        self._lo = 0                              # the oldest record kept
        self._version = 0                         # counts the changes of the records
        self._window = (-1, 0.0, 0.0)             # (version, window, its rate before the no-edge bound)
        self.now = None
        self.rate = 0.0

    @property
    def edges(self) -> list[tuple[float, int]]:
        """The edge records kept, oldest first."""
        return list(zip(self._t[self._lo:], self._c[self._lo:]))

    def reset(self) -> None:
        self._t, self._c, self._lo = [], [], 0
        self._version += 1
        self.now = None
        self.rate = 0.0

    def update(self, count: int, edge_s: float | None, now_s: float) -> float:
        """Feed one observation: the count now, the time its last edge came (None: no edge yet), the time now."""
        t, c, lo = self._t, self._c, self._lo
        if edge_s is not None and (len(t) == lo or edge_s != t[-1] or count != c[-1]):
            if len(t) > lo and edge_s < t[-1]:     # the board restarted: forget the past
                t.clear()
                c.clear()
                lo = 0
            t.append(edge_s)
            c.append(int(count))
            if len(t) - lo > self.max_history:
                lo += 1
            self._version += 1
        n, h = len(t), self.history_s
        while n - lo > 1 and now_s - t[lo] > h:
            lo += 1
        if lo > 1024 and 2 * lo > n:              # drop the forgotten records now and then
            del t[:lo], c[:lo]
            lo = 0
        if lo != self._lo:
            self._lo = lo
            self._version += 1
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
        t, lo = self._t, self._lo
        n = len(t)
        if n - lo < 2:
            return 0.0
        since = self.now - t[-1]
        if since > self.timeout_s:
            return 0.0
        if window_s is None:                      # the default window's rate changes with the records only
            version, w, rate = self._window
            if version != self._version or w != self.window_s:
                rate = self._over(self.window_s)
                self._window = (self._version, self.window_s, rate)
        else:
            rate = self._over(float(window_s))
        if since > 0.0 and abs(rate) * since > 1.0:      # no edge for longer than a count period: slower now
            rate = (1.0 if rate > 0 else -1.0) / since
        return rate

    def _over(self, w: float) -> float:
        """The rate over the window of ``w`` ending at the last edge, before the no-edge bound (two records at
        least)."""
        t, c, lo = self._t, self._c, self._lo
        n = len(t)
        t_last, c_last = t[-1], c[-1]
        t_start = t_last - w
        j = bisect_right(t, t_start, lo, n - 1) - 1
        # t[j] is the newest record at or before the window start (j < lo: the history is shorter than w)
        if j < lo:
            t_a, c_a = t[lo], c[lo]
            rate = (c_last - c_a) / (t_last - t_a) if t_last > t_a else 0.0
        else:
            t_a, c_a, t_b, c_b = t[j], c[j], t[j + 1], c[j + 1]
            if t_b - t_a > self.timeout_s:                 # at rest before t_b: start there
                rate = (c_last - c_b) / (t_last - t_b) if t_last > t_b else 0.0
            else:
                c_start = c_a + (c_b - c_a) * (t_start - t_a) / (t_b - t_a)
                rate = (c_last - c_start) / w
        return rate
