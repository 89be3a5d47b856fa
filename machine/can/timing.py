"""A CAN FD frame's time on the bus (ISO 11898-1:2015), for the bus load of the catalogue and of a run.

A frame's time is its bit count at the two bit rates of CAN FD: the arbitration phase (SOF .. BRS) and the end
(ACK, EOF, inter-frame space) at the nominal rate, the data phase (ESI, DLC, data, stuff count, CRC, CRC
delimiter) at the data rate when the frame switches bit rate (BRS), otherwise all at the nominal rate. Fixed
stuff bits of the FD CRC field are always counted; dynamic stuff bits are counted at their worst case (one per
four bits) in the ``worst`` figures only (random data stuffs little). Defaults: 1 Mbit/s arbitration, 5 Mbit/s
data, the rates of the lab's CAN FD buses.
"""

from __future__ import annotations

import functools

NOMINAL_BITRATE = 1_000_000
DATA_BITRATE = 5_000_000


@functools.lru_cache(maxsize=512)
def frame_bits(length: int, extended: bool = False, fd: bool = True, brs: bool = True) -> tuple[int, int, int, int]:
    """(bits at the nominal rate, bits at the data rate, the same two with worst-case dynamic stuffing)."""
    n = 8 * int(length)
    if not fd:
        # SOF, id (11 | 11+SRR+IDE+18), RTR, IDE/r1, r0, DLC, data, CRC 15 / CRC delimiter, ACK, ACK del, EOF, IFS
        head = (1 + 11 + 1 + 1 + 1 + 4) if not extended else (1 + 11 + 1 + 1 + 18 + 1 + 1 + 1 + 4)
        stuffable = head + n + 15
        bits = stuffable + 1 + 1 + 1 + 7 + 3
        return bits, 0, bits + (stuffable - 1) // 4, 0
    arb = (1 + 11 + 1 + 1 + 1 + 1 + 1) if not extended else (1 + 11 + 1 + 1 + 18 + 1 + 1 + 1 + 1)
    crc = 17 if length <= 16 else 21
    fixed = -(-(4 + crc) // 4)                      # fixed stuff bits: before the stuff count, then every 4 bits
    data = 1 + 4 + n + 4 + crc + fixed + 1          # ESI, DLC, data, stuff count, CRC, FSBs, CRC delimiter
    tail = 1 + 1 + 7 + 3                            # ACK, ACK delimiter, EOF, IFS
    arb_stuff = (arb - 1) // 4
    data_stuff = (5 + n) // 4
    if brs:
        return arb + tail, data, arb + arb_stuff + tail, data + data_stuff
    total = arb + tail + data
    return total, 0, total + arb_stuff + data_stuff, 0


def frame_time(length: int, extended: bool = False, fd: bool = True, brs: bool = True,
               bitrate: float = NOMINAL_BITRATE, data_bitrate: float = DATA_BITRATE,
               worst: bool = False) -> float:
    """Seconds the frame occupies the bus."""
    nb, db, nbw, dbw = frame_bits(length, extended, fd, brs)
    return (nbw / bitrate + dbw / data_bitrate) if worst else (nb / bitrate + db / data_bitrate)
