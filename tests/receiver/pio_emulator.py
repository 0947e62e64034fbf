"""A small RP2040 PIO state-machine interpreter for the tests (no PIO emulator installs from PyPI).

It runs assembled instruction words (as ``adafruit_pioasm`` makes them) cycle by cycle for the
instructions occ-tx's program may use: JMP (always), OUT PINS / OUT NULL / OUT X / OUT Y with
autopull (shift left or right), PULL (block), SET PINS / X / Y, MOV X/Y, NOP; the delay field and
``.wrap``.  It records the OUT pin's level at every state-machine cycle.
"""

from __future__ import annotations

import numpy as np


class PioError(RuntimeError):
    pass


def run(program: list[int], wrap_target: int, wrap: int, words: list[int], n_cycles: int,
        shift_left: bool = True, autopull: bool = True, pull_thresh: int = 32, sideset_bits: int = 0) -> np.ndarray:
    """Pin 0's level at each of ``n_cycles`` state-machine cycles, the TX FIFO fed ``words`` cyclically."""
    reg = {0b000: 0, 0b001: 0, 0b010: 0}  # PINS (pin 0), X, Y by their destination codes
    osr = 0
    osr_count = 32  # empty: the first OUT pulls
    fifo_pos = 0
    pc = 0
    out = np.zeros(n_cycles, dtype=np.uint8)
    cycle = 0
    delay_bits = 5 - sideset_bits

    def write(dest: int, val: int, what: str) -> None:
        if dest not in reg:
            raise PioError(f"{what} destination {dest} is not emulated")
        reg[dest] = val & 1 if dest == 0b000 else val

    def pull() -> None:
        nonlocal osr, osr_count, fifo_pos
        osr = words[fifo_pos % len(words)] & 0xFFFFFFFF
        fifo_pos += 1
        osr_count = 0

    while cycle < n_cycles:
        ins = program[pc]
        op = ins >> 13
        delay = (ins >> 8) & ((1 << delay_bits) - 1)
        arg1 = (ins >> 5) & 7
        arg2 = ins & 31
        next_pc = wrap_target if pc == wrap else pc + 1
        if op == 0b000:  # JMP
            if arg1 != 0:
                raise PioError("only unconditional JMP is emulated")
            next_pc = arg2
        elif op == 0b011:  # OUT
            n = arg2 or 32
            if autopull and osr_count >= pull_thresh:
                pull()
            if shift_left:
                val = (osr >> (32 - n)) & ((1 << n) - 1)
                osr = (osr << n) & 0xFFFFFFFF
            else:
                val = osr & ((1 << n) - 1)
                osr >>= n
            osr_count += n
            if arg1 != 0b011:  # OUT NULL discards
                write(arg1, val, "OUT")
        elif op == 0b100:  # PUSH / PULL
            if not ins & 0x80:
                raise PioError("PUSH is not emulated")
            pull()
        elif op == 0b111:  # SET
            write(arg1, arg2, "SET")
        elif op == 0b101:  # MOV (NOP is mov y, y)
            write(arg1, {0b001: reg[1], 0b010: reg[2]}.get(ins & 7, 0), "MOV")
        else:
            raise PioError(f"instruction 0x{ins:04x} is not emulated")
        for _ in range(1 + delay):
            if cycle < n_cycles:
                out[cycle] = reg[0b000]
            cycle += 1
        pc = next_pc
    return out
