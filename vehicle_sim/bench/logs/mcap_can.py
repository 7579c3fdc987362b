"""python-can plugins for ``.mcap``: ``python -m can.logger -f x.mcap`` and ``python -m can.player x.mcap``.

Registered in pyproject.toml under the entry-point groups
``can.io.message_writer`` and ``can.io.message_reader`` (key ``.mcap``). The
writer decodes with the rig's DBC, so such logs carry the per-message
channels too; the reader yields the raw frames and warns on stderr when the
file was truncated (its writer killed), after yielding everything readable.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from typing import Any

import can
from can.io.generic import MessageReader, MessageWriter

from vehicle_sim.bench.logs.mcap_reader import LogError, ReadReport, iter_frames
from vehicle_sim.bench.logs.mcap_writer import McapLog


def _path(file: Any):
    """A path, or the name of an open file object (python-can passes either)."""
    return file if isinstance(file, (str, os.PathLike)) else file.name


class McapWriter(MessageWriter):
    def __init__(self, file: Any, **kwargs: Any) -> None:
        path = _path(file)
        self._log = McapLog(path, metadata={"writer": "python-can McapWriter"})

    def on_message_received(self, msg: can.Message) -> None:
        self._log.on_message(msg)

    def stop(self) -> None:
        self._log.close()
        if self._log.failed:
            print(f"mcap: {self._log.failed}", file=sys.stderr)


class McapReader(MessageReader):
    def __init__(self, file: Any, **kwargs: Any) -> None:
        self.path = _path(file)
        self.report = ReadReport()

    def __iter__(self) -> Iterator[can.Message]:
        """The raw frames; a file that is not an MCAP log is one line on stderr and exit 2 (python-can's
        player has no handler of its own), a message that is no frame is skipped and counted."""
        try:
            for t, fid, data, d in iter_frames(self.path, self.report):
                # parse_frame checked id, data and dlc; the flags are truth values (a payload over 8 bytes is FD).
                yield can.Message(timestamp=t / 1e9, arbitration_id=fid, data=data,
                                  is_extended_id=bool(d.get("is_extended")),
                                  is_error_frame=bool(d.get("is_error")),
                                  is_fd=bool(d.get("is_fd")) or len(data) > 8, is_remote_frame=bool(d.get("is_rtr")),
                                  dlc=d.get("dlc"))
        except LogError as exc:
            print(f"mcap: error: {exc}", file=sys.stderr)
            raise SystemExit(exc.code) from None
        if self.report.rejected:
            print(f"mcap: {self.path}: {self.report.rejected_text()}", file=sys.stderr)
        if self.report.truncated:
            print(f"mcap: {self.path} is truncated {self.report.where}; replayed what was readable", file=sys.stderr)

    def stop(self) -> None:
        pass
