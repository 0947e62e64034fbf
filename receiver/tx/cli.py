"""``occ-tx``: messages (or raw packets) to a transmitter program or waveform file.

    occ-tx --target rp2040 --message "hello" -o out/      out/occ_tx.pio, out/main.py (MicroPython)
    occ-tx --target avr --message-file note.txt -o out/   out/occ_tx.ino
    occ-tx --target spi --message "hello" -o out/         out/occ_tx_spi.bin (+ --send on a Pi)
    occ-tx --target wav --message "hello" -o out/         out/occ_tx.wav (one cycle, loop it)
    occ-tx --target csv --packet 0101... -o out/          out/occ_tx.csv (time_us,level)

Every run states the profile and the target's timing error on standard error; bad input is one
line ``occ-tx: error: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NoReturn

from receiver.messages.codec import MessageError, encode_messages
from receiver.messages.profile import DEFAULT_PROFILE, PROFILES, ProfileError, get_profile
from receiver.phy.framing import Framing, FramingError
from receiver.phy.link import DEFAULT_SYMBOL_US
from receiver.tx import targets
from receiver.tx.waveform import WaveformError, chips_for


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage block
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="occ-tx", description="Make a transmitter for occ-rx: an RP2040 PIO program, an "
                "AVR sketch, a Raspberry Pi SPI byte stream, or a WAV/CSV waveform, cycling the packets "
                "that carry the messages (or raw packets) given.", allow_abbrev=False)
    p.add_argument("--target", required=True, choices=sorted(targets.PLANNERS), help="what to make")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--message", action="append", metavar="TEXT", help="a message (UTF-8; repeatable)")
    src.add_argument("--message-file", action="append", metavar="FILE", help="a message from a file's bytes")
    src.add_argument("--packet", action="append", metavar="BITS",
                     help="raw packet data bits, no message layer (repeatable)")
    p.add_argument("--profile", default=DEFAULT_PROFILE,
                   help=f"message profile, the receiver must use the same ({', '.join(PROFILES)}; "
                        f"default {DEFAULT_PROFILE})")
    p.add_argument("--data-bits", type=int, default=None, help="packet data bits for --packet (default 42)")
    p.add_argument("--chip-us", type=float, default=DEFAULT_SYMBOL_US,
                   help=f"chip time in microseconds (default {DEFAULT_SYMBOL_US})")
    p.add_argument("-o", "--out", default="occ-tx-out", help="output directory (default occ-tx-out)")
    p.add_argument("--pin", type=int, default=15, help="RP2040 GPIO of the LED driver (default 15)")
    p.add_argument("--rate", type=int, default=192000, help="WAV sample rate (default 192000)")
    p.add_argument("--core-mhz", type=float, default=targets.PI_CORE_HZ / 1e6,
                   help="Pi core clock that drives SPI (default 250; fix it with core_freq_min)")
    p.add_argument("--first-id", type=int, default=0, help="id of the first message, 0-255 (default 0)")
    p.add_argument("--send", action="store_true", help="spi only: send the stream now through spidev (on a Pi)")
    p.add_argument("--device", default="/dev/spidev0.0", help="spi --send device (default /dev/spidev0.0)")
    p.add_argument("-q", "--quiet", action="store_true", help="nothing on standard error but errors")
    return p


def _plan(a) -> targets.Plan:
    if a.target == "wav":
        return targets.plan_wav(a.chip_us, a.rate)
    if a.target == "spi":
        return targets.plan_spi(a.chip_us, a.core_mhz * 1e6)
    return targets.PLANNERS[a.target](a.chip_us)


def make(a) -> tuple[targets.Plan, list[Path], str]:
    """Everything but printing: returns the plan, the files written and the profile line."""
    plan = _plan(a)
    if a.target == "rp2040" and not 0 <= a.pin <= 29:
        raise targets.TxError(f"--pin must be an RP2040 GPIO, 0-29, got {a.pin}")
    if a.packet:
        framing = Framing(data_bits=a.data_bits if a.data_bits is not None else len(a.packet[0]))
        packets = a.packet
        profile_text = f"raw packets, no message layer: {framing.data_bits} data bits a packet"
    else:
        profile = get_profile(a.profile)
        if a.data_bits is not None and a.data_bits != profile.data_bits:
            raise ProfileError(f"--data-bits {a.data_bits} contradicts profile {profile.name} "
                               f"({profile.data_bits} data bits); leave it out")
        if not 0 <= a.first_id <= 255:
            raise MessageError(f"--first-id must be 0-255, got {a.first_id}")
        if a.message:
            messages = [m.encode("utf-8") for m in a.message]
        else:
            messages = []
            for f in a.message_file:
                try:
                    messages.append(Path(f).read_bytes())
                except OSError as e:
                    raise MessageError(f"cannot read message file {f}: {e.strerror}") from None
        packets = encode_messages(messages, profile, first_id=a.first_id)
        framing = profile.framing
        profile_text = profile.describe()
    chips, starts = chips_for(packets, framing)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    if a.target == "rp2040":
        files.append(out / "occ_tx.pio")
        files[-1].write_text(targets.pio_source(plan))
        files.append(out / "main.py")
        files[-1].write_text(targets.micropython_rp2040(plan, chips, a.pin, profile_text))
    elif a.target == "avr":
        files.append(out / "occ_tx.ino")
        files[-1].write_text(targets.arduino_sketch(plan, chips, profile_text))
    elif a.target == "spi":
        files.append(out / "occ_tx_spi.bin")
        files[-1].write_bytes(targets.spi_stream(plan, chips))
    elif a.target == "wav":
        files.append(out / "occ_tx.wav")
        targets.write_wav(plan, chips, files[-1])
    else:
        files.append(out / "occ_tx.csv")
        wf = targets.waveform(plan, chips)
        wf.write_csv(files[-1])
    meta = {"target": a.target, "plan": {"clock": plan.clock, "chip_us": plan.chip_us,
            "actual_chip_us": plan.actual_chip_us, "error_ppm": plan.error_ppm, "jitter_us": plan.jitter_us,
            **{k: v for k, v in plan.params.items()}},
            "profile": None if a.packet else get_profile(a.profile).to_dict(),
            "framing": framing.to_dict(), "packets": packets,
            "packet_starts_chip": [s for s, _ in starts], "chips": int(chips.size)}
    files.append(out / "occ_tx.json")
    files[-1].write_text(json.dumps(meta, indent=1) + "\n")
    return plan, files, profile_text


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if a.send and a.target != "spi":
        parser.error("--send works only with --target spi")
    try:
        plan, files, profile_text = make(a)
    except (targets.TxError, MessageError, ProfileError, FramingError, WaveformError) as e:
        parser.error(str(e))
    if not a.quiet:
        print(f"occ-tx: {profile_text}", file=sys.stderr)
        print(f"occ-tx: {plan.describe()}", file=sys.stderr)
        print(f"occ-tx: wrote {', '.join(str(f) for f in files)}", file=sys.stderr)
    if a.send:
        from receiver.tx import pi_spi

        try:
            pi_spi.send_forever(files[0].read_bytes(), plan.params["speed_hz"], a.device)
        except pi_spi.SpiError as e:
            parser.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
