// A client of tvc's live view, speaking the Foxglove WebSocket protocol through @foxglove/ws-protocol's
// FoxgloveClient over `ws` (subprotocol foxglove.sdk.v1, the same protocol as foxglove.websocket.v1 under
// the name foxglove-sdk accepts).
//   node live_client.mjs watch URL SECONDS WARMUP_S
//     subscribes to every advertised channel, ignores WARMUP_S, then for SECONDS counts messages per topic,
//     validates each against its advertised schema (ajv) and foxglove.* ones against @foxglove/schemas;
//     prints the server info, the channels (with Studio's field-list problems of their schemas), rates
//     (from the receive count and from the messages' log times) and the last /tvc/state.
//   node live_client.mjs count URL SECONDS
//     subscribes to every channel and counts what arrives, decoding nothing (the benchmark's clients).
//   node live_client.mjs slow URL SECONDS WARMUP_S
//     samples /tvc/state (loop and io counters) once a second, WARMUP_S alone, then SECONDS while a
//     second connection subscribes to every channel and never reads again (its socket paused).
import { errorText, fieldListProblems, makeAjv, officialSchema, print, require } from "./common.mjs";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const SUBPROTOCOL = "foxglove.sdk.v1";
const [mode, url, secondsArg, warmupArg] = process.argv.slice(2);
const seconds = Number(secondsArg);
const warmupS = Number(warmupArg ?? 0);
const decoder = new TextDecoder();

function connect(onChannels, onMessage) {
  const client = new FoxgloveClient({ ws: new WebSocket(url, [SUBPROTOCOL]) });
  const state = { serverInfo: null, channels: new Map(), subs: new Map(), error: null, closed: false };
  client.on("serverInfo", (info) => (state.serverInfo = info));
  client.on("error", (err) => (state.error = String(err?.message ?? err)));
  client.on("close", () => (state.closed = true));
  client.on("advertise", (channels) => {
    for (const ch of channels) state.channels.set(ch.id, ch);
    for (const ch of onChannels(channels)) state.subs.set(client.subscribe(ch.id), ch);
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    const ch = state.subs.get(subscriptionId);
    if (ch) onMessage(ch, timestamp, new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  });
  return { client, state };
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function watch() {
  const ajv = makeAjv();
  const perTopic = {};
  let counting = false;
  let lastState = null;
  const { client, state } = connect(
    (channels) => {
      for (const ch of channels) {
        const entry = (perTopic[ch.topic] = {
          id: ch.id,
          encoding: ch.encoding,
          schemaName: ch.schemaName,
          schemaEncoding: ch.schemaEncoding,
          schema: null,
          fieldListProblems: [],
          official: null,
          received: 0,
          invalid: 0,
          officialInvalid: 0,
          errors: [],
          firstLogTime: null,
          lastLogTime: null,
        });
        try {
          entry.schema = JSON.parse(ch.schema);
          entry.fieldListProblems = fieldListProblems(entry.schema);
          entry.validate = ajv.compile(entry.schema);
        } catch (err) {
          entry.errors.push(`schema: ${err.message}`);
        }
        if (ch.schemaName.startsWith("foxglove.")) {
          const official = officialSchema(ch.schemaName);
          entry.official = official ? official.title : `no official schema named ${ch.schemaName}`;
          if (official) entry.validateOfficial = ajv.compile(official);
        }
      }
      return channels;
    },
    (ch, timestamp, bytes) => {
      if (!counting) return;
      const entry = perTopic[ch.topic];
      entry.received += 1;
      entry.firstLogTime ??= timestamp;
      entry.lastLogTime = timestamp;
      let value;
      try {
        value = JSON.parse(decoder.decode(bytes));
      } catch (err) {
        entry.invalid += 1;
        entry.errors.push(`not JSON: ${err.message}`);
        return;
      }
      if (entry.validate && !entry.validate(value)) {
        entry.invalid += 1;
        if (entry.errors.length < 5) entry.errors.push(...errorText(entry.validate.errors, 2));
      }
      if (entry.validateOfficial && !entry.validateOfficial(value)) {
        entry.officialInvalid += 1;
        if (entry.errors.length < 5) entry.errors.push(...errorText(entry.validateOfficial.errors, 2));
      }
      if (ch.topic === "/tvc/state") lastState = value;
    },
  );
  await sleep(warmupS * 1000);
  counting = true;
  const t0 = performance.now();
  await sleep(seconds * 1000);
  counting = false;
  const elapsedS = (performance.now() - t0) / 1000;
  client.close();
  for (const entry of Object.values(perTopic)) {
    const [first, last] = [entry.firstLogTime, entry.lastLogTime];
    entry.firstLogTime = first === null ? null : String(first); // ns: more digits than a double holds
    entry.lastLogTime = last === null ? null : String(last);
    delete entry.validate;
    delete entry.validateOfficial;
    entry.rateHz = entry.received / elapsedS;
    entry.logTimeRateHz =
      entry.received > 1 ? ((entry.received - 1) * 1e9) / Number(last - first) : null;
  }
  print({ serverInfo: state.serverInfo, error: state.error, elapsedS, channels: perTopic, lastState });
}

async function slow() {
  // a monitor samples /tvc/state (loop and io counters) once a second: WARMUP_S without, then SECONDS
  // with a slow client that subscribes to everything and stops reading (its socket paused)
  const samples = [];
  let latest = null;
  const { client } = connect(
    (channels) => channels.filter((ch) => ch.topic === "/tvc/state"),
    (_ch, _t, bytes) => (latest = JSON.parse(decoder.decode(bytes))),
  );
  let slowSubscribed = 0;
  let ws = null;
  const t0 = performance.now();
  while ((performance.now() - t0) / 1000 < warmupS + seconds) {
    await sleep(1000);
    const t = (performance.now() - t0) / 1000;
    if (latest) {
      samples.push({
        t_s: t,
        slow: ws !== null,
        ticks: latest.loop?.ticks,
        late_ticks: latest.loop?.late_ticks,
        foxglove: latest.io?.foxglove ?? null,
        dropped: latest.telemetry?.dropped ?? null,
      });
    }
    if (ws === null && t >= warmupS) {
      ws = new WebSocket(url, [SUBPROTOCOL]);
      ws.on("message", (data, isBinary) => {
        if (isBinary) return;
        const msg = JSON.parse(data.toString());
        if (msg.op !== "advertise") return;
        const subscriptions = msg.channels.map((ch, i) => ({ id: 100 + i, channelId: ch.id }));
        ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
        slowSubscribed = subscriptions.length;
        ws.pause();
      });
    }
  }
  client.close();
  ws?.terminate();
  print({ slowSubscribed, samples });
}

async function count() {
  // reads everything, counts per topic, decodes nothing: a client costing this machine little CPU
  const perTopic = {};
  const { client, state } = connect(
    (channels) => channels,
    (ch) => (perTopic[ch.topic] = (perTopic[ch.topic] ?? 0) + 1),
  );
  await sleep(seconds * 1000);
  client.close();
  print({ error: state.error, channels: Object.fromEntries(Object.entries(perTopic).map(([t, n]) => [t, { received: n }])) });
}

if (mode === "watch") await watch();
else if (mode === "count") await count();
else if (mode === "slow") await slow();
else throw new Error(`unknown mode ${mode}: watch or slow`);
