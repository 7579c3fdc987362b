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
import struct
import sys
import time
from pathlib import Path

from dbc.bus import add_bus_args, open_bus, resolve
from dbc.codec import default_codec
from dbc.errors import OpenerError
from firmware_py.shell import OneLineParser, run_main

MAX_A2L_BYTES = 16 << 20
TYPES = {"FLOAT64_IEEE": ("F64", "<d", 8), "FLOAT32_IEEE": ("F32", "<f", 4), "UBYTE": ("U8", "<B", 1),
         "UWORD": ("U16", "<H", 2), "ULONG": ("U32", "<I", 4), "SBYTE": ("I8", "<b", 1)}


def read_a2l(path: Path) -> tuple[str, dict[str, tuple[int, str]]]:
    """(EPK, {name: (address, A2L data type)}) of every characteristic and measurement, read with pya2ldb."""
    import pya2l
    from pya2l import model

    if not path.is_file():
        raise OpenerError(f"{path}: no such file, or not a file (opener a2l writes it)")
    if path.stat().st_size > MAX_A2L_BYTES:   # the parser would take minutes and gigabytes on such a file
        raise OpenerError(f"{path}: {path.stat().st_size} bytes, more than an A2L of this ECU "
                          f"(at most {MAX_A2L_BYTES >> 20} MiB; opener a2l writes about 115 KB)")
    logging.disable(logging.WARNING)   # pya2ldb logs its progress at INFO whatever its loglevel says
    try:
        s = pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, loglevel="ERROR")
    except Exception as exc:  # pya2ldb's parser raises its own types; any of them: not an A2L we can use
        raise OpenerError(f"{path}: not an A2L pya2ldb can read ({type(exc).__name__})") from None
    finally:
        logging.disable(logging.NOTSET)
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
        raise OpenerError(f"{path}: not the A2L of an opener ECU ({type(exc).__name__})") from None
    finally:
        s.close()
    if not epk or not out:
        raise OpenerError(f"{path}: not the A2L of an opener ECU (no EPK, or no characteristics and measurements)")
    return epk, out


def _app(timeout: float = 1.0):
    """pyxcp's configuration for the rig: the DBC's XCP ids, frames padded to 8 bytes (the DBC's DLC)."""
    from pyxcp.config import create_application_from_config, set_application

    codec = default_codec()
    app = create_application_from_config({"Transport": {"CAN": {
        "can_id_master": codec["XCP_Cmd"].frame_id, "can_id_slave": codec["XCP_Res"].frame_id,
        "max_dlc_required": True, "padding_value": 0}}}, log_level=logging.WARNING)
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
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_main("xcp_session", _run, args)


def _run(args) -> int:
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.types import XcpTimeoutError

    epk, syms = read_a2l(args.a2l)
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
            samples.append(dict(zip(names, payload)))
            last["t"] = time.monotonic()

    daq = DaqList(name="opener", event_num=0, stim=False, enable_timestamps=False, priority=0, prescaler=1,
                  measurements=[(n, syms[n][0], 0, TYPES[syms[n][1]][0]) for n in names])
    from pyxcp.master import Master

    app = _app(args.timeout)
    policy = Collect([daq])
    bus = open_bus(resolve(args))
    rec: dict = {"a2l_epk": epk}
    try:
        failed = None
        with Master("can", config=app, policy=policy, transport_layer_interface=bus) as x:
            try:
                t_end = time.monotonic() + args.connect_s
                print(f"xcp_session: {args.a2l.name} read ({len(syms)} symbols); connecting", file=sys.stderr, flush=True)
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
            except SystemExit as exc:    # pyxcp's error handler ends a refused command this way
                failed = OpenerError(f"the ECU refused a command: {getattr(exc, 'error_code', exc)} "
                                     f"(pyxcp's last command: {getattr(x.transport, 'last_command', '?')})", 1)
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
