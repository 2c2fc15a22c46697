// Independent reader of bifrost recordings: @mcap/core's streaming reader (the library
// Foxglove itself uses). Reads the whole file, stops quietly where a crash cut it off,
// and prints one JSON object: messages (topic, sequence, logTime, publishTime, size,
// sha1), metadata, whether the footer was reached and how many bytes were left unparsed.
// Usage: node tests/js/read_mcap.cjs FILE
"use strict";
const fs = require("fs");
const crypto = require("crypto");
const { McapStreamReader } = require("@mcap/core");

const path = process.argv[2];
const data = fs.readFileSync(path);
const reader = new McapStreamReader({ validateCrcs: true });
reader.append(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
const channels = new Map();
const out = { messages: [], metadata: [], schemas: [], done: false, bytesRemaining: 0, error: null };
try {
  for (let rec; (rec = reader.nextRecord()); ) {
    if (rec.type === "Channel") channels.set(rec.id, rec);
    else if (rec.type === "Schema") out.schemas.push({ id: rec.id, name: rec.name, encoding: rec.encoding });
    else if (rec.type === "Metadata") out.metadata.push({ name: rec.name, metadata: Object.fromEntries(rec.metadata) });
    else if (rec.type === "Message") {
      const ch = channels.get(rec.channelId);
      out.messages.push({
        topic: ch ? ch.topic : null,
        encoding: ch ? ch.messageEncoding : null,
        sequence: rec.sequence,
        logTime: rec.logTime.toString(),
        publishTime: rec.publishTime.toString(),
        size: rec.data.byteLength,
        sha1: crypto.createHash("sha1").update(rec.data).digest("hex"),
      });
    }
  }
} catch (e) {
  out.error = String(e);
}
out.done = reader.done();
out.bytesRemaining = reader.bytesRemaining();
process.stdout.write(JSON.stringify(out));
