// Read an MCAP file with @mcap/core (a reader Telescale did not write) and print, as JSON, the
// message count per topic, how many JSON messages parsed, and the metadata.
//
//     node tests/interop/read_mcap.mjs FILE.mcap
//
// A complete file is read through its index (McapIndexedReader); one without a valid footer (a
// killed recorder) is read from the start with the stream reader up to the first damage, which is
// how @mcap/core salvages a truncated file. Exit code 0 whenever the file could be opened.
import { open, readFile } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const textDecoder = new TextDecoder();

function newSummary(reader) {
  return { reader, complete: false, error: null, counts: {}, messages: 0, json_ok: 0, json_failed: 0, metadata: {} };
}

function addMessage(summary, channel, message) {
  summary.messages += 1;
  summary.counts[channel.topic] = (summary.counts[channel.topic] ?? 0) + 1;
  if (channel.messageEncoding === "json") {
    try {
      JSON.parse(textDecoder.decode(message.data));
      summary.json_ok += 1;
    } catch {
      summary.json_failed += 1;
    }
  }
}

async function readIndexed(path, decompressHandlers) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(handle), decompressHandlers });
    const summary = newSummary("indexed");
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      addMessage(summary, reader.channelsById.get(message.channelId), message);
    }
    for await (const record of reader.readMetadata()) {
      summary.metadata[record.name] = Object.fromEntries(record.metadata);
    }
    summary.complete = true;
    return summary;
  } finally {
    await handle.close();
  }
}

async function readStream(path, decompressHandlers, why) {
  const summary = newSummary("stream");
  summary.error = why;
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(await readFile(path));
  const channels = new Map();
  try {
    for (let record; (record = reader.nextRecord()); ) {
      if (record.type === "Channel") channels.set(record.id, record);
      else if (record.type === "Message") addMessage(summary, channels.get(record.channelId), record);
      else if (record.type === "Metadata") summary.metadata[record.name] = Object.fromEntries(record.metadata);
      else if (record.type === "Footer") summary.complete = true;
    }
  } catch (error) {
    summary.error = `${why}; stream stopped: ${error.message}`;
  }
  return summary;
}

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_mcap.mjs FILE.mcap");
  process.exit(2);
}
const decompressHandlers = await loadDecompressHandlers();
let summary;
try {
  summary = await readIndexed(path, decompressHandlers);
} catch (error) {
  summary = await readStream(path, decompressHandlers, `indexed read failed: ${error.message}`);
}
console.log(JSON.stringify(summary));
