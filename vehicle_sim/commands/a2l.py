"""``opener a2l``: the A2L (ASAM MCD-2 MC) of the ECU's XCP image, for pyxcp, CANape or INCA."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from dbc.common.errors import EXIT_OK, OpenerError
from firmware_py.xcp.a2l import a2l_text
from firmware_py.xcp.image import Layout
from vehicle_sim import __version__
from vehicle_sim.commands.options import add_calibration_args, resolve_calibration


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "a2l", help="write the A2L of the ECU's XCP memory image (every characteristic and measurement, "
                    "with address, type, unit and limits)",
        description="Write the A2L file a calibration tool (pyxcp, Vector CANape, ETAS INCA) needs to calibrate "
                    "and measure the ECU over XCP on CAN (python -m firmware_py --xcp, opener run --xcp). It is "
                    "made from the same description as the ECU's memory image, for the calibration given; its "
                    "name is the image's identifier, which GET_ID returns. docs/xcp.md.")
    p.add_argument("file", type=Path, nargs="?", metavar="FILE", help="where to write it (as -o FILE)")
    p.add_argument("-o", "--output", type=Path, metavar="FILE",
                   help="where to write it (default: <identifier>.a2l in the current directory; - for stdout)")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    add_calibration_args(p)
    p.set_defaults(func=_do_a2l)


def _do_a2l(args: argparse.Namespace) -> int:
    if args.file is not None:
        if args.output is not None and args.output != args.file:
            raise OpenerError(f"two files to write: {args.file} and -o {args.output} (name one)")
        args.output = args.file
    lay = Layout(resolve_calibration(args))
    text = a2l_text(lay, version=__version__)
    if args.output is not None and str(args.output) == "-":
        sys.stdout.write(text)
        return EXIT_OK
    out = args.output if args.output is not None else Path(f"{lay.a2l_name}.a2l")
    if out.is_dir():
        raise OpenerError(f"{out} is a directory: name the file to write (-o FILE)")
    try:
        # Never through a symbolic link (it could point anywhere the user may write): O_NOFOLLOW,
        # and --overwrite replaces the file's contents, not what a link names.
        flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | (os.O_TRUNC if args.overwrite else os.O_EXCL)
        if out.is_symlink():
            raise OpenerError(f"{out} is a symbolic link: refusing to write through it (name the file itself)")
        fd = os.open(out, flags, 0o644)
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(text)
    except FileExistsError:
        raise OpenerError(f"{out} exists: refusing to overwrite it (choose another file, or add --overwrite)") from None
    except OSError as exc:
        raise OpenerError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"wrote {out}: {sum(1 for it in lay.cal_items)} characteristics, {len(lay.meas_items)} measurements, "
          f"EPK {lay.epk}")
    return EXIT_OK
