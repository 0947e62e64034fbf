"""The BER scorer (docs/spec.md section 1) against hand-made truth and decoded packets."""

import json
import math

import pytest

from receiver.tools.scoring import Score, clopper_pearson, score_files, score_packets

A = "010011" * 7  # 42 data bits
B = "1" * 21 + "0" * 21
C = "0110" * 10 + "01"


def flip(bits: str, *idx: int) -> str:
    s = list(bits)
    for i in idx:
        s[i] = "1" if s[i] == "0" else "0"
    return "".join(s)


TRUTH = [
    {"frame": 0, "row": 10.4, "data_bits": A},
    {"frame": 0, "row": 640.0, "data_bits": B},
    {"frame": 1, "row": 50.0, "data_bits": C},
]


def test_exact_counts_missed_half_and_unmatched():
    decoded = [
        {"frame": 0, "row": 11, "data_bits": flip(A, 0, 41)},  # 2 errors
        {"frame": 0, "row": 640, "data_bits": B},  # exact
        # frame 1's packet is missed: 21 errors (half its 42 bits)
        {"frame": 1, "row": 300, "data_bits": flip(C, 3, 4, 5)},  # matches nothing, not a payload: false
        {"frame": 2, "row": 100, "data_bits": B},  # a transmitted payload nobody listed: extra
    ]
    s = score_packets(TRUTH, decoded)
    assert (s.bits, s.packets, s.decoded, s.missed) == (126, 3, 2, 1)
    assert s.errors == 2 + 0 + 21
    assert s.packet_errors == 1
    assert (s.false_packets, s.extra_packets) == (1, 1)
    assert s.ber == pytest.approx(23 / 126)
    assert "23 / 126 bits" in s.describe()


def test_row_tolerance_frame_and_length():
    # right bits, wrong frame; right frame, 11 rows away: both unmatched (missed + false)
    s = score_packets(TRUTH[:1], [{"frame": 1, "row": 10, "data_bits": flip(A, 1)},
                                  {"frame": 0, "row": 21.5, "data_bits": flip(A, 2)}])
    assert (s.missed, s.errors, s.false_packets) == (1, 21, 2)
    # row_exact wins over the integer row
    s = score_packets(TRUTH[:1], [{"frame": 0, "row": 30, "row_exact": 10.9, "data_bits": A}])
    assert (s.missed, s.errors) == (0, 0)
    # a decoded packet of the wrong length counts every bit wrong
    s = score_packets(TRUTH[:1], [{"frame": 0, "row": 10, "data_bits": A[:40]}])
    assert s.errors == 42 and s.packet_errors == 1


def test_nearest_candidate_is_used_once():
    truth = [{"frame": 0, "row": 100.0, "data_bits": A}, {"frame": 0, "row": 105.0, "data_bits": A}]
    decoded = [{"frame": 0, "row": 104, "data_bits": A}]
    s = score_packets(truth, decoded)
    assert (s.decoded, s.missed, s.errors) == (1, 1, 21)


def test_zero_errors_quote_bits_and_bound_and_sum():
    s = score_packets(TRUTH, [{"frame": t["frame"], "row": round(t["row"]), "data_bits": t["data_bits"]}
                              for t in TRUTH])
    assert s.errors == 0 and s.bits == 126
    assert s.ber_upper95 == pytest.approx(3 / 126)
    assert s.describe() == "0 / 126 bits (< 2.4e-02 at 95 %)"
    total = s + score_packets(TRUTH[:1], [])
    assert (total.bits, total.errors, total.missed) == (168, 21, 1)
    assert math.isnan(Score().ber)


def test_clopper_pearson_known_values():
    lo, hi = clopper_pearson(5, 1000)
    assert lo == pytest.approx(0.0016254, rel=1e-3) and hi == pytest.approx(0.0116295, rel=1e-3)
    lo, hi = clopper_pearson(0, 1000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-6)
    lo, hi = clopper_pearson(20.5, 100)  # half errors round up to 21
    assert (lo, hi) == pytest.approx(clopper_pearson(21, 100))
    assert clopper_pearson(100, 100)[1] == 1.0


def test_score_files(tmp_path):
    (tmp_path / "truth.json").write_text(json.dumps({"packets": TRUTH, "payloads": [A, B, C]}))
    dec = tmp_path / "decoded.jsonl"
    dec.write_text("\n".join(json.dumps(d) for d in [
        {"frame": 0, "row": 10, "data_bits": A, "score": 0.9},
        {"frame": 1, "row": 50, "data_bits": flip(C, 7)},
    ]) + "\n\n")
    s = score_files(tmp_path, dec)
    assert (s.bits, s.errors, s.missed) == (126, 1 + 21, 1)
    dec.write_text("not json\n")
    with pytest.raises(ValueError, match="decoded.jsonl:1"):
        score_files(tmp_path, dec)
