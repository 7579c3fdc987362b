"""``opener keys``: SecOC key files (docs/security.md, "Keys")."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("keys", help="SecOC key files: make one of fresh random keys")
    sub = p.add_subparsers(dest="keys_command", metavar="ACTION")
    sub.required = True
    what = "write a key file of fresh random AES-128 keys, one per sending node (mode 0600; never over an existing file)"
    new = sub.add_parser("new", help=what, description=what)
    new.add_argument("file", type=Path, metavar="FILE", help="the key file to write (it must not exist)")
    new.add_argument("--dbc", type=Path, metavar="FILE", help="the matrix whose senders get keys "
                                                               "(default dbc/opener.dbc)")
    p.set_defaults(func=_do_keys)


def _do_keys(args: argparse.Namespace) -> int:
    from dbc.bus.keys import new_key_file, secured_senders
    from dbc.codec import load_rig_codec
    from dbc.secoc import KeyFileError

    codec, _ = load_rig_codec(args.dbc)
    nodes = secured_senders(codec)
    try:
        new_key_file(args.file, nodes)
    except FileExistsError:
        raise KeyFileError(f"{args.file} exists: a key file is never overwritten") from None
    except OSError as exc:
        raise KeyFileError(f"{args.file}: {exc.strerror or exc}") from None
    print(f"wrote {args.file}: keys for {', '.join(nodes)} and XCP's seed & key (mode 0600)")
    return 0
