"""End-to-end protection: CRC-8 SAE J1850 with a data id, and a 4-bit alive counter.

The scheme (chosen among those the project allows): the CRC byte is computed
with CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF;
check value 0x4B over "123456789") over the message's 16-bit data id (low byte
first) followed by every byte of the frame except the CRC byte itself. The
data id never travels on the bus, so a frame that lands on the wrong id - or a
sender with the wrong matrix - fails the check. The alive counter counts
0..15 per message and wraps.

The CRC comes from a library, not from code here: ``fastcrc`` (Rust, 0.07 µs
per frame) where its wheel installs, else the pure-Python ``crc`` package
(10 µs per frame); the tests check both against the published check value and
against each other.
"""

from __future__ import annotations

try:
    from fastcrc.crc8 import sae_j1850 as _crc8

    CRC_BACKEND = "fastcrc"
except ImportError:  # pragma: no cover - platforms without a fastcrc wheel
    from crc import Calculator, Crc8

    _crc8 = Calculator(Crc8.SAEJ1850, optimized=True).checksum
    CRC_BACKEND = "crc"

COUNTER_MODULO = 16


def crc8_sae_j1850(data: bytes) -> int:
    return _crc8(data)


def frame_crc(data_id: int, payload_without_crc: bytes) -> int:
    return _crc8(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + payload_without_crc)


def counter_step(previous: int, current: int) -> int:
    """How far the alive counter advanced (1 = the next frame, 0 = repeated)."""
    return (current - previous) % COUNTER_MODULO
