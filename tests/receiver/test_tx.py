"""occ-tx: each target's clock plan and timing error, the byte streams and files it writes, the
PIO program assembled (adafruit_pioasm) and run in an interpreter, and one-line errors."""

from __future__ import annotations

import subprocess
import sys
import wave as wavelib

import numpy as np
import pytest

from receiver.messages.codec import encode_messages
from receiver.messages.profile import get_profile
from receiver.phy.framing import Framing
from receiver.tx import targets
from receiver.tx.cli import main as tx_main
from receiver.tx.waveform import Waveform, chips_for

import pio_emulator

PAPER_CHIP_US = 94.5


def _chips(n_packets: int = 3, data_bits: int = 42, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pk = ["".join(map(str, rng.integers(0, 2, data_bits))) for _ in range(n_packets)]
    return chips_for(pk, Framing(data_bits=data_bits))[0]


# --------------------------------------------------------------------------- clock plans
def test_rp2040_divider_is_exact_at_the_papers_chip_time():
    plan = targets.plan_rp2040(PAPER_CHIP_US)
    # 94.5 us * 125 MHz = 11812.5 cycles: 16.8 fixed point holds it exactly
    assert (plan.params["div_int"], plan.params["div_frac"]) == (11812, 128)
    assert plan.error_ppm == pytest.approx(0.0, abs=1e-9)
    assert plan.jitter_us == pytest.approx(0.008)  # one system cycle, from the fractional divider


def test_rp2040_error_comes_from_the_divider_rounding():
    chip = 18.904 * 3 + 0.0013  # no exact 16.8 divisor
    plan = targets.plan_rp2040(chip)
    div = plan.params["div_int"] + plan.params["div_frac"] / 256
    expected = plan.params["cycles_per_chip"] * div / 125e6 * 1e6
    assert plan.actual_chip_us == pytest.approx(expected, rel=1e-12)
    assert abs(plan.error_ppm) <= 1e6 * (1 / 256 / 2) / (chip * 125 / 32) + 1e-9  # half a 1/256 step


def test_avr_and_spi_errors_from_their_clocks():
    avr = targets.plan_avr(PAPER_CHIP_US)
    assert avr.params["prescaler"] == 1 and avr.params["ocr1a"] == 1511  # 1512 cycles of 16 MHz
    assert avr.error_ppm == pytest.approx(0.0, abs=1e-9)
    spi = targets.plan_spi(PAPER_CHIP_US)
    # 94.5 us = 23625 core cycles at 250 MHz, odd: an even CDIV misses it by one cycle
    assert spi.params["cdiv"] * spi.params["bits_per_chip"] in (23624, 23626)
    assert abs(spi.error_ppm) == pytest.approx(1e6 / 23625, rel=1e-6)


@pytest.mark.parametrize("planner, chip", [(targets.plan_rp2040, 0.001), (targets.plan_avr, 2.0),
                                           (targets.plan_spi, 0.001), (targets.plan_wav, 5.0)])
def test_chip_rate_a_target_cannot_make_is_refused(planner, chip):
    with pytest.raises(targets.TxError, match="cannot make|samples"):
        planner(chip)


# --------------------------------------------------------------------------- what each target drives
def test_pio_program_assembles_and_drives_the_chips():
    pioasm = pytest.importorskip("adafruit_pioasm")
    chips = _chips()
    for chip_us in (PAPER_CHIP_US, 3.1):
        plan = targets.plan_rp2040(chip_us)
        prog = pioasm.Program(targets.pio_source(plan))
        words, reps = targets.chip_words(chips)
        n = plan.params["cycles_per_chip"]
        levels = pio_emulator.run(list(prog.assembled), prog.pio_kwargs["wrap_target"], prog.pio_kwargs["wrap"],
                                  words, n_cycles=2 * chips.size * n)
        # every chip holds for exactly n state-machine cycles, in order, and the cycle repeats
        assert np.array_equal(levels, np.repeat(np.tile(chips, 2), n))
        # its edges, timed by the fractional divider, are the waveform targets.waveform() gives
        t = targets.rp2040_sm_times(plan, levels.size)
        wf = targets.waveform(plan, chips)
        change = np.flatnonzero(np.diff(levels[: chips.size * n].astype(int))) + 1
        expected_edges = wf.edges_us[np.flatnonzero(np.diff(chips.astype(int))) + 1]
        assert np.allclose(t[change], expected_edges, atol=1e-9)
        assert np.max(np.abs(np.diff(wf.edges_us) - plan.actual_chip_us)) <= plan.jitter_us + 1e-9


def test_micropython_and_arduino_sources_carry_the_plan(tmp_path):
    chips = _chips()
    plan = targets.plan_rp2040(PAPER_CHIP_US)
    src = targets.micropython_rp2040(plan, chips, 15, "raw")
    compile(src, "main.py", "exec")  # valid Python (MicroPython runs it; rp2 exists only there)
    assert "(11812 << 16) | (128 << 8)" in src and "out(pins, 1)[0]" in src
    words, _ = targets.chip_words(chips)
    assert f"0x{words[0]:08x}" in src
    ino = targets.arduino_sketch(targets.plan_avr(PAPER_CHIP_US), chips, "raw")
    assert "OCR1A = 1511;" in ino and f"N_CHIPS = {chips.size};" in ino
    packed = np.packbits(chips)
    assert f"0x{packed[0]:02x}, 0x{packed[1]:02x}" in ino


def test_arduino_sketch_refuses_a_packet_list_beyond_its_flash():
    with pytest.raises(targets.TxError, match="flash"):
        targets.arduino_sketch(targets.plan_avr(PAPER_CHIP_US), np.zeros(8 * 40_000, np.uint8), "raw")


def test_spi_byte_stream_holds_the_chips():
    chips = _chips()
    for chip_us in (PAPER_CHIP_US, 10.0):
        plan = targets.plan_spi(chip_us)
        stream = targets.spi_stream(plan, chips)
        back = targets.spi_stream_chips(plan, stream)
        reps = back.size // chips.size
        assert back.size == reps * chips.size and np.array_equal(back, np.tile(chips, reps))


def test_wav_and_csv_round_trip(tmp_path):
    chips = _chips()
    plan = targets.plan_wav(PAPER_CHIP_US, 192000)
    targets.write_wav(plan, chips, tmp_path / "a.wav")
    with wavelib.open(str(tmp_path / "a.wav")) as w:
        assert w.getframerate() == 192000 and w.getnframes() == round(chips.size * PAPER_CHIP_US * 0.192)
    back = targets.read_wav(tmp_path / "a.wav")
    direct = targets.waveform(plan, chips).merged()
    assert np.allclose(back.edges_us, direct.edges_us, atol=1e-6) and np.array_equal(back.levels, direct.levels)
    assert np.max(np.abs(direct.edges_us - np.round(direct.edges_us / PAPER_CHIP_US) * PAPER_CHIP_US)) <= plan.jitter_us + 1e-9
    wf = targets.waveform(targets.plan_csv(PAPER_CHIP_US), chips)
    wf.write_csv(tmp_path / "w.csv")
    again = Waveform.read_csv(tmp_path / "w.csv")
    m = wf.merged()
    assert np.allclose(again.edges_us, m.edges_us, atol=1e-5) and np.array_equal(again.levels, m.levels)


def test_waveform_file_errors_are_clear(tmp_path):
    (tmp_path / "bad.csv").write_text("time_us,level\n0,1\n5,x\n")
    with pytest.raises(ValueError, match="two numbers"):
        Waveform.read_csv(tmp_path / "bad.csv")
    (tmp_path / "back.csv").write_text("0,1\n5,0\n3,1\n")
    with pytest.raises(ValueError, match="increase"):
        Waveform.read_csv(tmp_path / "back.csv")


# --------------------------------------------------------------------------- the command line
def test_cli_writes_each_target(tmp_path):
    for target, name in (("rp2040", "main.py"), ("avr", "occ_tx.ino"), ("spi", "occ_tx_spi.bin"),
                         ("wav", "occ_tx.wav"), ("csv", "occ_tx.csv")):
        assert tx_main(["--target", target, "--message", "hi", "-o", str(tmp_path / target), "-q"]) == 0
        assert (tmp_path / target / name).stat().st_size > 0
    # the SPI stream carries exactly the packets encode_messages makes for the profile
    prof = get_profile("h75")
    plan = targets.plan_spi(PAPER_CHIP_US)
    chips = chips_for(encode_messages([b"hi"], prof), prof.framing)[0]
    assert (tmp_path / "spi" / "occ_tx_spi.bin").read_bytes() == targets.spi_stream(plan, chips)


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "receiver.tx.cli", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args, what", [
    (["--target", "csv", "--message", ""], "empty"),
    (["--target", "csv", "--message", "x" * 1025], "more than profile h75's limit of 1024"),
    (["--target", "avr", "--message", "x", "--chip-us", "1"], "cannot make 1 us chips"),
    (["--target", "rp2040", "--message", "x", "--chip-us", "0.001"], "cannot make 0.001 us chips"),
    (["--target", "csv", "--message", "x", "--colour", "red"], "unrecognized arguments: --colour red"),
    (["--target", "laser", "--message", "x"], "invalid choice: 'laser'"),
    (["--target", "csv", "--message", "x", "--profile", "h99"], "unknown profile 'h99'"),
    (["--target", "csv", "--packet", "0102"], "must be 4 characters of 0 and 1"),
    (["--target", "csv", "--message", "x", "--chip-us", "nan"], "positive number of microseconds"),
    (["--target", "spi", "--message", "x", "--core-mhz", "nan"], "Pi core clock must be 1-2000 MHz"),
    (["--target", "rp2040", "--message", "x", "--pin", "40"], "RP2040 GPIO, 0-29"),
])
def test_cli_bad_input_is_one_line(tmp_path, args, what):
    r = _run_cli(*args, "-o", str(tmp_path / "o"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("occ-tx: error: ") and what in lines[0], r.stderr
    assert "Traceback" not in r.stderr
