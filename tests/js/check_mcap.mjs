// Reads an MCAP file with @mcap/core, the reader Foxglove Studio uses, and checks every message.
//   node check_mcap.mjs FILE
// Prints one JSON object:
//   indexed: McapIndexedReader through the summary and index (null fields and `error` when the file
//            has no footer, as a killed file has none): statistics, chunk count, messages per topic;
//   streamed: McapStreamReader over the bytes: records per opcode, messages per topic, whether it
//            reached the end magic (`complete`), bytes left unparsed;
//   channels: per topic the schema name and encodings, the messages validated with ajv against the
//            embedded JSON schema and (foxglove.* names) the official schema of @foxglove/schemas,
//            invalid counts and the first errors, and Studio's field-list problems of the schema.
import { open, readFile } from "node:fs/promises";
import { errorText, fieldListProblems, makeAjv, officialSchema, print, require } from "./common.mjs";

const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const { loadDecompressHandlers } = require("@mcap/support");

const file = process.argv[2];
const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();

async function indexedRead() {
  const handle = await open(file, "r");
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, size) => {
      const buf = new Uint8Array(Number(size));
      const { bytesRead } = await handle.read(buf, 0, Number(size), Number(offset));
      return buf.subarray(0, bytesRead);
    },
  };
  try {
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const topicOf = new Map([...reader.channelsById].map(([id, ch]) => [id, ch.topic]));
    const perTopic = {};
    let count = 0;
    let previous = -1n;
    let outOfOrder = 0;
    for await (const msg of reader.readMessages()) {
      const topic = topicOf.get(msg.channelId);
      perTopic[topic] = (perTopic[topic] ?? 0) + 1;
      count += 1;
      if (msg.logTime < previous) outOfOrder += 1;
      previous = msg.logTime;
    }
    const st = reader.statistics;
    return {
      error: null,
      statistics: st && {
        messageCount: st.messageCount,
        schemaCount: st.schemaCount,
        channelCount: st.channelCount,
        chunkCount: st.chunkCount,
        metadataCount: st.metadataCount,
        messageStartTime: st.messageStartTime,
        messageEndTime: st.messageEndTime,
        channelMessageCounts: Object.fromEntries(
          [...st.channelMessageCounts].map(([id, n]) => [topicOf.get(id), n]),
        ),
      },
      chunkIndexes: reader.chunkIndexes.length,
      metadataIndexes: reader.metadataIndexes.length,
      messages: count,
      perTopic,
      outOfOrder,
      library: reader.header.library,
    };
  } catch (err) {
    return { error: String(err?.message ?? err) };
  } finally {
    await handle.close();
  }
}

function streamedRead(bytes) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true, includeChunks: true });
  const records = {};
  const schemas = new Map();
  const channels = new Map();
  const messages = [];
  let error = null;
  reader.append(bytes);
  try {
    for (let rec; (rec = reader.nextRecord()); ) {
      records[rec.type] = (records[rec.type] ?? 0) + 1;
      if (rec.type === "Schema") schemas.set(rec.id, rec);
      else if (rec.type === "Channel") channels.set(rec.id, rec);
      else if (rec.type === "Message") messages.push(rec);
    }
  } catch (err) {
    error = String(err?.message ?? err);
  }
  return { records, schemas, channels, messages, error, complete: reader.done(), bytesRemaining: reader.bytesRemaining() };
}

const bytes = new Uint8Array(await readFile(file));
const indexed = await indexedRead();
const stream = streamedRead(bytes);
const ajv = makeAjv();
const perChannel = {};
for (const ch of stream.channels.values()) {
  const schema = stream.schemas.get(ch.schemaId);
  const entry = {
    topic: ch.topic,
    messageEncoding: ch.messageEncoding,
    schemaName: schema?.name ?? null,
    schemaEncoding: schema?.encoding ?? null,
    messages: 0,
    invalid: 0,
    errors: [],
    official: null,
    officialInvalid: 0,
    officialErrors: [],
    fieldListProblems: [],
    unparsable: 0,
  };
  let validate = null;
  let validateOfficial = null;
  if (schema && schema.encoding === "jsonschema") {
    const parsed = JSON.parse(decoder.decode(schema.data));
    entry.fieldListProblems = fieldListProblems(parsed);
    try {
      validate = ajv.compile(parsed);
    } catch (err) {
      entry.errors.push(`schema does not compile: ${err.message}`);
    }
    const official = officialSchema(schema.name);
    if (schema.name.startsWith("foxglove.")) {
      entry.official = official ? official.title : `no official schema named ${schema.name}`;
      if (official) validateOfficial = ajv.compile(official);
    }
  } else {
    entry.errors.push(`schema encoding ${schema?.encoding} is not jsonschema`);
  }
  perChannel[ch.id] = { entry, validate, validateOfficial };
}
const times = [];
for (const msg of stream.messages) {
  const c = perChannel[msg.channelId];
  if (!c) continue;
  const { entry, validate, validateOfficial } = c;
  entry.messages += 1;
  times.push(msg.logTime);
  let value;
  try {
    value = JSON.parse(decoder.decode(msg.data));
  } catch (err) {
    entry.unparsable += 1;
    continue;
  }
  if (validate && !validate(value)) {
    entry.invalid += 1;
    if (entry.errors.length < 5) entry.errors.push(...errorText(validate.errors, 5 - entry.errors.length));
  }
  if (validateOfficial && !validateOfficial(value)) {
    entry.officialInvalid += 1;
    if (entry.officialErrors.length < 5) entry.officialErrors.push(...errorText(validateOfficial.errors, 5 - entry.officialErrors.length));
  }
}
const channels = Object.fromEntries(Object.values(perChannel).map(({ entry }) => [entry.topic, entry]));
print({
  file,
  size: bytes.length,
  indexed,
  streamed: {
    error: stream.error,
    complete: stream.complete,
    bytesRemaining: stream.bytesRemaining,
    records: stream.records,
    messages: stream.messages.length,
    perTopic: Object.fromEntries(Object.values(channels).map((c) => [c.topic, c.messages])),
    messageStartTime: times.length ? times.reduce((a, b) => (b < a ? b : a)) : null,
    messageEndTime: times.length ? times.reduce((a, b) => (b > a ? b : a)) : null,
  },
  channels,
});
