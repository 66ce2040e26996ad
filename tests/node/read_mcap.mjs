// Read an MCAP file with Foxglove's own TypeScript reader (@mcap/core), as Foxglove Studio does:
// the indexed reader (summary, chunk indexes), zstd/lz4 chunks via Foxglove's wasm decompressors,
// CRCs checked by the library. Prints a JSON summary: channels, schema names, counts, time range.
import { McapIndexedReader } from "@mcap/core";
import zstd from "@foxglove/wasm-zstd";
import lz4 from "@foxglove/wasm-lz4";
import { open } from "node:fs/promises";

const path = process.argv[2];
await zstd.isLoaded;
await lz4.isLoaded;
const fh = await open(path, "r");
const size = BigInt((await fh.stat()).size);
const readable = {
  size: async () => size,
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await fh.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: {
    zstd: (data, size) => zstd.decompress(data, Number(size)),
    lz4: (data, size) => lz4.decompress(data, Number(size)),
  },
});
const channels = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[id] = { topic: ch.topic, encoding: ch.messageEncoding, schema: schema?.name, schemaEncoding: schema?.encoding, count: 0 };
}
let first = null, last = null, bad = 0;
const dec = new TextDecoder();
for await (const msg of reader.readMessages()) {
  const c = channels[msg.channelId];
  c.count += 1;
  if (c.encoding === "json") { try { JSON.parse(dec.decode(msg.data)); } catch { bad += 1; } }
  if (first === null || msg.logTime < first) first = msg.logTime;
  if (last === null || msg.logTime > last) last = msg.logTime;
}
await fh.close();
process.stdout.write(JSON.stringify({
  profile: reader.header.profile, library: reader.header.library,
  channels: Object.values(channels), bad_json: bad,
  first_log_time_ns: String(first), last_log_time_ns: String(last),
  attachments: reader.attachmentIndexes.map((a) => a.name),
  metadata: reader.metadataIndexes.map((m) => m.name),
}));
