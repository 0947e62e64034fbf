"""End to end: message -> occ-tx -> occ-sim -> occ-rx -> message, over a real pty serial line."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import serial

from daemon_support import NullModem, make_capture
from receiver.io.sinks import SerialSink
from receiver.messages.codec import MessageReceiver
from receiver.messages.profile import get_profile
from receiver.phy.framing import Framing
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, WaveformSimulator, load_waveform
from receiver.tx import targets
from receiver.tx.cli import main as tx_main
from receiver.tx.waveform import Waveform

ROOT = Path(__file__).resolve().parents[2]
EQUALIZER = "cae1d-lite-int8"  # the CAE trained for this scene (444 us, 5 rows a chip), as docs/link.md measured


def spi_waveform(out: Path) -> Waveform:
    """What the Pi's MOSI drives from occ-tx's SPI byte stream, timed by its planned clock."""
    meta = json.loads((out / "occ_tx.json").read_text())
    plan = targets.plan_spi(meta["plan"]["chip_us"])
    assert plan.params["cdiv"] == meta["plan"]["cdiv"]
    chips = targets.spi_stream_chips(plan, (out / "occ_tx_spi.bin").read_bytes())
    chip = plan.actual_chip_us
    fr = Framing.from_dict(meta["framing"])
    assert chips.size % meta["chips"] == 0 and np.array_equal(chips[: meta["chips"]], chips[meta["chips"]: 2 * meta["chips"]] if chips.size > meta["chips"] else chips[: meta["chips"]])
    return targets.waveform(plan, chips[: meta["chips"]],
                            [(s * chip, b) for s, b in zip(meta["packet_starts_chip"], meta["packets"])], fr.chips * chip)


def scene_for(profile, height: float, snr_db: float, seed: int, **kw) -> SimConfig:
    top = (1.0 - height) / 2
    return SimConfig(framing=profile.framing, snr_db=snr_db, source_rows=(top, 1.0 - top), seed=seed, **kw).keep_columns(48)


@pytest.mark.slow
def test_messages_1_byte_to_1_kib_arrive_once_and_intact_over_a_pty(tmp_path):
    prof = get_profile("h90")
    rnd = random.Random(14)
    sizes = [1, 2, 17, 255, 1024]
    msgs = [rnd.randbytes(n) for n in sizes]
    files = []
    for i, m in enumerate(msgs):
        files += ["--message-file", str(tmp_path / f"m{i}")]
        (tmp_path / f"m{i}").write_bytes(m)
    out = tmp_path / "tx"
    assert tx_main(["--target", "spi", "--profile", "h90", *files, "-o", str(out), "-q"]) == 0
    wave = spi_waveform(out)
    cfg = scene_for(prof, 0.9, 20.0, seed=5, tx_ppm=20.0)
    sim = WaveformSimulator(cfg, wave, jitter_us=0.05)
    decoder = FrameDecoder(replace(cfg.scene(), framing=prof.framing), equalizer=EQUALIZER)
    rx = MessageReceiver(prof)
    modem = NullModem(tmp_path)
    sink = SerialSink(modem.port_a, fmt="jsonl")
    reader = serial.Serial(modem.port_b, 115200, timeout=0.2)
    try:
        cycle_frames = int(wave.period_us / (1e6 / cfg.fps)) + 1
        delivered_at = None
        for k in range(2 * cycle_frames):  # the whole list twice: every message is repeated
            for p in decoder.decode(sim.render(k)).packets:
                for m in rx.push(p):
                    sink.publish_bytes(m.to_json_line().encode())
            if delivered_at is None and rx.stats.messages == len(msgs):
                delivered_at = k
            if delivered_at is not None and k > delivered_at + cycle_frames // 2 and k > cycle_frames + 30:
                break  # repeats of every block seen since the last delivery: no more can come
        lines = []
        end = time.monotonic() + 10
        while len(lines) < rx.stats.messages and time.monotonic() < end:
            line = reader.readline()
            if line:
                lines.append(json.loads(line))
    finally:
        sink.close()
        reader.close()
        modem.close()
    got = sorted((d["id"], bytes.fromhex(d["data_hex"])) for d in lines)
    assert all(d["class"] == "message" and d["profile"] == "h90" for d in lines)
    assert got == sorted(enumerate(msgs)), f"delivered {[(i, len(b)) for i, b in got]}, stats {rx.stats}"
    assert rx.stats.bad_records == 0 and rx.stats.duplicate_messages > 0  # repeats came and were suppressed


@pytest.mark.slow
def test_occ_sim_waveform_file_decodes_to_its_truth(tmp_path):
    """occ-tx --target csv, then occ-sim --waveform with clock offset and jitter, then occ-rx --replay:
    the packets decoded are the packets of the waveform's truth."""
    out = tmp_path / "tx"
    assert tx_main(["--target", "csv", "--profile", "h90", "--message", "occ-sim from any waveform",
                    "-o", str(out), "-q"]) == 0
    cap = tmp_path / "cap"
    r = subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(cap), "-n", "12", "-q",
                        "--waveform", str(out / "occ_tx.csv"), "--ppm", "150", "--jitter-us", "1.0",
                        "--source-rows", "0.05", "0.95", "--keep-columns", "48", "--seed", "3"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    truth = json.loads((cap / "truth.json").read_text())
    assert truth["framing"]["data_bits"] == 27 and truth["waveform"]["tx_ppm"] == 150
    assert len(truth["packets"]) >= 12
    r = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(cap), "--equalizer", EQUALIZER],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    got = {(d["frame"], d["data_bits"]) for d in map(json.loads, r.stdout.splitlines()) if d.get("class", "packet") == "packet"}
    want = {(p["frame"], p["data_bits"]) for p in truth["packets"]}
    assert want <= got and got <= want | {(f, b) for f, b in got if b in truth["payloads"]}


def test_waveform_simulator_matches_the_chip_simulator():
    """The chips of occ-sim's own packet cycle, given as a waveform, light every row exactly as the
    built-in transmitter does (both through receiver.phy.exposure)."""
    cfg = SimConfig(seed=1, tx_phase_us=1234.0, snr_db=None, source_rows=(0.05, 0.95)).keep_columns(32)
    from receiver.tools.simulate import Simulator
    from receiver.tx.waveform import chips_for

    sim = Simulator(cfg)
    pk = ["".join(map(str, p)) for p in sim.payloads]
    chips, starts = chips_for(pk, cfg.framing)
    wave = Waveform.from_chips(chips, cfg.link.symbol_us, [(s * cfg.link.symbol_us, b) for s, b in starts],
                               cfg.framing.chips * cfg.link.symbol_us)
    ws = WaveformSimulator(cfg, wave)
    n_truth = 0
    for k in range(10):
        assert np.allclose(sim.row_light(k), ws.row_light(k), atol=1e-12)
        assert sim.truth_packets(k) == ws.truth_packets(k)
        n_truth += len(sim.truth_packets(k))
    assert n_truth >= 5
    # a clock 1000 ppm fast shifts the light: the waveform path really applies the offset
    fast = WaveformSimulator(replace(cfg, tx_ppm=1000.0), wave)
    assert not np.allclose(fast.row_light(5), ws.row_light(5), atol=1e-3)


def test_load_waveform_errors(tmp_path):
    (tmp_path / "w.csv").write_text("time_us,level\n0,1\n")
    with pytest.raises(ValueError, match="at least two rows"):
        load_waveform(tmp_path / "w.csv")
    r = subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(tmp_path / "c"), "-q",
                        "--waveform", str(tmp_path / "missing.csv")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "cannot read waveform file" in r.stderr and "Traceback" not in r.stderr


def _capture_from_tx(tmp_path: Path, profile: str, message: str, frames: int, seed: int = 3, snr: str = "20") -> Path:
    out = tmp_path / f"tx-{profile}"
    assert tx_main(["--target", "csv", "--profile", profile, "--message", message, "-o", str(out), "-q"]) == 0
    cap = tmp_path / f"cap-{profile}"
    r = subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(cap), "-n", str(frames), "-q",
                        "--waveform", str(out / "occ_tx.csv"), "--snr-db", snr, "--source-rows", "0.05", "0.95",
                        "--keep-columns", "48", "--seed", str(seed)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return cap


def _replay(cap: Path, *args: str) -> tuple[list[dict], str]:
    r = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(cap), "--equalizer", EQUALIZER, *args],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return [json.loads(line) for line in r.stdout.splitlines()], r.stderr


@pytest.mark.slow
def test_occ_rx_output_messages_and_wrong_framing(tmp_path):
    """occ-rx --output messages publishes the message once (the beacon repeats it every 0.5 s);
    --output packets still gives SPEC packet lines; a receiver set to another profile (wrong packet
    length) decodes packets from the same light but publishes no message."""
    cap = _capture_from_tx(tmp_path, "h90", "hello from occ-tx", frames=40)
    lines, err = _replay(cap, "--output", "messages", "--profile", "h90")
    assert [(d["class"], d["text"]) for d in lines] == [("message", "hello from occ-tx")]
    assert "messages (h90): 1 published" in err  # the beacon repeated it for 1.3 s: once
    packets, _ = _replay(cap, "--output", "packets", "--data-bits", "27")
    assert len(packets) > 20 and all(len(d["data_bits"]) == 27 and "row" in d for d in packets)
    # the wrong framing: 18-bit packets (profile h50) read out of 27-bit ones
    wrong, _ = _replay(cap, "--output", "packets", "--data-bits", "18")
    lines, err = _replay(cap, "--output", "messages", "--profile", "h50")
    assert lines == [], lines
    assert "0 published" in err
    # the packet layer alone would have published whatever the 18-bit reading found
    assert all(len(d["data_bits"]) == 18 for d in wrong)


def test_occ_rx_refuses_data_bits_that_contradict_the_profile(tmp_path):
    make_capture(tmp_path, n_frames=1)
    r = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(tmp_path), "--output",
                        "messages", "--profile", "h90", "--data-bits", "42"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode != 0 and "contradicts profile h90" in r.stderr and "Traceback" not in r.stderr


def test_pio_emulated_waveform_decodes_to_the_message():
    """The RP2040 program as assembled, run in the PIO interpreter, timed by its fractional clock
    divider: the light it drives, through occ-sim and occ-rx, gives back the message."""
    pioasm = pytest.importorskip("adafruit_pioasm")
    import pio_emulator

    from receiver.messages.codec import encode_messages
    from receiver.tx.waveform import chips_for

    prof = get_profile("h90")
    packets = encode_messages([b"from the PIO"], prof)
    chips, starts = chips_for(packets, prof.framing)
    plan = targets.plan_rp2040(94.5)
    prog = pioasm.Program(targets.pio_source(plan))
    words, _ = targets.chip_words(chips)
    n = plan.params["cycles_per_chip"]
    levels = pio_emulator.run(list(prog.assembled), prog.pio_kwargs["wrap_target"], prog.pio_kwargs["wrap"],
                              words, n_cycles=chips.size * n)
    t = targets.rp2040_sm_times(plan, levels.size)
    change = np.concatenate([[0], np.flatnonzero(np.diff(levels.astype(int))) + 1])
    chip = plan.actual_chip_us
    wave = Waveform(np.concatenate([t[change], t[-1:]]), levels[change].astype(float),
                    tuple((s * chip, b) for s, b in starts), prof.framing.chips * chip)
    cfg = scene_for(prof, 0.9, 20.0, seed=8)
    sim = WaveformSimulator(cfg, wave)
    decoder = FrameDecoder(replace(cfg.scene(), framing=prof.framing), equalizer=EQUALIZER)
    rx = MessageReceiver(prof)
    got, decoded, truth = [], 0, 0
    for k in range(45):  # the 64-packet block lasts 0.51 s: 15 frames; a few blocks' worth
        truth += len(sim.truth_packets(k))
        for p in decoder.decode(sim.render(k)).packets:
            decoded += 1
            got += rx.push(p)
    assert truth > 30 and decoded >= truth
    assert [m.data for m in got] == [b"from the PIO"]
