"""XCP's protocol layer as the rig's slave speaks it: packet and error codes, the slave's limits
and budgets (DAQ lists, ODTs, frames and bus share, commands a second), DAQ list records, the
frame lengths and bit times of a DTO, and the UNLOCK key of a seed (ASAM MCD-1 XCP 1.x, part 2).

Why each limit has the value it has is said beside it; docs/xcp.md has the budgets' figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dbc.common.units import TICK_S
from firmware_py.xcp.image import EPK_ADDR

MAX_CTO = 8
MAX_DTO = 8
MAX_DTO_FD = 64
FD_LENGTHS = (8, 12, 16, 20, 24, 32, 48, 64)   # the CAN FD frame lengths above classic's 8
PAGE_WORKING, PAGE_REFERENCE = 0, 1
EVENT_NAME = b"step_10ms"
EVENT_NAME_ADDR = EPK_ADDR + 0x100
MAX_DAQ = 16          # DAQ lists
# ODTs that may be allocated in all: a DAQ configuration's ODTs are its frames per cycle, and
# the budget below lets at most DAQ_MAX_FRAMES_PER_STEP of them out a step; 64 is that times
# a prescaler of about 6 (what ten 4-byte signals need on classical CAN), never 252 ODTs a step.
MAX_ODT_TOTAL = 64
MAX_ENTRIES = 7       # per ODT: a DTO holds 7 bytes after its PID
MAX_ENTRIES_FD = 16   # on CAN FD: 63 bytes after the PID

# DAQ time stamps: the tick of the step sampled (the ECU's own clock: lock-step the plant's tick,
# real time its 10 ms loop's count), unit 1 ms x 10 ticks = 10 ms. Two bytes on classical CAN (a
# FLOAT32 still fits the first ODT beside it; wraps after 655 s, which a master unwraps), four on FD.
TS_UNIT_1MS = 6
TS_TICKS = 10
TS_BYTES, TS_BYTES_FD = 2, 4

# The DAQ budget: what running lists may send, checked at START (a configuration legal list
# by list is refused when the lists together are over it). Frames per 10 ms step (the
# prescaler divides), and the share of the bus: the matrix takes 29.1 % of 500 kbit/s
# (scripts/bus_load.py) and is designed to stay under 35 %, so DAQ gets the 5 % between.
DAQ_MAX_FRAMES_PER_STEP = 10.0
DAQ_MAX_BUS_SHARE = 0.05
# On CAN FD the matrix is the same 29.1 % (classic frames) and the whole bus is to stay under
# 30 %: DAQ gets 0.9 %. Its frames' data phase at the bus's data bit rate (DATA_BITRATE_FD if
# none is named: the usual 2 Mbit/s), the rest at the nominal one.
DAQ_MAX_BUS_SHARE_FD = 0.009
DATA_BITRATE_FD = 2_000_000
STEP_S = TICK_S
DTO_BITS = 135        # an 8-byte classical frame, 11-bit id, worst-case stuffing (scripts/bus_load.py)

# The command budget: a master waits for each answer, which in real time comes in the next
# tick's read window, so an honest one sends at most about 100 commands a second; DAQ set-up
# comes in a burst of some 40. Beyond the bucket a command is not executed: the first gets
# ERR_CMD_BUSY (pyxcp waits and repeats), the rest of a flood get nothing (no frame sent for
# a frame received), so a flood costs the ECU its reading only.
CMD_RATE_PER_S = 200.0
CMD_BURST = 64

# Seed & key (resource protection): CAL/PAG and DAQ are locked at CONNECT; the key of a
# 16-byte random seed is AES-128-CMAC(K_XCP, seed), the keys file's XCP entry.
RES_CALPAG, RES_DAQ = 0x01, 0x04
PROTECTED = RES_CALPAG | RES_DAQ
SEED_BYTES = KEY_BYTES = 16
UNLOCK_TRIES = 3      # wrong keys in a row before GET_SEED is refused ...
LOCKOUT_S = 10.0      # ... for this long

# Packet identifiers and error codes (XCP part 2, protocol layer).
RES, ERR = 0xFF, 0xFE
ERR_CMD_SYNCH = 0x00
ERR_CMD_BUSY = 0x10
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_ACCESS_LOCKED = 0x25
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_RES_TEMP_NOT_ACCESSIBLE = 0x33


class Refused(Exception):  # noqa: N818 - not an error of the slave: its answer, an error packet
    """A command answered with an error packet."""

    def __init__(self, code: int, why: str = "") -> None:
        super().__init__(why)
        self.code = code


@dataclass
class Odt:
    entries: list[list[int]]          # [address, size] (size 0: not yet written)


@dataclass
class DaqList:
    odts: list[Odt] = field(default_factory=list)
    mode: int = 0
    event: int | None = None
    prescaler: int = 1
    priority: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    counter: int = 0


def unlock_key(seed: bytes, key: bytes) -> bytes:
    """The UNLOCK key of a seed: AES-128-CMAC(K_XCP, seed), all 16 bytes (what a master computes)."""
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    c = cmac.CMAC(algorithms.AES(key))
    c.update(seed)
    return c.finalize()


def dto_frame_length(n: int, fd: bool) -> int:
    """The frame length a packet of ``n`` bytes is padded to: 8 (classical CAN, and FD up to 8), else the
    least CAN FD length that holds it."""
    if not fd or n <= 8:
        return 8
    return next(x for x in FD_LENGTHS if x >= n)


def fd_frame_bits(n: int, bitrate: int, data_bitrate: int) -> float:
    """A CAN FD frame of ``n`` data bytes (11-bit id, bit-rate switch), worst-case stuffing, in bit times of
    the nominal ``bitrate``: SOF to BRS (17 bits, stuffed) and ACK to the interframe space (12) nominal; ESI,
    DLC and data (stuffed), the stuff count (4) and CRC (17 up to 16 bytes, else 21) with their fixed stuff
    bits, and the CRC delimiter at ``data_bitrate``."""
    arb = 17 + (17 - 1) // 4 + 12
    dyn = 5 + 8 * n
    crc = 17 if n <= 16 else 21
    data = dyn + (dyn - 1) // 4 + 4 + crc + (4 + crc + 3) // 4 + 1
    return arb + data * bitrate / data_bitrate
