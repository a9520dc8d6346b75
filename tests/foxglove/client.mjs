// A Foxglove WebSocket client built from the protocol's reference client
// (@foxglove/ws-protocol) and a generic protobuf decoder (protobufjs): it
// knows nothing of tether but a topic name, and decodes every message from
// the schema the server advertises.
//
//   node client.mjs --url ws://127.0.0.1:8765 [--min-states 100]
//        [--speed-min 2 --speed-max 5.5] [--timeout-s 60] [--until-close]
//
// It prints one `channel` line per advertised channel, then one `summary`
// line of JSON, and exits 0 only if the checks held. With --until-close it
// keeps reading until the server closes (for a run's whole length).

import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const args = new Map();
for (let i = 2; i < process.argv.length; i++) {
  const key = process.argv[i].replace(/^--/, "");
  const next = process.argv[i + 1];
  if (next === undefined || next.startsWith("--")) {
    args.set(key, true);
  } else {
    args.set(key, next);
    i++;
  }
}
const url = args.get("url") ?? "ws://127.0.0.1:8765";
const minStates = Number(args.get("min-states") ?? 100);
const speedMin = Number(args.get("speed-min") ?? 2.0);
const speedMax = Number(args.get("speed-max") ?? 5.5);
const timeoutS = Number(args.get("timeout-s") ?? 60);
const untilClose = args.has("until-close");
// One sample's motion past the envelope is where a trial ends.
const margin = 0.05;

const channels = new Map();
const types = new Map();
const counts = {};
const problems = [];
let states = 0;
let lastSample = -1;
// The largest step between consecutive states' samples: more than the
// decimation means the server dropped messages for this client.
let maxStateGap = 0;
let lastTime = new Map();
let speedRange = [Infinity, -Infinity];
let lastStats = null;
let poses = 0;
let logs = 0;
let finished = false;

function decoderFor(channel) {
  if (channel.encoding !== "protobuf" || channel.schemaEncoding !== "protobuf") {
    return null;
  }
  const bytes = Buffer.from(channel.schema, "base64");
  const set = descriptor.FileDescriptorSet.decode(bytes);
  const root = protobuf.Root.fromDescriptor(set);
  return root.lookupType(channel.schemaName);
}

function finish(code) {
  if (finished) return;
  finished = true;
  const summary = {
    url,
    channels: [...channels.values()].map((c) => ({
      topic: c.topic,
      schemaName: c.schemaName,
      encoding: c.encoding,
      schemaEncoding: c.schemaEncoding,
    })),
    counts,
    states,
    lastSample,
    maxStateGap,
    speedRange,
    poses,
    logs,
    lastStats,
    problems: problems.slice(0, 20),
  };
  if (states < minStates) {
    summary.problems.push(`only ${states} states decoded, wanted ${minStates}`);
    code = 1;
  }
  if (problems.length > 0) code = 1;
  console.log("summary " + JSON.stringify(summary));
  process.exit(code);
}

function onState(s) {
  states++;
  if (lastSample >= 0) maxStateGap = Math.max(maxStateGap, s.sample - lastSample);
  if (!(s.sample > lastSample)) {
    problems.push(`sample ${s.sample} after ${lastSample}: not increasing`);
  }
  lastSample = s.sample;
  const previous = lastTime.get(s.trial);
  if (previous !== undefined && !(s.time_s > previous)) {
    problems.push(`trial ${s.trial}: time ${s.time_s} s after ${previous} s`);
  }
  lastTime.set(s.trial, s.time_s);
  const speed = s.speed_m_per_s;
  speedRange = [Math.min(speedRange[0], speed), Math.max(speedRange[1], speed)];
  if (!(speed >= speedMin - margin && speed <= speedMax + margin)) {
    problems.push(`sample ${s.sample}: U ${speed} m/s outside ${speedMin}..${speedMax}`);
  }
  for (const v of [s.u_m_per_s, s.w_m_per_s, s.q_rad_per_s, s.theta_rad, s.alpha_rad]) {
    if (!Number.isFinite(v)) problems.push(`sample ${s.sample}: a non-finite state`);
  }
  if (states >= minStates && !untilClose) finish(0);
}

// The SDK's servers name the same v1 protocol `foxglove.sdk.v1` and refuse
// the older name; the reference client takes any compatible subprotocol
// its socket offers, so both names are offered.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subscriptions = new Map();

client.on("error", (error) => {
  problems.push(`client error: ${error?.message ?? error}`);
  finish(1);
});
client.on("close", () => finish(0));
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    channels.set(channel.id, channel);
    console.log(
      `channel ${channel.topic} ${channel.schemaName} ${channel.encoding} ${channel.schemaEncoding}`,
    );
    try {
      types.set(channel.id, decoderFor(channel));
    } catch (e) {
      problems.push(`${channel.topic}: its schema does not load: ${e.message}`);
      continue;
    }
    subscriptions.set(client.subscribe(channel.id), channel);
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const channel = subscriptions.get(subscriptionId);
  if (!channel) return;
  const type = types.get(channel.id);
  counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
  if (!type) return;
  let message;
  try {
    const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    message = type.toObject(type.decode(bytes), { longs: Number, enums: String, defaults: true });
  } catch (e) {
    problems.push(`${channel.topic}: does not decode: ${e.message}`);
    return;
  }
  switch (channel.schemaName) {
    case "tether.v1.State":
      onState(message);
      break;
    case "tether.v1.LoopStats":
      lastStats = message;
      break;
    case "foxglove.FrameTransform":
      poses++;
      break;
    case "foxglove.Log":
      logs++;
      break;
  }
});

setTimeout(() => {
  problems.push(`timed out after ${timeoutS} s`);
  finish(1);
}, timeoutS * 1000);
