"""The key files a node's SecOC runs with (``--keys FILE``), and the development set.

dbc.secoc is the protocol, which takes a ``KeySet`` and knows no file; this module
reads and writes key files as secrets are read and written: a file readable by
group or others is refused (as ssh refuses a private key), a refusal never
quotes key material, a new file is created 0600 and never over an existing one.
``dev_keys.toml`` (beside the DBC) is the published development set: used by
default only on virtual buses (virtual, udp_multicast, vcan*), and said so.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

from dbc.codec import Codec
from dbc.common.tomlfile import check_keys, load_toml
from dbc.secoc import KEY_BYTES, KeyFileError, KeySet, SecOC

DEV_KEYS_PATH = Path(__file__).parent.parent / "dev_keys.toml"


MAX_KEY_FILE_BYTES = 64 << 10
MAX_KEYS = 64


VIRTUAL_INTERFACES = ("virtual", "udp_multicast")


_KEY_LIKE = re.compile(r"[0-9a-fA-F]{16,}")


def _redacted(text: str) -> str:
    """``text`` with anything that could be key material (a run of 16 or more hex digits) cut out:
    a refusal may quote a name or a value of the file, never a key."""
    return _KEY_LIKE.sub("<hex digits withheld>", text)


def _node_label(node: str, known: tuple[str, ...]) -> str:
    if node in known or (node.isidentifier() and len(node) <= 32 and not _KEY_LIKE.search(node)):
        return node
    return "with a name that is not a node (a name and key swapped?)"


def _is_development_file(p: Path) -> bool:
    try:
        return p.resolve() == DEV_KEYS_PATH.resolve()
    except OSError:
        return False


def load_keys(path: str | Path | None = None, virtual: bool = True) -> KeySet:
    """The key set of a key file (None: the development set); KeyFileError in one line, never
    with key material in it. A file readable by group or others is refused (as ssh refuses a
    private key), unless it is the shipped development file and the bus is ``virtual``."""
    try:
        return _load_keys(path, virtual)
    except KeyFileError as exc:
        raise KeyFileError(_redacted(str(exc))) from None


def _load_keys(path: str | Path | None, virtual: bool) -> KeySet:
    p = Path(path) if path is not None else DEV_KEYS_PATH
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read key file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{p}: not a regular file (a key file is read whole)")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077 and not (virtual and _is_development_file(p)):
        raise KeyFileError(f"{p}: mode {mode:04o}: a key file must not be readable by group or others "
                           f"(chmod 600 {p})")
    data = load_toml(p, "key file", KeyFileError, max_bytes=MAX_KEY_FILE_BYTES)
    check_keys(data, ("development", "keys"), "", KeyFileError, str(p))
    dev = data.get("development", False)
    if not isinstance(dev, bool):
        raise KeyFileError(f"{p}: development must be true or false")
    table = data.get("keys")
    if not isinstance(table, dict) or not table:
        raise KeyFileError(f"{p}: expected a [keys] table of NODE = \"32 hex digits\"")
    if len(table) > MAX_KEYS:
        raise KeyFileError(f"{p}: {len(table)} keys, more than {MAX_KEYS}")
    keys = {}
    for node, text in table.items():
        name = _node_label(node, ("SIM", "VEHICLE", "ESP", "EM"))
        if not isinstance(text, str) or len(text) != 2 * KEY_BYTES:
            raise KeyFileError(f"{p}: key {name}: must be {2 * KEY_BYTES} hex digits (an AES-128 key)")
        try:
            keys[node] = bytes.fromhex(text)
        except ValueError:
            raise KeyFileError(f"{p}: key {name}: must be {2 * KEY_BYTES} hex digits (an AES-128 key)") from None
    return KeySet(keys, str(path) if path is not None else "dbc/dev_keys.toml", dev)


def new_key_file(path: str | Path, nodes) -> None:
    """Write a key file of fresh random keys for ``nodes`` (mode 0600; never over an existing file)."""
    text = "# SecOC keys (AES-128), one per sending node: keep this file secret\ndevelopment = false\n\n[keys]\n"
    # XCP: the key of XCP's seed & key (firmware_py/xcp/slave.py), in every key file beside the senders'.
    names = [*nodes, *(["XCP"] if "XCP" not in nodes else [])]
    text += "".join(f'{n} = "{os.urandom(KEY_BYTES).hex()}"\n' for n in names)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def is_virtual_bus(cfg: dict) -> bool:
    """A bus no vehicle is on: python-can's virtual bus, udp_multicast, or a SocketCAN vcan."""
    iface = str(cfg.get("interface", ""))
    return iface in VIRTUAL_INTERFACES or (iface == "socketcan" and str(cfg.get("channel", "")).startswith("vcan"))


def keys_for_bus(path: str | Path | None, cfg: dict | None) -> KeySet:
    """The keys a node runs with: ``--keys FILE``, else the development set where the bus is
    virtual (or there is no bus: the embedded rig); on a real bus without --keys, KeyFileError."""
    if path is None and cfg is not None and not is_virtual_bus(cfg):
        raise KeyFileError(f"{cfg.get('interface')}:{cfg.get('channel')} is not a virtual bus: give the SecOC keys "
                           "with --keys FILE (the development keys are public; make a key file with: "
                           "opener keys new FILE)")
    return load_keys(path, virtual=cfg is None or is_virtual_bus(cfg))


def add_keys_arg(p) -> None:
    p.add_argument("--keys", type=Path, metavar="FILE",
                   help="SecOC key file (default: the development keys, on virtual buses only; docs/security.md)")


def node_secoc(codec: Codec, keys_path, bus_cfg: dict | None, side: str, log) -> tuple[SecOC | None, list[str]]:
    """A node's SecOC for a DBC with authenticated messages (None for one without): the keys of
    ``--keys``, or the development set on a virtual bus; KeyFileError in one line. Also the
    lines that say which keys (or that there are none), for the node to print once its bus is
    open (a node that cannot start says one line only)."""
    if not codec.secured:
        return None, []  # dbc.codec.check_rig's warning says so
    keys = keys_for_bus(keys_path, bus_cfg)
    lines = [f"{side}: SecOC with {keys.describe()}"]
    if keys.development and bus_cfg is not None and not is_virtual_bus(bus_cfg):
        lines.append(f"{side}: warning: running the DEVELOPMENT SecOC keys on {bus_cfg.get('interface')}:"
                     f"{bus_cfg.get('channel')}: they are public")
    return SecOC(codec, keys, "ecu" if side == "ecu" else "plant", log=lambda s: log(f"{side}: {s}")), lines


def secured_senders(codec: Codec) -> tuple[str, ...]:
    """The nodes that send authenticated frames: the keys a key file must hold."""
    out: list[str] = []
    for m in codec.messages:
        if m.secured or m.handshake:
            for s in m.senders:
                if s not in out:
                    out.append(s)
    return tuple(out)


def session_pair(codec: Codec, keys: KeySet | None = None) -> tuple[SecOC, SecOC]:
    """A plant's and an ECU's SecOC with a session set up between them in memory: the
    handshake's three frames handed over directly (tests, the offline benches)."""
    keys = keys or load_keys()
    plant, ecu = SecOC(codec, keys, "plant"), SecOC(codec, keys, "ecu")
    _, request = plant.start()
    ((_, response),) = ecu.on_sync(request)
    ((_, confirm),) = plant.on_sync(response)
    ecu.on_sync(confirm)
    return plant, ecu
