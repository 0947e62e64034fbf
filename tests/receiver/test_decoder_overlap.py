"""Sync: of two overlapping passing candidates, the packet wins over itself shifted by bits (issue 12).

A header followed by ones (``11111`` + data ``111...``) also matches the header alone one, two or
three bits later; where that shifted copy's trailer falls near the source's edge its check is
forgiven, and by chance (1 in 64 for 18-bit packets) its stuffed bits pass too.  With a sharp
equalizer every |soft bit| is 1, so strength cannot choose: the copy was published (two bits late,
wrong data) and the packet lost.  Synthetic, exact equalized signals, no equalizer involved.
"""

from __future__ import annotations

import numpy as np

from receiver.decoder import PacketDecoder, _render
from receiver.equalizers.base import Equalized
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams


def test_a_packet_beats_its_shifted_copy_at_the_bottom_edge():
    fr, link = Framing(data_bits=18), LinkParams()
    n = link.rows_per_chip
    rng = np.random.default_rng(0)
    dec = PacketDecoder(link, fr)
    checked = 0
    for _ in range(200):  # 200 x 18 bits of the packet at the edge; before the fix trial 43 failed
        datas = [rng.integers(0, 2, fr.data_bits) for _ in range(3)]
        datas[1][:3] = 1  # header 11111 then 111: the header alone matches 1, 2 and 3 bits later
        chips = np.concatenate([fr.packet_chips(d) for d in datas]).astype(np.float64)
        start = rng.uniform(1, 9)
        rows = int(start + 3 * fr.chips * n) + 5
        v = _render(chips, start, n, rows)  # a sharp equalizer: exact chips, read on past the edge
        row1 = start + fr.chips * n  # packet 1, the one that ends at the source's bottom edge
        lit = (0.0, row1 + fr.chips * n + 4)
        out = dec.decode(Equalized(values=v.astype(np.float32), valid=np.ones(rows, bool)), 0, 0, lit=lit)
        want = "".join(map(str, datas[1]))
        near = [p for p in out.packets if abs(p.row_exact - row1) < fr.chips * n / 2]
        assert [p.data_bits for p in near] == [want], [(p.row_exact - row1, p.data_bits) for p in near]
        assert abs(near[0].row_exact - row1) < 1.5
        checked += 1
    assert checked == 200
