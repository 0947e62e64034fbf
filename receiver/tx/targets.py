"""Transmitter targets: each plans its clock for a chip time, says its timing error, makes the
waveform its hardware would drive, and writes its program or file.

Timing errors are computed from each target's clock:

rp2040  PIO state machine, ``out pins, 1 [N-1]`` (N cycles a chip), clock divider 125 MHz /
        (16-bit integer + 8-bit fraction).  A fractional divider spaces the state machine's cycles
        by floor/ceil of the divisor: the mean chip rate has the divisor's rounding error, each
        edge jitters by at most one 8 ns system cycle.
avr     16 MHz ATmega328P, Timer1 in CTC mode, prescaler 1/8/64/256/1024, OCR1A 16-bit; an
        interrupt writes each chip (Timer0 stopped, so no other interrupt delays it).
spi     Raspberry Pi SPI0: MOSI clocked at core / CDIV (CDIV even, 2..65534) with B SPI bits a chip.
wav     a sound card / arbitrary waveform generator at ``rate`` samples/s: edges rounded to samples.
csv     exact edge times for a signal generator that takes a list of points.
"""

from __future__ import annotations

import math
import wave
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from receiver.tx.waveform import Waveform


class TxError(ValueError):
    """A request the chosen target cannot carry out."""


@dataclass(frozen=True)
class Plan:
    target: str
    chip_us: float  # requested
    actual_chip_us: float  # mean chip time the target's clock makes
    jitter_us: float  # peak deviation of one edge from the mean grid
    clock: str  # how the clock is set, in words
    params: dict = field(default_factory=dict)

    @property
    def error_ppm(self) -> float:
        return (self.actual_chip_us / self.chip_us - 1.0) * 1e6

    def describe(self) -> str:
        return (f"{self.target}: {self.clock}; chip {self.actual_chip_us:.6f} us for {self.chip_us:g} us "
                f"requested: rate error {self.error_ppm:+.3f} ppm, edge jitter <= {self.jitter_us * 1e3:.1f} ns "
                f"(the clock source's own tolerance comes on top)")


def _check_chip(chip_us: float, clock_hz: float | None = None, clock: str = "clock") -> None:
    if not (isinstance(chip_us, (int, float)) and math.isfinite(chip_us) and chip_us > 0):
        raise TxError(f"the chip time must be a positive number of microseconds, got {chip_us!r}")
    if clock_hz is not None and not (isinstance(clock_hz, (int, float)) and math.isfinite(clock_hz)
                                     and 1e6 <= clock_hz <= 2e9):
        raise TxError(f"the {clock} must be 1-2000 MHz, got {clock_hz / 1e6 if math.isfinite(clock_hz) else clock_hz!r} MHz")


# --------------------------------------------------------------------------- RP2040 PIO
RP2040_SYS_HZ = 125_000_000
PIO_MAX_DELAY = 31


def plan_rp2040(chip_us: float, sys_hz: float = RP2040_SYS_HZ) -> Plan:
    _check_chip(chip_us, sys_hz, "RP2040 system clock")
    cycles = sys_hz * chip_us * 1e-6  # system cycles a chip
    best = None
    for n in range(1, PIO_MAX_DELAY + 2):
        div256 = round(cycles * 256 / n)
        if not 256 <= div256 <= 65536 * 256 - 1:
            continue
        actual = n * div256 / 256 / sys_hz * 1e6
        err = abs(actual - chip_us)
        frac = div256 % 256
        key = (round(err * 1e9), frac != 0, n)
        if best is None or key < best[0]:
            best = (key, n, div256, actual)
    if best is None:
        lo = 1 / sys_hz * 1e6
        hi = (PIO_MAX_DELAY + 1) * (65536 - 1 / 256) / sys_hz * 1e6
        raise TxError(f"the RP2040 PIO cannot make {chip_us:g} us chips at {sys_hz / 1e6:g} MHz "
                      f"(it can make {lo:.3f} to {hi:.0f} us)")
    _, n, div256, actual = best
    frac = div256 % 256
    clock = (f"PIO clock divider {div256 // 256} + {frac}/256 of {sys_hz / 1e6:g} MHz, "
             f"{n} state-machine cycles a chip")
    return Plan("rp2040", chip_us, actual, (1 / sys_hz * 1e6) if frac else 0.0, clock,
                {"cycles_per_chip": n, "div_int": div256 // 256, "div_frac": frac, "sys_hz": sys_hz})


PIO_SOURCE = """.program occ_tx
; one Manchester chip a pass: shift 1 bit of the chip stream (MSB first, autopull) to the LED pin,
; then wait {delay} more cycles: {n} state-machine cycles a chip
.wrap_target
    out pins, 1 [{delay}]
.wrap
"""


def pio_source(plan: Plan) -> str:
    n = plan.params["cycles_per_chip"]
    return PIO_SOURCE.format(n=n, delay=n - 1)


def chip_words(chips: np.ndarray) -> tuple[list[int], int]:
    """32-bit words (MSB first) holding the cycle repeated until it fills whole words."""
    c = np.asarray(chips, dtype=np.uint8)
    reps = 32 // math.gcd(c.size, 32)
    bits = np.tile(c, reps)
    words = np.packbits(bits).view(">u4").astype(np.uint64)
    return [int(w) for w in words], reps


def rp2040_sm_times(plan: Plan, n_cycles: int) -> np.ndarray:
    """Times (us) at which state-machine cycles 0..n_cycles begin: the fractional divider lets
    cycle j start at system cycle floor(j * div), div in 1/256 steps."""
    div256 = plan.params["div_int"] * 256 + plan.params["div_frac"]
    j = np.arange(n_cycles + 1, dtype=np.int64)
    return (j * div256 // 256) / plan.params["sys_hz"] * 1e6


def micropython_rp2040(plan: Plan, chips: np.ndarray, pin: int, profile_text: str) -> str:
    words, reps = chip_words(chips)
    n = plan.params["cycles_per_chip"]
    body = ",\n".join("    " + ", ".join(f"0x{w:08x}" for w in words[i:i + 8]) for i in range(0, len(words), 8))
    return f'''# occ-tx for the RP2040 (MicroPython): cycles the packet list on GPIO {pin} through PIO 0, SM 0.
# {plan.describe()}
# {profile_text}
# {len(chips)} chips a cycle, repeated {reps}x to fill {len(words)} 32-bit words.
import array
import machine
import rp2

SYS_HZ = {int(plan.params["sys_hz"])}
CLKDIV = ({plan.params["div_int"]} << 16) | ({plan.params["div_frac"]} << 8)  # 16.8 fixed point
PIO0_SM0_CLKDIV = 0x50200000 + 0x0C8

@rp2.asm_pio(out_init=rp2.PIO.OUT_LOW, out_shiftdir=rp2.PIO.SHIFT_LEFT, autopull=True,
             pull_thresh=32, fifo_join=rp2.PIO.JOIN_TX)
def occ_tx():
    wrap_target()
    out(pins, 1)[{n - 1}]
    wrap()

WORDS = array.array("I", [
{body}
])

if machine.freq() != SYS_HZ:
    machine.freq(SYS_HZ)
sm = rp2.StateMachine(0, occ_tx, freq=2000, out_base=machine.Pin({pin}))
machine.mem32[PIO0_SM0_CLKDIV] = CLKDIV  # the exact divider (freq= would round it)
sm.restart()
sm.active(1)
while True:
    sm.put(WORDS)  # blocks while the joined 8-word FIFO is full: the chips never stall
'''


# --------------------------------------------------------------------------- AVR
AVR_F_CPU = 16_000_000
AVR_PRESCALERS = {1: 0b001, 8: 0b010, 64: 0b011, 256: 0b100, 1024: 0b101}
AVR_FLASH_BYTES = 30 * 1024  # ATmega328P: 32 KiB less the bootloader
AVR_ISR_JITTER_CYCLES = 4  # the longest instruction the interrupt may wait for (CALL/RET)


def plan_avr(chip_us: float, f_cpu: float = AVR_F_CPU) -> Plan:
    _check_chip(chip_us, f_cpu, "AVR clock")
    best = None
    for pre, bits in AVR_PRESCALERS.items():
        top = round(f_cpu * chip_us * 1e-6 / pre)
        if not 1 <= top <= 65536:
            continue
        actual = top * pre / f_cpu * 1e6
        key = abs(actual - chip_us)
        if best is None or key < best[0] - 1e-12:
            best = (key, pre, bits, top, actual)
    min_us = 120 / f_cpu * 1e6  # the interrupt needs about 120 cycles
    if best is None or best[4] < min_us:
        raise TxError(f"the AVR at {f_cpu / 1e6:g} MHz cannot make {chip_us:g} us chips "
                      f"(Timer1 with its interrupt: {min_us:.1f} us to {65536 * 1024 / f_cpu:.1f} s)")
    _, pre, bits, top, actual = best
    return Plan("avr", chip_us, actual, AVR_ISR_JITTER_CYCLES / f_cpu * 1e6,
                f"Timer1 CTC, {f_cpu / 1e6:g} MHz / {pre}, OCR1A = {top - 1}",
                {"prescaler": pre, "cs_bits": bits, "ocr1a": top - 1, "f_cpu": f_cpu})


def arduino_sketch(plan: Plan, chips: np.ndarray, profile_text: str) -> str:
    c = np.asarray(chips, dtype=np.uint8)
    packed = np.packbits(c)
    if packed.size > AVR_FLASH_BYTES:
        raise TxError(f"the packet list needs {packed.size} bytes of flash, more than the ATmega328P's "
                      f"{AVR_FLASH_BYTES} (send a shorter message or use another target)")
    body = ",\n".join("  " + ", ".join(f"0x{b:02x}" for b in packed[i:i + 16]) for i in range(0, packed.size, 16))
    cs = plan.params["cs_bits"]
    return f'''// occ-tx for an ATmega328P Arduino (Uno, Nano): cycles the packet list on D13 (PB5).
// {plan.describe()}
// {profile_text}
// A board clocked by a ceramic resonator (Uno) is off by up to 0.5 %: use a crystal-clocked board.
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/pgmspace.h>

const uint16_t N_CHIPS = {c.size};
const uint8_t CHIPS[] PROGMEM = {{
{body}
}};

volatile uint16_t idx = 0;
volatile uint8_t next_on = 0;

ISR(TIMER1_COMPA_vect) {{
  // write first, at a fixed number of cycles after the compare match, then fetch the next chip
  if (next_on) PORTB |= _BV(PB5); else PORTB &= ~_BV(PB5);
  if (++idx == N_CHIPS) idx = 0;
  next_on = (pgm_read_byte(&CHIPS[idx >> 3]) >> (7 - (idx & 7))) & 1;
}}

void setup() {{
  DDRB |= _BV(PB5);
  cli();
  TIMSK0 = 0;                       // no millis(): nothing else may delay the chip interrupt
  TCCR1A = 0;
  TCCR1B = _BV(WGM12) | 0b{cs:03b};     // CTC, prescaler {plan.params["prescaler"]}
  OCR1A = {plan.params["ocr1a"]};
  TCNT1 = 0;
  next_on = (pgm_read_byte(&CHIPS[0]) >> 7) & 1;
  idx = 0xFFFF;                     // the first interrupt writes chip 0
  TIMSK1 = _BV(OCIE1A);
  sei();
}}

void loop() {{}}
'''


# --------------------------------------------------------------------------- Raspberry Pi SPI
PI_CORE_HZ = 250_000_000  # Pi 3 / Zero 2 W with core_freq=250 core_freq_min=250 in config.txt
SPI_MAX_BITS_PER_CHIP = 64


def plan_spi(chip_us: float, core_hz: float = PI_CORE_HZ) -> Plan:
    _check_chip(chip_us, core_hz, "Pi core clock")
    best = None
    for b in range(1, SPI_MAX_BITS_PER_CHIP + 1):
        cdiv = 2 * round(core_hz * chip_us * 1e-6 / b / 2)
        if not 2 <= cdiv <= 65534:
            continue
        actual = cdiv * b / core_hz * 1e6
        key = (round(abs(actual - chip_us) * 1e9), b)
        if best is None or key < best[0]:
            best = (key, b, cdiv, actual)
    if best is None:
        raise TxError(f"the Pi's SPI cannot make {chip_us:g} us chips from a {core_hz / 1e6:g} MHz core clock "
                      f"(CDIV 2..65534 with 1-{SPI_MAX_BITS_PER_CHIP} bits a chip: "
                      f"{2 / core_hz * 1e6:.3f} to {65534 * SPI_MAX_BITS_PER_CHIP / core_hz * 1e6:.0f} us)")
    _, b, cdiv, actual = best
    return Plan("spi", chip_us, actual, 0.0,
                f"SPI0 MOSI at {core_hz / 1e6:g} MHz / CDIV {cdiv} = {core_hz / cdiv:.3f} Hz, {b} SPI bits a chip",
                {"bits_per_chip": b, "cdiv": cdiv, "speed_hz": int(core_hz // cdiv), "core_hz": core_hz})


def spi_stream(plan: Plan, chips: np.ndarray) -> bytes:
    """The bytes to shift out of MOSI (MSB first): each chip ``bits_per_chip`` SPI bits, the cycle
    repeated until it fills whole bytes."""
    c = np.repeat(np.asarray(chips, dtype=np.uint8), plan.params["bits_per_chip"])
    reps = 8 // math.gcd(c.size, 8)
    return np.packbits(np.tile(c, reps)).tobytes()


def spi_stream_chips(plan: Plan, stream: bytes) -> np.ndarray:
    """Chip levels back from an SPI byte stream (each chip's SPI bits must agree)."""
    bits = np.unpackbits(np.frombuffer(stream, dtype=np.uint8))
    b = plan.params["bits_per_chip"]
    if bits.size % b:
        raise TxError("the SPI stream does not hold whole chips")
    per = bits.reshape(-1, b)
    if np.any(per != per[:, :1]):
        raise TxError("an SPI chip changes level inside its bits")
    return per[:, 0].copy()


# --------------------------------------------------------------------------- WAV / CSV
def plan_wav(chip_us: float, rate: int = 192_000) -> Plan:
    _check_chip(chip_us)
    if not isinstance(rate, int) or not 8000 <= rate <= 768_000:
        raise TxError(f"the WAV sample rate must be 8000-768000 samples/s, got {rate!r}")
    samples = chip_us * 1e-6 * rate
    if samples < 2:
        raise TxError(f"{chip_us:g} us chips need at least 2 samples each: {rate} samples/s allows "
                      f"{2e6 / rate:.2f} us or longer")
    return Plan("wav", chip_us, chip_us, 0.5 / rate * 1e6,
                f"{rate} samples/s, {samples:.3f} samples a chip, edges rounded to the nearest sample",
                {"rate": rate})


def plan_csv(chip_us: float) -> Plan:
    _check_chip(chip_us)
    return Plan("csv", chip_us, chip_us, 0.0, "exact edge times (the generator's own clock decides)", {})


def write_wav(plan: Plan, chips: np.ndarray, path: str | Path) -> None:
    """One cycle, 16-bit mono PCM, LED on = +full scale, off = -full scale (DC-free: Manchester)."""
    rate = plan.params["rate"]
    edges = np.round(np.arange(len(chips) + 1) * plan.chip_us * 1e-6 * rate).astype(np.int64)
    samples = np.repeat(np.where(np.asarray(chips) > 0, 32767, -32767).astype("<i2"), np.diff(edges))
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.tobytes())


def read_wav(path: str | Path) -> Waveform:
    """A WAV written by :func:`write_wav` back as a waveform (sample > 0 = LED on)."""
    with wave.open(str(path), "rb") as w:
        if w.getsampwidth() != 2 or w.getnchannels() != 1:
            raise TxError(f"{path}: expected 16-bit mono PCM")
        rate = w.getframerate()
        s = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    level = (s > 0).astype(np.float64)
    change = np.flatnonzero(np.diff(level)) + 1
    starts = np.concatenate([[0], change])
    edges = np.concatenate([starts, [s.size]]) / rate * 1e6
    return Waveform(edges, level[starts])


# --------------------------------------------------------------------------- the waveform each drives
def waveform(plan: Plan, chips: np.ndarray, packets=(), packet_us=None) -> Waveform:
    """The LED waveform of one cycle as the target's clock makes it (its times in us)."""
    c = np.asarray(chips, dtype=np.float64)
    j = np.arange(c.size + 1)
    if plan.target == "rp2040":
        edges = rp2040_sm_times(plan, c.size * plan.params["cycles_per_chip"])[j * plan.params["cycles_per_chip"]]
    elif plan.target == "wav":
        rate = plan.params["rate"]
        edges = np.round(j * plan.chip_us * 1e-6 * rate) / rate * 1e6
    else:  # avr, spi, csv: an integer clock count a chip
        edges = j * plan.actual_chip_us
    return Waveform(edges, c, tuple(packets), packet_us)


PLANNERS = {"rp2040": plan_rp2040, "avr": plan_avr, "spi": plan_spi, "wav": plan_wav, "csv": plan_csv}
