'use strict';
// No server needed: request building, decoding, error mapping, proto loading.
const test = require('node:test');
const assert = require('node:assert/strict');
const fs = require('node:fs');
const os = require('node:os');
const path = require('node:path');
const {
  TrajgenClient, TrajgenError, generateRequest, decodeGenerate, fromStruct, float32le,
  loadTrajgenPackage, resolveProtoPath, grpc, status, DEFAULT_PROTO_PATH,
} = require('..');

test('the default proto path is the repository contract', () => {
  assert.ok(fs.existsSync(DEFAULT_PROTO_PATH), DEFAULT_PROTO_PATH);
  assert.ok(DEFAULT_PROTO_PATH.endsWith(path.join('protos', 'trajgen', 'v1', 'trajgen.proto')));
  const pkg = loadTrajgenPackage();
  const methods = Object.keys(pkg.TrajectoryService.service);
  for (const m of ['Generate', 'GenerateStream', 'GetModel', 'ComputeVjp']) {
    assert.ok(methods.includes(m), `${m} in ${methods}`);
  }
});

test('the proto path is overridable by option and by TRAJGEN_PROTO_PATH', (t) => {
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'trajgen-proto-'));
  t.after(() => fs.rmSync(dir, { recursive: true, force: true }));
  const copy = path.join(dir, 'trajgen.proto');
  fs.copyFileSync(DEFAULT_PROTO_PATH, copy);
  assert.equal(resolveProtoPath(copy), copy);
  const saved = process.env.TRAJGEN_PROTO_PATH;
  t.after(() => {
    if (saved === undefined) delete process.env.TRAJGEN_PROTO_PATH;
    else process.env.TRAJGEN_PROTO_PATH = saved;
  });
  process.env.TRAJGEN_PROTO_PATH = copy;
  assert.equal(resolveProtoPath(), copy);
  assert.ok(loadTrajgenPackage().TrajectoryService);
  const client = new TrajgenClient('127.0.0.1:1');
  client.close();
  process.env.TRAJGEN_PROTO_PATH = path.join(dir, 'missing.proto');
  assert.throws(() => new TrajgenClient('127.0.0.1:1'), /TRAJGEN_PROTO_PATH/);
});

test('generateRequest maps options to proto fields', () => {
  const req = generateRequest([{ x: 1, y: 2, theta: 0.5, kappaF: 0.2 }, [3, 4, 0.1, 0.3]], {
    numSamples: 0, jacobians: true, refineSteps: 2, timeoutMs: 100, priority: 'bulk',
    requestId: 9, statesEncoding: 'float32', vehicle: { wheelbase: 0.5, maxSteeringAngle: 0.3 },
    goalEncoding: 'messages',
  });
  assert.deepEqual(req, {
    goals: [{ x: 1, y: 2, theta: 0.5, kappa0: 0, kappa_f: 0.2 },
      { x: 3, y: 4, theta: 0.1, kappa0: 0.3, kappa_f: 0 }],
    num_samples: 0, jacobians: true, refine_steps: 2, timeout_ms: 100,
    priority: 'PRIORITY_BULK', request_id: 9, states_encoding: 'STATES_ENCODING_FLOAT32_LE',
    vehicle: { wheelbase_m: 0.5, max_steering_angle_rad: 0.3 },
  });
  assert.deepEqual(generateRequest([[1, 2, 3]], { goalEncoding: 'messages' }),
    { goals: [{ x: 1, y: 2, theta: 3, kappa0: 0, kappa_f: 0 }] });
  assert.throws(() => generateRequest('nope'), TypeError);
  assert.throws(() => generateRequest([null]), /goals\[0\]/);
  assert.throws(() => generateRequest([[1, 2, 3]], { goalEncoding: 'json' }), /goalEncoding/);
});

test('goals are packed by default: little-endian float64, five a goal', () => {
  const req = generateRequest([{ x: 1, y: 2, theta: 0.5, kappaF: 0.2 }, [3, 4, 0.1, 0.3]]);
  assert.deepEqual(Object.keys(req), ['goals_float64_le']);
  const bytes = req.goals_float64_le;
  assert.equal(bytes.length, 80);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const values = Array.from({ length: 10 }, (_, i) => view.getFloat64(8 * i, true));
  assert.deepEqual(values, [1, 2, 0.5, 0, 0.2, 3, 4, 0.1, 0.3, 0]);
  const pkg = loadTrajgenPackage();
  const { requestSerialize, requestDeserialize } = pkg.TrajectoryService.service.Generate;
  const back = requestDeserialize(requestSerialize(req));
  assert.deepEqual(Buffer.from(back.goals_float64_le), bytes);
  assert.deepEqual(back.goals, []);
});

test('num_samples 0 (proto3 optional) is encoded as present', () => {
  const pkg = loadTrajgenPackage();
  const { requestSerialize, requestDeserialize } = pkg.TrajectoryService.service.Generate;
  const roundTrip = (req) => requestDeserialize(requestSerialize(req));
  const zero = roundTrip(generateRequest([[1, 2, 3]], { numSamples: 0 }));
  assert.equal(zero.num_samples, 0);
  assert.equal(zero._num_samples, 'num_samples');
  const absent = roundTrip(generateRequest([[1, 2, 3]]));
  assert.equal(absent._num_samples, undefined);
});

test('float32le decodes little-endian bytes at any alignment', () => {
  const want = Float32Array.from([0, 1.5, -2.25, 3e-8]);
  const bytes = Buffer.alloc(1 + 16);
  want.forEach((v, i) => bytes.writeFloatLE(v, 1 + 4 * i));
  assert.deepEqual(float32le(bytes.subarray(1)), want);
  assert.throws(() => float32le(Buffer.alloc(3)), /odd length/);
});

test('decodeGenerate: float32 states and per-trajectory views', () => {
  const n = 2, S = 3;
  const states = Float32Array.from({ length: n * S * 5 }, (_, i) => i / 4);
  const traj = { params: { kappa0: 0, kappa1: 1, kappa2: 2, kappa3: 3, arc_length_m: 4 },
    endpoint_error: { x_m: 0, y_m: 0, theta_rad: 0 }, in_domain: true, feasible: true,
    converged: true, states: null, jacobians: null };
  const res = decodeGenerate({ model: { name: 'm', version: 'v' }, trajectories: [traj, traj],
    timing: { queue_ms: 1, compute_ms: 2, batch_rows: 2 }, request_id: 5,
    states_float32_le: Buffer.from(states.buffer), num_samples: S });
  assert.deepEqual(res.statesShape, [2, 3, 5]);
  assert.deepEqual(res.states, states);
  assert.deepEqual(res.trajectories[1].statesFloat32, states.subarray(15, 30));
  assert.equal(res.trajectories[0].params.arcLength, 4);
  assert.deepEqual(res.timing, { queueMs: 1, computeMs: 2, batchRows: 2 });
});

test('fromStruct converts google.protobuf.Struct to plain values', () => {
  const struct = { fields: {
    a: { kind: 'numberValue', numberValue: 1 },
    b: { kind: 'listValue', listValue: { values: [{ kind: 'stringValue', stringValue: 'x' },
      { kind: 'boolValue', boolValue: true }, { kind: 'nullValue', nullValue: 'NULL_VALUE' }] } },
    c: { kind: 'structValue', structValue: { fields: { d: { kind: 'numberValue',
      numberValue: 2 } } } },
  } };
  assert.deepEqual(fromStruct(struct), { a: 1, b: ['x', true, null], c: { d: 2 } });
});

test('TrajgenError carries the code, field and retry-after-ms of the trailing metadata', () => {
  const md = new grpc.Metadata();
  md.set('trajgen-field', 'goals[3].theta');
  md.set('retry-after-ms', '250');
  const e = new TrajgenError({ code: status.RESOURCE_EXHAUSTED, details: 'queue full',
    metadata: md });
  assert.equal(e.code, 8);
  assert.equal(e.codeName, 'RESOURCE_EXHAUSTED');
  assert.equal(e.details, 'queue full');
  assert.equal(e.field, 'goals[3].theta');
  assert.equal(e.retryAfterMs, 250);
  assert.equal(e.message, 'RESOURCE_EXHAUSTED: queue full');
  assert.ok(e instanceof Error);
  const plain = new TrajgenError({ code: status.UNAVAILABLE, details: 'down',
    metadata: new grpc.Metadata() });
  assert.equal(plain.field, undefined);
  assert.equal(plain.retryAfterMs, undefined);
});

test('an unreachable server rejects with UNAVAILABLE or DEADLINE_EXCEEDED', async () => {
  const client = new TrajgenClient('127.0.0.1:1', { deadlineMs: 2000 });
  try {
    await assert.rejects(client.generate([[5, 1, 0.2]]), (e) => e instanceof TrajgenError
      && [status.UNAVAILABLE, status.DEADLINE_EXCEEDED].includes(e.code));
  } finally {
    client.close();
  }
});

test('the bearer token goes into the call metadata', () => {
  const client = new TrajgenClient('127.0.0.1:1', { token: 's3cret' });
  try {
    assert.deepEqual(client._metadata().get('authorization'), ['Bearer s3cret']);
    const own = new grpc.Metadata();
    own.set('authorization', 'Bearer other');
    assert.deepEqual(client._metadata(own).get('authorization'), ['Bearer other']);
    assert.deepEqual(new TrajgenClient('127.0.0.1:1')._metadata().get('authorization'), []);
  } finally {
    client.close();
  }
});
