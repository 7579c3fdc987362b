// node read_mcap.mjs PATH: read an MCAP log the way the Foxglove app does, through
// @mcap/core's McapIndexedReader (summary -> chunk indexes -> message indexes), and print
// one JSON object describing what it read. If the reader throws, the error message goes
// to stderr and the exit status is 1 (tests/bench/test_foxglove_reader.py).
import { createHash } from "node:crypto";
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

async function main(path) {
  const handle = await open(path);
  try {
    const decompressHandlers = await loadDecompressHandlers();
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    const topics = {};
    let first = null;
    let last = null;
    let messages = 0;
    for await (const m of reader.readMessages()) {   // the indexed path: every chunk via its message indexes
      const topic = reader.channelsById.get(m.channelId)?.topic ?? `?${m.channelId}`;
      topics[topic] = (topics[topic] ?? 0) + 1;
      if (first === null || m.logTime < first) first = m.logTime;
      if (last === null || m.logTime > last) last = m.logTime;
      messages += 1;
    }
    const attachments = [];
    for await (const a of reader.readAttachments()) {
      attachments.push({
        name: a.name,
        media_type: a.mediaType,
        bytes: a.data.byteLength,
        sha256: createHash("sha256").update(a.data).digest("hex"),
      });
    }
    let metadata = null;
    for await (const md of reader.readMetadata({ name: "opener" })) {
      metadata = Object.fromEntries(md.metadata);
    }
    const channels = {};
    for (const ch of reader.channelsById.values()) {
      const schema = reader.schemasById.get(ch.schemaId);
      channels[ch.topic] = {
        message_encoding: ch.messageEncoding,
        schema_name: schema?.name ?? null,
        schema_encoding: schema?.encoding ?? null,
      };
    }
    const out = {
      messages,
      topics,
      first_log_time: first === null ? null : first.toString(),
      last_log_time: last === null ? null : last.toString(),
      chunk_indexes: reader.chunkIndexes.length,
      chunk_indexes_with_message_indexes: reader.chunkIndexes.map((c) => c.messageIndexOffsets.size > 0),
      attachment_indexes: reader.attachmentIndexes.map((a) => a.name),
      attachments,
      metadata_indexes: reader.metadataIndexes.map((m) => m.name),
      metadata,
      channels,
      statistics: reader.statistics
        ? {
            message_count: reader.statistics.messageCount.toString(),
            message_start_time: reader.statistics.messageStartTime.toString(),
            message_end_time: reader.statistics.messageEndTime.toString(),
          }
        : null,
    };
    process.stdout.write(JSON.stringify(out) + "\n");
  } finally {
    await handle.close();
  }
}

if (process.argv.length !== 3) {
  process.stderr.write("usage: node read_mcap.mjs PATH\n");
  process.exit(2);
}
main(process.argv[2]).catch((err) => {
  process.stderr.write(`${err instanceof Error ? err.message : String(err)}\n`);
  process.exit(1);
});
