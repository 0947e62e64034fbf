"""The golden replay corpus (tests/golden/): ``occ-rx --replay`` prints, byte for byte, the committed JSON lines.

As rtl_433 and gpsd keep theirs: a few small committed captures, one per equalizer and one per hard
case, each with the lines the receiver printed when the case was last regenerated on purpose
(``make golden``).  Wall-clock and timing keys (``tests.golden.corpus.EXCLUDED_KEYS``) are left out
of the comparison.  A mismatch shows the diff and how to regenerate.
"""

from __future__ import annotations

import difflib

import pytest

from receiver.equalizers import DEFAULT_CAE, EQUALIZERS
from tests.golden.corpus import CASES, HERE, normalise, replay_command, run_replay

REGEN = "make golden  (or: python -m tests.golden.regen {name})"


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_replay_prints_the_committed_lines(case):
    expected_path = case.path / "expected.jsonl"
    assert (case.path / "capture.json").is_file() and expected_path.is_file(), (
        f"{case.name}: capture or expected.jsonl missing; make it with python -m tests.golden.regen --captures "
        f"{case.name}")
    expected = expected_path.read_text()
    proc = run_replay(case)
    assert proc.returncode == 0, f"{' '.join(replay_command(case))} exited {proc.returncode}:\n{proc.stderr[-2000:]}"
    got = normalise(proc.stdout)
    if got != expected:
        diff = "".join(difflib.unified_diff(expected.splitlines(True), got.splitlines(True),
                                            f"{case.name}/expected.jsonl", "occ-rx --replay now"))
        pytest.fail(f"{case.name} ({case.what}): occ-rx --replay prints other lines than the corpus holds.\n"
                    f"If the change is intended, regenerate: {REGEN.format(name=case.name)}\n{diff}", pytrace=False)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_each_case_still_shows_what_it_is_for(case):
    lines = (case.path / "expected.jsonl").read_text().splitlines()
    if case.expect_packets:
        assert lines, f"{case.name}: the corpus expects packets here ({case.what}); a regeneration lost them all"
    else:
        assert lines == [], f"{case.name}: nothing may be published ({case.what})"


def test_every_equalizer_has_a_case():
    used = set()
    for case in CASES:
        args = list(case.args)
        used.add(args[args.index("--equalizer") + 1] if "--equalizer" in args else "auto")  # the default
    if "cae" in used:
        used.add(DEFAULT_CAE)  # the default equalizer runs the default CAE's model
    assert set(EQUALIZERS) <= used, f"no golden case for {sorted(set(EQUALIZERS) - used)}: add one to CASES"


def test_the_corpus_stays_small():
    total = sum(p.stat().st_size for p in HERE.rglob("*") if p.is_file())
    assert total < 3_000_000, f"tests/golden holds {total:,} bytes"
