"""The Raspberry Pi transmitter: an occ-tx SPI byte stream shifted out of MOSI by SPI0's DMA.

On the Pi: enable SPI (``dtparam=spi=on``), fix the core clock that drives SPI
(``core_freq=250`` and ``core_freq_min=250`` in ``config.txt``; otherwise the SPI rate follows the
core's frequency scaling), and raise spidev's buffer (``spidev.bufsiz=65536`` on the kernel
command line) so that each transfer is long: the driver leaves a short idle gap between
transfers, during which MOSI holds low.  Wire MOSI (GPIO 10) to the LED driver's input.
"""

from __future__ import annotations


class SpiError(RuntimeError):
    pass


def send_forever(stream: bytes, speed_hz: int, device: str = "/dev/spidev0.0", chunk: int = 65536) -> None:
    try:
        import spidev  # only on the Pi
    except ImportError:
        raise SpiError("the spidev module is missing (pip install spidev, on a Raspberry Pi)") from None
    try:
        bus, dev = (int(x) for x in device.removeprefix("/dev/spidev").split("."))
    except ValueError:
        raise SpiError(f"{device} is not an SPI device path like /dev/spidev0.0") from None
    spi = spidev.SpiDev()
    try:
        spi.open(bus, dev)
    except OSError as e:
        raise SpiError(f"cannot open {device}: {e.strerror}") from None
    spi.mode = 0
    spi.max_speed_hz = int(speed_hz)
    reps = max(1, chunk // max(1, len(stream)))
    buf = stream * reps  # whole cycles per transfer, so every transfer starts a cycle
    try:
        while True:
            spi.writebytes2(buf)
    finally:
        spi.close()
