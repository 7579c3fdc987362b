#!/usr/bin/env python3
"""A calibration session with pyxcp against the running ECU: measure, then change values live.

    opener run --xcp -i socketcan -c vcan0 --cycle ftp75 &          # (or any bus both can reach)
    opener a2l -o opener_em.a2l
    python scripts/xcp_session.py -i socketcan -c vcan0 --a2l opener_em.a2l \\
        --daq tick,u_f,torque_cmd_front_nm,torque_cmd_rear_nm --set BM13.alpha_nm=20 --set BM13.beta_nm=5 \\
        --at-tick 3000 --json session.json

What a calibration engineer does with CANape or INCA, with pyxcp (a real XCP
master from PyPI) over the same python-can bus as the rig:

1. CONNECT (repeated until the ECU answers), GET_COMM_MODE_INFO, GET_ID:
   the A2L name the ECU reports must be the A2L's EPK (the wrong A2L is refused);
2. uploads every --set characteristic by its A2L address (before);
3. a DAQ list of the --daq measurements on the 10 ms event (event 0), decoded
   by pyxcp's own DAQ processor (``DaqOnlinePolicy``);
4. once a DAQ sample of tick >= --at-tick has come: downloads the --set values
   (SET_MTA + DOWNLOAD, a FLOAT64 in two commands), uploads them again (after);
5. keeps measuring until the run ends (no DAQ for --quiet-s) or --max-s, then
   stops DAQ and disconnects.

The JSON written (--json) holds the ECU's id, the values before and after,
every DAQ sample ({name: value}, with tick if measured) and the tick of the
first sample after the write was acknowledged. Exit 0 when the session ran;
2 (one line) for a refused argument, 1 when the ECU did not answer.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import stat
import struct
import sys
import time
from pathlib import Path

from dbc.bus.opening import open_bus
from dbc.bus.options import add_bus_args, resolve
from dbc.codec import default_codec
from dbc.common.cli import OneLineParser, run_main
from dbc.common.errors import OpenerError

# opener a2l writes about 115 KB, which pya2ldb parses in 2-7 s cold on two shared cores; its parser is
# superlinear (6 MB took 5.5 min and 1 GB), so the cap is 1 MiB: about 9x the ECU's own A2L,
# parsed in a few seconds. A master never needs more of this ECU.
MAX_A2L_BYTES = 1 << 20
_A2L_TEXT = re.compile(rb"[^\t\n\r\x20-\x7e]")
_INCLUDE = re.compile(rb"/include\b", re.IGNORECASE)
TYPES = {"FLOAT64_IEEE": ("F64", "<d", 8), "FLOAT32_IEEE": ("F32", "<f", 4), "UBYTE": ("U8", "<B", 1),
         "UWORD": ("U16", "<H", 2), "ULONG": ("U32", "<I", 4), "SBYTE": ("I8", "<b", 1)}


def read_a2l(path: Path) -> tuple[str, dict[str, tuple[int, str]]]:
    """(EPK, {name: (address, A2L data type)}) of every characteristic and measurement, read with pya2ldb."""
    import pya2l
    from pya2l import model

    name = ascii(str(path))[1:-1]   # a path is said, never its control bytes
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise OpenerError(f"{name}: cannot read ({exc.strerror}; opener a2l writes it)") from None
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            raise OpenerError(f"{name}: not a regular file (an A2L is read whole)")
        data = fh.read(MAX_A2L_BYTES + 1)
    if len(data) > MAX_A2L_BYTES:   # the parser would take minutes and gigabytes on such a file
        raise OpenerError(f"{name}: more than {MAX_A2L_BYTES >> 20} MiB, more than an A2L of this ECU "
                          "(opener a2l writes about 115 KB)")
    bad = _A2L_TEXT.search(data)
    if bad:
        raise OpenerError(f"{name}: not an A2L of this ECU (byte {bad.group()[0]:#04x} at offset {bad.start()}: "
                          "opener a2l writes ASCII text)")
    if _INCLUDE.search(data):
        # /include would read any file (/dev/zero, one of 200 MiB, the A2L itself) past the cap;
        # the ECU's A2L is one file.
        raise OpenerError(f"{name}: /include is refused (opener a2l writes one self-contained file)")
    logging.disable(logging.CRITICAL)   # pya2ldb logs its progress, and "Empty AML section", whatever its loglevel says
    try:
        with _quiet_stdout():
            s = pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, loglevel="ERROR")
    except Exception as exc:  # pya2ldb's parser raises its own types; any of them: not an A2L we can use
        logging.disable(logging.NOTSET)
        raise OpenerError(f"{name}: not an A2L pya2ldb can read ({type(exc).__name__})") from None
    out: dict[str, tuple[int, str]] = {}
    try:
        layouts = {r.name: r for r in s.query(model.RecordLayout).all()}
        for c in s.query(model.Characteristic).all():
            out[c.name] = (c.address, layouts[c.deposit].fnc_values.datatype)
        for m in s.query(model.Measurement).all():
            out[m.name] = (m.ecu_address.address, m.datatype)
        mod = s.query(model.ModPar).first()
        epk = mod.epk.identifier if mod is not None and mod.epk is not None else None
    except Exception as exc:  # a file pya2ldb read but that lacks what an A2L of this ECU has
        raise OpenerError(f"{name}: not the A2L of an opener ECU ({type(exc).__name__})") from None
    finally:
        s.close()
        logging.disable(logging.NOTSET)
    if not epk or not out:
        raise OpenerError(f"{name}: not the A2L of an opener ECU (no EPK, or no characteristics and measurements)")
    return epk, out


def seed_n_key(k_xcp: bytes):
    """pyxcp's ``seed_n_key_function`` for this ECU: the key of a seed is AES-128-CMAC(K_XCP, seed)."""
    from firmware_py.xcp.protocol import unlock_key

    def seed_n_key_function(resource: int, seed: bytes) -> bytes:
        return unlock_key(bytes(seed), k_xcp)
    return seed_n_key_function


def unlock(x, resources: tuple[int, ...] = (0x01, 0x04)) -> None:
    """GET_SEED and UNLOCK of each resource, the key from pyxcp's ``seed_n_key_function``.

    Not pyxcp's ``cond_unlock``: it subtracts each GET_SEED(remaining) answer's length (which the
    standard makes the seed's remaining length, not the part's) and so reads a 16-byte seed in 6-byte
    parts as 12 bytes."""
    fn = x.seed_n_key_function
    for res in resources:
        r = x.getSeed(0, res)
        total, seed = r.length, bytes(r.seed)
        while len(seed) < total:
            seed += bytes(x.getSeed(1, res).seed)
        if total == 0:
            continue   # not locked
        key = fn(res, seed[:total])
        for i in range(0, len(key), 6):
            x.unlock(len(key) - i, key[i:i + 6])


def cross_check(path: Path, epk: str, syms: dict[str, tuple[int, str]]) -> None:
    """Every symbol's address and type against the ECU image the EPK names, before any byte is sent.

    The EPK is a digest of every item's name, type and address (firmware_py/xcp/image.py), but an A2L
    is text: one edited to move an address keeps its EPK, and a write meant for one value would land
    on another. Where the EPK is the shipped calibration's image, it is rebuilt here and compared."""
    from firmware_py.core.calibration import load_calibration
    from firmware_py.xcp.image import Layout

    lay = Layout(load_calibration())
    if lay.epk != epk:
        print(f"xcp_session: warning: {epk} is not the shipped calibration's image ({lay.epk}): its addresses are "
              "checked by the ECU's EPK answer only", file=sys.stderr, flush=True)
        return
    for name, (addr, dtype) in syms.items():
        it = lay.by_name.get(name)
        if it is None or it.address != addr or it.dtype != dtype:
            raise OpenerError(f"{ascii(str(path))[1:-1]}: {ascii(name)[1:-1]} is at {addr:#x} ({dtype}) in the A2L, "
                              f"but {epk}'s image has it elsewhere: an edited A2L, refused")


class _quiet_stdout:  # noqa: N801 - a context manager read as a statement
    """File descriptors 1 and 2 to /dev/null for a while: pya2ldb's parser prints "Empty AML section"
    there at every read, past Python's logging (its failures come back as exceptions, said in one line)."""

    def __enter__(self):
        sys.stdout.flush()
        sys.stderr.flush()
        self._saved = [os.dup(1), os.dup(2)]
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.dup2(null, 2)
        os.close(null)

    def __exit__(self, *exc) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, saved in zip((1, 2), self._saved):
            os.dup2(saved, fd)
            os.close(saved)


def _app(timeout: float = 1.0, k_xcp: bytes | None = None):
    """pyxcp's configuration for the rig: the DBC's XCP ids, frames padded to 8 bytes (the DBC's DLC)."""
    from pyxcp.config import create_application_from_config, set_application

    codec = default_codec()
    app = create_application_from_config({"Transport": {"CAN": {
        "can_id_master": codec["XCP_Cmd"].frame_id, "can_id_slave": codec["XCP_Res"].frame_id,
        "max_dlc_required": True, "padding_value": 0}},
        **({"General": {"seed_n_key_function": seed_n_key(k_xcp)}} if k_xcp is not None else {})},
        log_level=logging.WARNING)
    app.transport.timeout = timeout
    set_application(app)   # pyxcp's global: without it, a part that asks for it parses sys.argv as its own options
    return app


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="scripts/xcp_session.py", description="pyxcp session against the rig's ECU (docs/xcp.md)")
    add_bus_args(ap)
    ap.add_argument("--a2l", type=Path, required=True, metavar="FILE", help="the ECU's A2L (opener a2l)")
    ap.add_argument("--daq", default="tick,u_f,torque_cmd_front_nm,torque_cmd_rear_nm", metavar="NAMES",
                    help="measurements of the DAQ list, comma-separated")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a characteristic to download")
    ap.add_argument("--at-tick", type=int, default=0, metavar="K", help="download once a DAQ sample of tick >= K came")
    ap.add_argument("--atomic", action="store_true",
                    help="make every --set take effect in the same step: the ECU runs on the reference page while "
                         "they are written to the working page, then switches back (SET_CAL_PAGE)")
    ap.add_argument("--until-tick", type=int, metavar="K", help="end the session once a DAQ sample of tick >= K came")
    ap.add_argument("--max-s", type=float, default=600.0, metavar="S", help="end the session after S seconds")
    ap.add_argument("--quiet-s", type=float, default=3.0, metavar="S", help="end it after S seconds without DAQ data")
    ap.add_argument("--connect-s", type=float, default=60.0, metavar="S", help="how long to wait for the ECU")
    ap.add_argument("--timeout", type=float, default=1.0, metavar="S",
                    help="pyxcp's answer timeout (default 1 s; more in an emulated guest: a late answer taken for a "
                         "lost one is repeated, and the repetition moves the MTA on)")
    ap.add_argument("--json", type=Path, metavar="FILE", help="write the session's record here")
    ap.add_argument("--ready", type=Path, metavar="FILE",
                    help="create FILE (empty) once the A2L is read and the master starts connecting, for a script "
                         "that starts the rig then (scripts/xcp_rig.sh; default: none)")
    ap.add_argument("--prescaler", type=int, metavar="P",
                    help="the DAQ list's prescaler (default: the least that keeps the list within the ECU's DAQ budget)")
    ap.add_argument("--keys", type=Path, metavar="FILE",
                    help="keys file with the XCP key of seed & key (default: the development keys, virtual buses only)")
    return ap


def odts(sizes: list[int], payload: int = 7, first: int | None = None) -> list[int]:
    """The bytes of each DTO of a DAQ list of signals of these byte sizes, first fit (pyxcp packs so):
    ``payload`` bytes an ODT after its PID, ``first`` in the first (a time stamp takes the rest)."""
    first = payload if first is None else first
    bins: list[int] = []
    for n in sorted(sizes, reverse=True):
        for i, b in enumerate(bins):
            if b + n <= (first if i == 0 else payload):
                bins[i] += n
                break
        else:
            bins.append(n)
    return [1 + b + (payload - first if i == 0 else 0) for i, b in enumerate(bins)]


def least_prescaler(dtos: list[int], fd: bool = False, bitrate: int = 500_000, data_bitrate: int | None = None) -> int:
    """The least prescaler the ECU's DAQ budget (firmware_py/xcp/slave.py) lets a list of DTOs of these sizes run with."""
    from firmware_py.xcp.protocol import (
        DAQ_MAX_BUS_SHARE,
        DAQ_MAX_BUS_SHARE_FD,
        DAQ_MAX_FRAMES_PER_STEP,
        DATA_BITRATE_FD,
        DTO_BITS,
        STEP_S,
        dto_frame_length,
        fd_frame_bits,
    )

    if fd:
        bits = sum(fd_frame_bits(dto_frame_length(n, True), bitrate, data_bitrate or DATA_BITRATE_FD) for n in dtos)
    else:
        bits = DTO_BITS * len(dtos)
    share = DAQ_MAX_BUS_SHARE_FD if fd else DAQ_MAX_BUS_SHARE
    p = 1
    while len(dtos) / p > DAQ_MAX_FRAMES_PER_STEP or bits / p / STEP_S / bitrate > share:
        p += 1
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_main("xcp_session", _run, args)


def _run(args) -> int:
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.master.errorhandler import SystemExit as XcpRefused  # not builtins.SystemExit: an Exception
    from pyxcp.types import XcpResponseError, XcpTimeoutError

    epk, syms = read_a2l(args.a2l)
    cross_check(args.a2l, epk, syms)
    names = [n.strip() for n in args.daq.split(",") if n.strip()]
    sets = []
    for spec in args.set:
        name, _, val = spec.partition("=")
        if name not in syms:
            raise OpenerError(f"--set {spec}: {name} is not in {args.a2l}")
        try:
            sets.append((name, float(val)))
        except ValueError:
            raise OpenerError(f"--set {spec}: {val!r} is not a number") from None
    for n in names:
        if n not in syms:
            raise OpenerError(f"--daq: {n} is not in {args.a2l}")
    samples: list[dict] = []
    last = {"t": time.monotonic()}

    class Collect(DaqOnlinePolicy):
        def on_daq_list(self, daq_list, ts0, ts1, payload):
            # ts1: the ECU's DAQ time stamp (its 10 ms tick clock) in ns, which pyxcp counts from the first sample
            samples.append({**dict(zip(names, payload)), "ecu_time_s": ts1 / 1e9})
            last["t"] = time.monotonic()

    from pyxcp.master import Master

    from firmware_py.xcp.protocol import MAX_DTO, MAX_DTO_FD, TS_BYTES, TS_BYTES_FD
    from firmware_py.xcp.slave import load_xcp_key

    cfg = resolve(args)
    fd = bool(cfg.get("fd"))   # the ECU's DTOs are CAN FD where the rig runs with --fd
    max_dto, ts = (MAX_DTO_FD, TS_BYTES_FD) if fd else (MAX_DTO, TS_BYTES)
    dtos = odts([TYPES[syms[n][1]][2] for n in names], max_dto - 1, max_dto - 1 - ts)
    prescaler = args.prescaler or least_prescaler(dtos, fd, int(cfg.get("bitrate") or 500_000), cfg.get("data_bitrate"))
    if not 1 <= prescaler <= 255:
        raise OpenerError(f"--prescaler {prescaler}: must be 1 to 255")
    daq = DaqList(name="opener", event_num=0, stim=False, enable_timestamps=True, priority=0, prescaler=prescaler,
                  measurements=[(n, syms[n][0], 0, TYPES[syms[n][1]][0]) for n in names])
    app = _app(args.timeout, load_xcp_key(args.keys, cfg))
    policy = Collect([daq])
    # The slave's answers and DTOs only, as a master's acceptance filter takes them: pyxcp's listener
    # is Python, and the rig's traffic (20 frames a tick, thousands of ticks a second in lock-step)
    # queued in front of an answer held it past pyxcp's timeout - with the master in the rig's own
    # process, a third of the runs.
    bus = open_bus(cfg, consumes=[default_codec()["XCP_Res"].frame_id])
    rec: dict = {"a2l_epk": epk, "prescaler": prescaler}
    try:
        failed = None
        with Master("can", config=app, policy=policy, transport_layer_interface=bus) as x:
            try:
                t_end = time.monotonic() + args.connect_s
                print(f"xcp_session: {args.a2l.name} read ({len(syms)} symbols); connecting", file=sys.stderr, flush=True)
                if args.ready is not None:
                    args.ready.touch()
                logging.disable(logging.CRITICAL)   # pyxcp logs every unanswered CONNECT with a traceback
                try:
                    while True:
                        try:
                            x.connect()
                            break
                        except XcpTimeoutError:
                            if time.monotonic() > t_end:
                                raise OpenerError(f"no XCP answer in {args.connect_s:g} s (is the ECU running with "
                                                  "--xcp?)", 1) from None
                finally:
                    logging.disable(logging.NOTSET)
                if x.slaveProperties.optionalCommMode:
                    x.getCommModeInfo()
                rec["id"] = x.identifier(0x01)
                if rec["id"] != epk:
                    raise OpenerError(f"the ECU is {rec['id']}, the A2L {args.a2l} is {epk}: not this ECU's A2L")
                unlock(x)   # CAL/PAG and DAQ: seed & key

                def upload(name):
                    addr, t = syms[name]
                    x.setMta(addr)
                    return struct.unpack(TYPES[t][1], x.fetch(TYPES[t][2]))[0]

                rec["before"] = {n: upload(n) for n, _ in sets}
                policy.setup()
                policy.start()
                last["t"] = time.monotonic()   # quiet from now on, not since the session began
                t0 = time.monotonic()
                written = False
                gone = False
                while time.monotonic() - t0 < args.max_s:
                    if time.monotonic() - last["t"] > args.quiet_s:
                        gone = True   # the run ended (the ECU process with it): nothing to stop or disconnect
                        break
                    tick = samples[-1].get("tick", 0) if samples else -1
                    if args.until_tick is not None and tick >= args.until_tick:
                        break
                    if not written and sets and tick >= args.at_tick:
                        if args.atomic:
                            x.setCalPage(0x01, 0, 1)      # the ECU on the reference page ...
                        for n, v in sets:
                            addr, t = syms[n]
                            data = struct.pack(TYPES[t][1], v)
                            x.setMta(addr)
                            for i in range(0, len(data), 6):   # DOWNLOAD carries 6 bytes on classical CAN
                                x.download(data[i:i + 6])
                        if args.atomic:
                            x.setCalPage(0x01, 0, 0)      # ... and back on the working page: all at one step
                        rec["written_after_sample"] = len(samples)
                        rec["tick_at_write"] = samples[-1].get("tick")
                        written = True
                    time.sleep(0.01)
                rec["ecu_gone"] = gone
                if not gone:
                    policy.stop()
                    rec["after"] = {n: upload(n) for n, _ in sets}
                    x.disconnect()
                # pyxcp's CAN transport closes the bus without waiting for its listener thread,
                # which then reads a closed socket once and logs it: end the listener first.
                x.transport.finish_listener()
                listener = getattr(x.transport, "listener", None)
                if listener is not None and listener.is_alive():
                    listener.join(timeout=1.0)
            except OpenerError as exc:   # said after the master is closed: its exit logs what passes through it
                failed = exc
            except XcpRefused as exc:    # pyxcp's error handler ends a refused command so (an Exception)
                failed = OpenerError(f"the ECU refused a command: {getattr(exc, 'error_code', exc)} "
                                     f"(pyxcp's last command: {getattr(x.transport, 'last_command', '?')})", 1)
            except XcpResponseError as exc:   # the same, where pyxcp's error handling is off
                failed = OpenerError(f"the ECU refused a command: {exc.get_error_code()}", 1)
        if failed is not None:
            raise failed
    finally:
        bus.shutdown()
    rec["samples"] = samples
    if args.json:
        args.json.write_text(json.dumps(rec))
    print(f"xcp_session: {rec['id']}: {len(samples)} DAQ samples; before {rec.get('before')} after {rec.get('after')}"
          + (f"; written at tick {rec['tick_at_write']}" if "tick_at_write" in rec else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
