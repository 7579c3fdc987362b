"""Acceptance filters: the ids a node reads, as python-can filters.

Each node opens its bus with the DBC's receive list of that node (``receive_ids``) as
exact-match filters (``node_filters``), which SocketCAN applies in the kernel and other
interfaces in their driver or in python-can; the recorder and tools keep the user's
``--filter`` only. ``passes_filters`` reads a filter list as the kernel does, so the
recorder can tell a frame the user filtered out from one it lost.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

CAN_INV_FILTER = 0x20000000   # linux/can.h: a filter that passes what does not match (``ID~MASK``)
STD_MASK = 0x7FF              # an 11-bit identifier, all of it


def _passes(fid: int, f: dict[str, Any]) -> bool:
    """Whether a classic frame with id ``fid`` passes one python-can filter (the kernel's reading)."""
    can_id, mask = int(f["can_id"]), int(f["can_mask"])
    if f.get("extended") is True:
        return False
    hit = ((can_id ^ fid) & mask & 0x1FFFFFFF) == 0
    return hit != bool(can_id & CAN_INV_FILTER)


def receive_ids(codec, nodes: Iterable[str]) -> set[int]:
    """The DBC's receive list of ``nodes``: the ids of every message one of whose signals one of
    them receives, and that none of them sends (``codec``: a dbc.codec Codec, its cantools db)."""
    nodes = set(nodes)
    return {m.frame_id for m in codec.db.messages
            if not nodes & set(m.senders) and any(nodes & set(s.receivers) for s in m.signals)}


def passes_filters(fid: int, filters: list[dict[str, Any]] | None) -> bool:
    """Whether a classic frame with id ``fid`` gets through ``filters`` (none: everything does)."""
    return not filters or any(_passes(fid, f) for f in filters)


def node_filters(consumes: Iterable[int], user: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """The acceptance filters of a node that reads exactly ``consumes`` (11-bit ids), each an exact
    match on a classic frame; with the user's ``--filter`` both apply: of the node's ids those the
    user's filters pass (an id the user filtered out stays out). Never empty: a node whose every id
    was filtered away gets one filter no frame matches rather than none (python-can's "everything")."""
    ids = sorted({int(i) for i in consumes})
    if user:
        ids = [i for i in ids if passes_filters(i, user)]
    if not ids:
        return [{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}]  # only extended id 0: nothing of the matrix
    return [{"can_id": i, "can_mask": STD_MASK, "extended": False} for i in ids]
