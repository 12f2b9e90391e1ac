// A client of the mapper service written from proto/mapper/v1/mapper.proto alone, the way a
// planner team in another language would: @grpc/grpc-js + @grpc/proto-loader, no generated
// code, no knowledge of the server's Python.
//
//   node contract_client.mjs --address 127.0.0.1:PORT --token TOKEN --max-points N
//
// Runs against a fresh server (nothing ingested yet) and prints one JSON summary on stdout:
// what each call returned, and the query answers, so that the test can compare them with
// the Python client's. Exits non-zero only when the script itself fails (a call that is
// expected to fail is recorded with its status code).

import { createHash } from "node:crypto";
import path from "node:path";
import { fileURLToPath } from "node:url";

import grpc from "@grpc/grpc-js";
import protoLoader from "@grpc/proto-loader";

const here = path.dirname(fileURLToPath(import.meta.url));
const repoProto = path.resolve(here, "..", "..", "proto");
const ownProtos = path.join(here, "protos");

function parseArgs(argv) {
  const args = { address: "127.0.0.1:50051", token: "", maxPoints: 1000000 };
  for (let i = 0; i < argv.length; i += 2) {
    const [key, value] = [argv[i], argv[i + 1]];
    if (key === "--address") args.address = value;
    else if (key === "--token") args.token = value;
    else if (key === "--max-points") args.maxPoints = Number(value);
    else throw new Error(`unknown argument ${key}`);
  }
  return args;
}

const LOAD_OPTIONS = {
  keepCase: true, // field names as in the .proto (max_distance, not maxDistance)
  longs: Number, // uint64 versions and sint64 voxel indices are small
  enums: String, // status names, e.g. INGEST_STATUS_SKIPPED
  defaults: true,
  oneofs: true,
};

function load(file, root) {
  return grpc.loadPackageDefinition(
    protoLoader.loadSync(file, { ...LOAD_OPTIONS, includeDirs: [root] }),
  );
}

// ------------------------------------------------------------------------------- plumbing
function metadata(token) {
  const md = new grpc.Metadata();
  if (token !== null) md.add("authorization", `Bearer ${token}`);
  return md;
}

function deadline(seconds = 20) {
  return new Date(Date.now() + seconds * 1000);
}

function unary(client, method, request, md) {
  return new Promise((resolve) => {
    client[method](request, md, { deadline: deadline() }, (err, response) => {
      if (err) resolve({ ok: false, code: grpc.status[err.code], details: err.details });
      else resolve({ ok: true, response });
    });
  });
}

// Write every request at once (all in flight), collect every response, then the status.
function bidi(client, method, requests, md) {
  return new Promise((resolve) => {
    const call = client[method](md, { deadline: deadline() });
    const responses = [];
    call.on("data", (r) => responses.push(r));
    call.on("error", (err) =>
      resolve({ responses, code: grpc.status[err.code], details: err.details }),
    );
    call.on("end", () => resolve({ responses, code: "OK", details: "" }));
    for (const r of requests) call.write(r);
    call.end();
  });
}

function serverStream(client, method, request, md, { limit = Infinity } = {}) {
  return new Promise((resolve) => {
    const call = client[method](request, md, { deadline: deadline() });
    const messages = [];
    let done = false;
    call.on("data", (m) => {
      messages.push(m);
      if (messages.length >= limit && !done) {
        done = true;
        call.cancel();
        resolve({ messages, code: "OK", details: "" });
      }
    });
    call.on("error", (err) => {
      if (!done) resolve({ messages, code: grpc.status[err.code], details: err.details });
      done = true;
    });
    call.on("end", () => {
      if (!done) resolve({ messages, code: "OK", details: "" });
      done = true;
    });
  });
}

// The few fields of a serialized google.protobuf.FileDescriptorProto that the test checks
// (name = 1, package = 2, message_type = 4, service = 6; each nested name = 1), read with
// the protobuf wire format directly: reflection hands out descriptor bytes.
function readVarint(buf, pos) {
  let value = 0;
  let shift = 0;
  for (;;) {
    const b = buf[pos++];
    value += (b & 0x7f) * 2 ** shift;
    if (b < 0x80) return [value, pos];
    shift += 7;
  }
}

function fields(buf) {
  const out = [];
  let pos = 0;
  while (pos < buf.length) {
    let key;
    [key, pos] = readVarint(buf, pos);
    const number = Math.floor(key / 8);
    const wire = key % 8;
    if (wire === 0) {
      let v;
      [v, pos] = readVarint(buf, pos);
      out.push([number, v]);
    } else if (wire === 1) {
      pos += 8;
    } else if (wire === 5) {
      pos += 4;
    } else if (wire === 2) {
      let len;
      [len, pos] = readVarint(buf, pos);
      out.push([number, buf.subarray(pos, pos + len)]);
      pos += len;
    } else {
      throw new Error(`unsupported wire type ${wire}`);
    }
  }
  return out;
}

function nameOf(buf) {
  const f = fields(buf).find(([n]) => n === 1);
  return f ? f[1].toString("utf8") : "";
}

function describeFile(bytes) {
  const f = fields(Buffer.from(bytes));
  const strings = (n) => f.filter(([k]) => k === n).map(([, v]) => v);
  return {
    name: strings(1).map((v) => v.toString("utf8"))[0] ?? "",
    package: strings(2).map((v) => v.toString("utf8"))[0] ?? "",
    messages: strings(4).map(nameOf),
    services: strings(6).map(nameOf),
  };
}

// ------------------------------------------------------------------------------- payloads
function points(rows) {
  return { xyz: rows.flat() };
}

function sonarImage(stamp) {
  const nRanges = 64;
  const nBeams = 32;
  const intensities = Buffer.alloc(nRanges * nBeams);
  for (let r = 30; r < 33; r++) for (let b = 10; b < 20; b++) intensities[r * nBeams + b] = 200;
  const bearings = Array.from({ length: nBeams }, (_, i) => -1 + (2 * i) / (nBeams - 1));
  return {
    stamp,
    n_ranges: nRanges,
    n_beams: nBeams,
    intensities,
    range_resolution: 0.05,
    bearings,
  };
}

function wall(x, half = 1.0, step = 0.1) {
  const rows = [];
  for (let y = -half; y < half - 1e-9; y += step)
    for (let z = -half; z < half - 1e-9; z += step) rows.push([x, y, z]);
  return rows;
}

const LEVEL = [0, 0, 0, 1];
const pose = (x, y, z) => ({ position: [x, y, z], orientation_xyzw: LEVEL });

// ------------------------------------------------------------------------------------ run
async function main() {
  const args = parseArgs(process.argv.slice(2));
  const mapper = load("mapper/v1/mapper.proto", repoProto).mapper.v1;
  const health = load("grpc/health/v1/health.proto", ownProtos).grpc.health.v1;
  const reflection = {
    v1: load("grpc/reflection/v1/reflection.proto", ownProtos).grpc.reflection.v1,
    v1alpha: load("grpc/reflection/v1alpha/reflection.proto", ownProtos).grpc.reflection
      .v1alpha,
  };
  const creds = grpc.credentials.createInsecure();
  const options = {
    "grpc.max_receive_message_length": 64 * 1024 * 1024,
    "grpc.max_send_message_length": 64 * 1024 * 1024,
  };
  const client = new mapper.MapperService(args.address, creds, options);
  const md = metadata(args.token);
  const out = {};

  // -- health needs no token; MapperService and reflection do
  const healthClient = new health.Health(args.address, creds, options);
  out.health = {};
  for (const service of ["", "mapper.v1.MapperService"]) {
    const r = await unary(healthClient, "Check", { service }, metadata(null));
    out.health[service || "server"] = r.ok ? r.response.status : r.code;
  }
  out.auth = {
    missing: (await unary(client, "GetStats", {}, metadata(null))).code,
    wrong: (await unary(client, "GetStats", {}, metadata(`${args.token}-wrong`))).code,
    malformed: await (async () => {
      const m = new grpc.Metadata();
      m.add("authorization", args.token); // no "Bearer " scheme
      return (await unary(client, "GetStats", {}, m)).code;
    })(),
    reflection_missing: (
      await bidi(
        new reflection.v1.ServerReflection(args.address, creds, options),
        "ServerReflectionInfo",
        [{ list_services: "" }],
        metadata(null),
      )
    ).code,
  };

  // -- reflection, both versions: by file name and by symbol
  out.reflection = {};
  for (const [version, pkg] of Object.entries(reflection)) {
    const stub = new pkg.ServerReflection(args.address, creds, options);
    const r = await bidi(
      stub,
      "ServerReflectionInfo",
      [
        { file_by_filename: "mapper/v1/mapper.proto" },
        { file_containing_symbol: "mapper.v1.MapperService" },
        { file_containing_symbol: "mapper.v1.RaycastResponse" },
        { list_services: "" },
        { file_by_filename: "mapper/service/proto_gen/mapper.proto" },
      ],
      md,
    );
    const files = (resp) =>
      resp.message_response === "file_descriptor_response"
        ? resp.file_descriptor_response.file_descriptor_proto.map(describeFile)
        : [{ error: resp.error_response.error_code }];
    out.reflection[version] = {
      code: r.code,
      by_name: files(r.responses[0]),
      by_symbol: files(r.responses[1]),
      by_message_symbol: files(r.responses[2]),
      services: r.responses[3].list_services_response.service.map((s) => s.name).sort(),
      old_name: files(r.responses[4]),
    };
  }

  // -- the rig, to feed raw samples
  const rig = await unary(client, "GetRig", {}, md);
  out.rig = rig.ok
    ? {
        name: rig.response.name,
        horizontal_mount: rig.response.horizontal.mount,
        vertical_mount: rig.response.vertical.mount,
        pressure_mount: rig.response.pressure.mount,
        water_density: rig.response.pressure.water_density,
        atmospheric_pressure: rig.response.pressure.atmospheric_pressure,
      }
    : { code: rig.code };

  // -- ingest: a pair before any IMU sample (SKIPPED), the IMU, depth, pairs, clouds
  const imu = (stamp) => ({
    stamp,
    angular_velocity: [0, 0, 0],
    linear_acceleration: [0, 0, 9.81],
    orientation_xyzw: LEVEL,
  });
  const ingest = [
    { seq: 0, pair: { horizontal: sonarImage(1.0), vertical: sonarImage(1.0) } },
    { seq: 1, imu: imu(1.05) },
    { seq: 2, depth: { stamp: 1.06, depth: 0.0, pressure: 0 } },
    { seq: 3, pair: { horizontal: sonarImage(1.1), vertical: sonarImage(1.1) } },
    { seq: 4, imu: imu(1.15) },
    { seq: 5, pair: { horizontal: sonarImage(1.2), vertical: sonarImage(1.2) } },
    { seq: 6, imu: imu(1.15) }, // the same stamp again: dropped by navigation
    { seq: 7, cloud: { stamp: 1.3, points_body: points(wall(3.0)), pose: pose(0, 0, 0) } },
    { seq: 8, cloud: { stamp: 1.4, points_body: points(wall(3.0)), pose: pose(0, 0.5, 0) } },
    { seq: 9, cloud: { stamp: 1.5, points_body: { xyz: [1, 2] } } }, // not a multiple of 3
  ];
  const acks = await bidi(client, "Ingest", ingest, md);
  out.ingest = {
    code: acks.code,
    acks: acks.responses.map((a) => ({
      seq: a.seq,
      status: a.status,
      frame_id: a.frame_id,
      n_points: a.n_points,
      map_version: a.map_version,
      error: a.error,
    })),
  };
  const one = await unary(
    client,
    "IntegrateCloud",
    { stamp: 1.6, points_body: points(wall(5.0)), pose: pose(0, 0, 0) },
    md,
  );
  out.integrate_cloud = one.ok ? { status: one.response.status } : { code: one.code };

  // -- every query RPC; the test asks the Python client the same and compares
  const queryPoints = [
    [2.0, 0.0, 0.0],
    [3.0, 0.0, 0.0],
    [2.5, 0.3, -0.2],
    [4.0, 0.1, 0.0],
    [-20.0, 0.0, 0.0],
  ];
  const occ = await unary(client, "QueryOccupancy", { points: points(queryPoints) }, md);
  const dist = await unary(
    client,
    "QueryDistance",
    { points: points(queryPoints), max_distance: 2.0 },
    md,
  );
  const rayOrigins = [
    [0, 0, 0],
    [0, 0.03, 0.02],
    [0, 0, 0],
  ];
  const rayDirections = [
    [1, 0, 0],
    [1, 0.01, 0],
    [-1, 0, 0],
  ];
  const ray = await unary(
    client,
    "Raycast",
    { origins: points(rayOrigins), directions: points(rayDirections), max_range: 10.0 },
    md,
  );
  const box = { box_min: [2.5, -0.5, -0.5], box_max: [3.5, 0.5, 0.5] };
  const grid = await unary(client, "QueryGrid", box, md);
  const stats = await unary(client, "GetStats", {}, md);
  out.queries = {
    points: queryPoints,
    occupancy: { states: occ.response.states, probability: occ.response.probability },
    distance: {
      max_distance: 2.0,
      distance: dist.response.distance,
      gradient: dist.response.gradient,
      nearest: dist.response.nearest,
      map_version: dist.response.map_version,
    },
    raycast: {
      origins: rayOrigins,
      directions: rayDirections,
      max_range: 10.0,
      hit: [...ray.response.hit],
      points: ray.response.points,
      distance: ray.response.distance,
      voxel_index: ray.response.voxel_index,
      resolution: ray.response.resolution,
    },
    grid: {
      ...box,
      shape: [grid.response.nx, grid.response.ny, grid.response.nz],
      states_b64: Buffer.from(grid.response.states).toString("base64"),
      origin: grid.response.origin,
      resolution: grid.response.resolution,
    },
    stats: {
      frames_integrated: stats.response.frames_integrated,
      occupied_voxels: stats.response.occupied_voxels,
      map_version: stats.response.map_version,
      replay_state: stats.response.replay_state,
    },
  };

  // -- export, streamed in chunks, checked against the server's SHA-256
  const exp = await serverStream(client, "Export", { format: "EXPORT_FORMAT_POINTS_PLY", chunk_size: 1024 }, md);
  const data = Buffer.concat(exp.messages.map((c) => Buffer.from(c.data)));
  const last = exp.messages[exp.messages.length - 1];
  out.export = {
    code: exp.code,
    chunks: exp.messages.length,
    bytes: data.length,
    total_size: last ? last.total_size : -1,
    sha256_ok: last ? createHash("sha256").update(data).digest("hex") === last.sha256 : false,
    header: data.subarray(0, 3).toString("ascii"),
  };

  // -- map changes as a planner keeping a local copy would read them
  const watch = await serverStream(client, "WatchUpdates", { since_version: 0, min_interval: 0.05 }, md, { limit: 1 });
  const u = watch.messages[0];
  out.watch = u
    ? {
        to_version: u.to_version,
        full: u.full,
        n_centers: u.centers.xyz.length / 3,
        n_states: Buffer.from(u.states).length,
        occupied: [...Buffer.from(u.states)].filter((s) => s === 1).length,
      }
    : { code: watch.code, details: watch.details };

  // -- planner streams: many requests in flight, answers in request order
  const streamRequests = Array.from({ length: 200 }, (_, i) => ({
    points: points(Array.from({ length: (i % 5) + 1 }, (_, k) => [2.0 + 0.01 * k, 0.0, 0.0])),
    max_distance: 2.0,
  }));
  const sd = await bidi(client, "StreamDistance", streamRequests, md);
  out.stream_distance = {
    code: sd.code,
    responses: sd.responses.length,
    in_order: sd.responses.every((r, i) => r.distance.length === (i % 5) + 1),
    first: sd.responses[0] ? sd.responses[0].distance : [],
  };
  const so = await bidi(
    client,
    "StreamOccupancy",
    [{ points: points(queryPoints) }, { points: { xyz: [0, 0] } }, { points: points(queryPoints) }],
    md,
  );
  out.stream_occupancy = {
    code: so.code,
    details: so.details,
    responses: so.responses.length,
    first: so.responses[0] ? so.responses[0].states : [],
  };

  // -- errors: documented codes naming the field
  const err = async (method, request) => {
    const r = await unary(client, method, request, md);
    return r.ok ? { code: "OK" } : { code: r.code, details: r.details };
  };
  const tooMany = Array.from({ length: args.maxPoints + 1 }, () => [0, 0, 0]);
  out.errors = {
    nan_point: await err("QueryDistance", { points: { xyz: [NaN, 0, 0] } }),
    bad_length: await err("QueryOccupancy", { points: { xyz: [1, 2] } }),
    too_many_points: await err("QueryOccupancy", { points: points(tooMany) }),
    max_distance: await err("QueryDistance", { points: points([[0, 0, 0]]), max_distance: 1e6 }),
    ray_range: await err("Raycast", {
      origins: points([[0, 0, 0]]),
      directions: points([[1, 0, 0]]),
      max_range: 1e4,
    }),
    bad_name: await err("Save", { name: "../escape" }),
    missing_map: await err("Load", { name: "no-such.map" }),
  };
  const badFormat = await serverStream(client, "Export", { format: 42 }, md);
  out.errors.bad_format = { code: badFormat.code, details: badFormat.details };

  // -- save and load the same map: the content stays, the version goes on
  const save = await unary(client, "Save", { name: "node.map" }, md);
  const loaded = await unary(client, "Load", { name: "node.map" }, md);
  out.save_load = {
    save_version: save.ok ? save.response.map_version : save.code,
    load_version: loaded.ok ? loaded.response.map_version : loaded.code,
  };

  for (const c of [client, healthClient]) c.close();
  process.stdout.write(`${JSON.stringify(out)}\n`);
}

main().catch((e) => {
  process.stderr.write(`${e.stack || e}\n`);
  process.exit(1);
});
