"""The recorder's fast path into the ``mcap`` library's writer: ``message_adder``.

Why it exists: ``Writer.add_message`` costs about 30 us of the recorder's 85 us
a frame, which in the embedded rig the control thread waits for (one GIL);
``message_adder`` writes the same Message records with one ``struct.pack``
each, straight into the writer's open chunk (docs/rig.md has the figures).

Why it is a module of its own: it reaches into the writer's private state
(the name-mangled ``_Writer__statistics``, ``_Writer__chunk_builder``,
``_Writer__finalize_chunk``, ``_Writer__chunk_size`` and the chunk builder's
buffer) and writes MCAP's Message record itself (``_MESSAGE_HEAD``), so it
depends on how ``mcap`` lays out its writer, not on its API. That is why
``mcap`` is pinned below its next major in pyproject.toml (``mcap>=1.1,<2``).
tests/bench/test_mcap_writer.py checks that the file is the one
``add_message`` writes, byte for byte; an mcap whose writer is laid out
otherwise gets ``add_message`` itself.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, cast

from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # MCAP Message record: opcode, length, channel, sequence, log/publish time
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def message_adder(w: Writer) -> Callable[[int, int, bytes, int, int], None]:
    """``add(channel_id, log_time, data, publish_time, sequence)``: ``Writer.add_message``, made
    cheap. The mcap writer builds a Message dataclass per message and writes it field by field
    through its RecordBuilder (six struct.pack calls and a seek back for the length): about
    30 us of the recorder's 85 us a frame (two messages each), which in the embedded rig the
    control thread waits for (one GIL). This writes the same record with one pack into the
    writer's open chunk, with the same statistics and message index entries - the same file
    byte for byte (tests/bench/test_mcap_writer.py) - and falls back to ``add_message`` on an
    mcap whose writer is laid out otherwise, or one that does not chunk."""
    inner = cast(Any, w)  # the writer's private (name-mangled) state: mcap's types do not declare it
    try:
        stats = inner._Writer__statistics
        chunk = inner._Writer__chunk_builder
        finalize = inner._Writer__finalize_chunk
        chunk_size = inner._Writer__chunk_size
        _ = (chunk.record_writer._buffer.tell, stats.channel_message_counts, chunk.message_indices, chunk.num_messages)
    except AttributeError:
        chunk = None
    if chunk is None:
        def add_public(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
            w.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        return add_public
    head = _MESSAGE_HEAD.pack
    counts, indices = stats.channel_message_counts, chunk.message_indices

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buf = chunk.record_writer._buffer   # a new one after each chunk
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(head(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > chunk_size:   # the writer's own test (__maybe_finalize_chunk), without its two calls
            finalize()
    return add
