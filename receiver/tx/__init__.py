"""``occ-tx``: the transmitter side, built on the receiver's own framing and Manchester code.

Torch-free (it runs on a Pi for the SPI transmitter).  ``waveform`` holds the LED waveform as a
hardware target makes it (chip edges from the target's own clock); ``targets`` plans each
target's clock (RP2040 PIO, AVR timer, Raspberry Pi SPI, WAV, CSV), says its timing error and
writes its program or file; ``cli`` is the command line.
"""
