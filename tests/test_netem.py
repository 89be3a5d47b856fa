"""netem-like CAN faults (hil/can/netem.py): statistics with a seed, delays, order, bursts, corruption, events."""

import math

import can
import numpy as np

from hil.can.netem import CanFaultFilter
from machine import faults as F

VALVE, SPEED, MEAS = 0x100, 0x102, 0x200


def frame(ident, seq, length=8):
    return can.Message(arbitration_id=ident, is_extended_id=False, is_fd=True,
                       data=seq.to_bytes(4, "little") + bytes(length - 4))


def seq_of(msg):
    return int.from_bytes(msg.data[:4], "little")


def stream(flt, n, ids=(VALVE, MEAS), dt=1e-3, tail=0):
    """n periods of one frame per id (seq = period), then ``tail`` empty periods; [(time, frame)] as sent."""
    out = []
    for k in range(n + tail):
        t = k * dt
        msgs = [frame(i, k) for i in ids] if k < n else []
        out += [(t, m) for m in (flt.process(msgs, t) if msgs else flt.release(t))]
    return out


def seqs(out, ident):
    return [seq_of(m) for _, m in out if m.arbitration_id == ident]


def make(*texts, seed=0):
    return CanFaultFilter(F.parse_all(cli=texts), seed)


def test_drop_fraction_is_binomial_and_only_on_its_message():
    n, p = 10000, 0.3
    flt = make(f"can_drop:ValveCommand@0,probability={p}", "skipped_step@0", "valve_stuck_open:lift.PA.1@0")
    assert [f.kind for f in flt.faults] == ["can_drop"]                   # the rest is not the bus's
    out = stream(flt, n)
    kept = len(seqs(out, VALVE))
    assert abs((n - kept) - n * p) < 4 * math.sqrt(n * p * (1 - p))
    assert seqs(out, MEAS) == list(range(n)) and seqs(out, VALVE) == sorted(seqs(out, VALVE))
    assert flt.stats() == [{"index": 0, "kind": "can_drop", "target": "ValveCommand", "frames": n, "dropped": n - kept}]
    again = stream(make(f"can_drop:ValveCommand@0,probability={p}"), n)
    other = stream(make(f"can_drop:ValveCommand@0,probability={p}", seed=1), n)
    assert seqs(again, VALVE) == seqs(out, VALVE) != seqs(other, VALVE)


def test_a_fault_only_acts_in_its_window_and_reports_its_start_and_end():
    flt = make("can_drop:0x100@0.1-0.2")
    out = stream(flt, 300)
    assert seqs(out, VALVE) == list(range(100)) + list(range(200, 300))
    ev = flt.take_events()
    assert [(e.kind, e.edge, round(e.t, 6)) for e in ev] == [("can_drop", "start", 0.1), ("can_drop", "end", 0.2)]
    assert ev[1].details == {"frames": 100, "dropped": 100} and ev[0].fields()["where"] == "bus"
    assert flt.take_events() == []


def test_faults_draw_independently():
    alone = seqs(stream(make("can_drop:ValveCommand@0,probability=0.5"), 2000), VALVE)
    with_other = seqs(stream(make("can_drop:ValveCommand@0,probability=0.5",
                                  "can_drop:MeasPressCount@0,probability=0.5"), 2000), VALVE)
    assert alone == with_other


def test_burst_loss_by_frames_and_by_time():
    out = stream(make("can_burst_loss:ValveCommand@0.1-0.45,frames=5,every_s=0.1"), 500)
    lost = sorted(set(range(500)) - set(seqs(out, VALVE)))
    assert lost == [s for b in (100, 200, 300, 400) for s in range(b, b + 5)]
    flt = make("can_burst_loss:*@0.05,burst_s=0.02")
    out = stream(flt, 200)
    for ident in (VALVE, MEAS):
        assert sorted(set(range(200)) - set(seqs(out, ident))) == list(range(50, 70))
    assert flt.stats()[0]["bursts"] == 1 and flt.stats()[0]["dropped"] == 40


def test_delay_with_jitter_stays_in_its_band_and_keeps_the_order():
    d, j = 5.0, 2.0
    flt = make(f"can_delay:MeasPressCount@0,delay_ms={d},jitter_ms={j}", seed=3)
    out = stream(flt, 2000, tail=20)
    got = [(t, seq_of(m)) for t, m in out if m.arbitration_id == MEAS]
    assert [s for _, s in got] == list(range(2000))                      # all delivered, in order
    delay = np.array([t - s * 1e-3 for t, s in got])
    assert delay.min() >= (d - j) * 1e-3 - 1e-9 and delay.max() <= (d + j) * 1e-3 + 1e-3   # + one call period
    assert delay.std() > 0.5e-3                                          # it does jitter
    assert seqs(out, VALVE) == list(range(2000))
    assert flt.pending == 0 and flt.stats()[0]["delayed"] == 2000


def test_delayed_frames_are_delivered_after_the_fault_ends():
    flt = make("can_delay:SpeedSetpoint@0-0.0015,delay_ms=10")
    sent = flt.process([frame(SPEED, 1)], 0.0)
    assert sent == [] and flt.pending == 1
    assert flt.release(0.005) == [] and flt.pending == 1
    late = flt.release(0.010)
    assert [seq_of(m) for m in late] == [1] and flt.pending == 0
    assert [seq_of(m) for m in flt.process([frame(SPEED, 2)], 0.02)] == [2]


def test_duplicate_and_reorder():
    out = stream(make("can_duplicate:ValveCommand@0"), 50)
    assert seqs(out, VALVE) == [s for k in range(50) for s in (k, k)]
    p, n, gap = 0.2, 5000, 3
    flt = make(f"can_reorder:ValveCommand@0-{n * 1e-3},probability={p},gap={gap}", seed=2)
    out = stream(flt, n + 10)
    got = seqs(out, VALVE)
    assert sorted(got) == list(range(n + 10))                             # nothing lost, nothing duplicated
    held = flt.stats()[0]["reordered"]
    assert abs(held - n * p) < 4 * math.sqrt(n * p * (1 - p))
    overtaken = [sum(x > s for x in got[max(0, i - 4 * gap):i]) for i, s in enumerate(got)]
    assert max(overtaken) <= gap                                          # at most gap later frames overtake one
    assert 0.5 * held < sum(o > 0 for o in overtaken) <= held
    assert seqs(out, MEAS) == list(range(n + 10))


def test_reorder_sends_a_held_frame_after_gap_frames_and_all_held_ones_when_it_ends():
    flt = make("can_reorder:ValveCommand@0-0.0045,probability=1,gap=2")
    got = [[seq_of(m) for m in flt.process([frame(VALVE, k)], k * 1e-3)] for k in range(7)]
    assert got == [[], [], [0], [1], [2], [3, 4, 5], [6]]
    assert flt.pending == 0


def test_corrupt_flips_one_bit_in_the_given_number_of_bytes():
    flt = make("can_corrupt:MeasPressCount@0,bytes=3", seed=7)
    out = stream(flt, 200, ids=(MEAS, VALVE))
    for (_, m), k in zip([o for o in out if o[1].arbitration_id == MEAS], range(200)):
        diff = np.frombuffer(bytes(m.data), np.uint8) ^ np.frombuffer(bytes(frame(MEAS, k).data), np.uint8)
        assert np.count_nonzero(diff) == 3 and all(bin(int(x)).count("1") == 1 for x in diff[diff != 0])
    assert seqs(out, VALVE) == list(range(200))
    assert flt.stats()[0]["corrupted"] == 200


def test_the_original_frames_are_never_modified():
    flt = make("can_corrupt:ValveCommand@0", "can_duplicate:ValveCommand@0")
    original = frame(VALVE, 9)
    before = bytes(original.data)
    out = flt.process([original], 0.0)
    assert bytes(original.data) == before and len(out) == 2 and out[0] is not out[1]
    assert before != bytes(out[0].data) != bytes(out[1].data) != before  # netem order: duplicate, then each corrupted


def test_no_fault_is_a_pass_through():
    flt = CanFaultFilter([], seed=0)
    msgs = [frame(VALVE, 1), frame(MEAS, 1)]
    assert flt.process(msgs, 0.0) == msgs and flt.release(1.0) == [] and flt.stats() == []
