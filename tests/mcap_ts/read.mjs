// Read a session log with the TypeScript MCAP reader (@mcap/core): once as a stream with every CRC
// checked, once through its index; print one JSON line of counts for tests/test_mcap_ts_reader.py.
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import * as zstd from "@foxglove/wasm-zstd";
import fs from "node:fs";

await zstd.isLoaded;
const decompressHandlers = { zstd: (buf, size) => zstd.decompress(buf, Number(size)) };
const data = fs.readFileSync(process.argv[2]);

const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(new Uint8Array(data));
const records = {};
const streamTopics = {};
const channels = new Map();
for (;;) {
  const r = stream.nextRecord();
  if (!r) break;
  records[r.type] = (records[r.type] || 0) + 1;
  if (r.type === "Channel") channels.set(r.id, r.topic);
  if (r.type === "Message") {
    const t = channels.get(r.channelId);
    streamTopics[t] = (streamTopics[t] || 0) + 1;
  }
}

const readable = {
  size: async () => BigInt(data.length),
  read: async (offset, length) => new Uint8Array(data.subarray(Number(offset), Number(offset + length))),
};
const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
const indexedTopics = {};
for await (const msg of indexed.readMessages()) {
  const t = indexed.channelsById.get(msg.channelId).topic;
  indexedTopics[t] = (indexedTopics[t] || 0) + 1;
}
console.log(JSON.stringify({
  done: stream.done(), records, streamTopics, indexedTopics,
  chunks: indexed.chunkIndexes.length,
  metadata: indexed.metadataIndexes.map((m) => m.name),
}));
