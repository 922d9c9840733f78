'use strict';
// Against a real trajgen gRPC server: TRAJGEN_GRPC_TARGET=host:port node --test
// (tests/clients/test_node_client.py starts one and runs this). Skipped without the variable.
const test = require('node:test');
const assert = require('node:assert/strict');
const { TrajgenClient, TrajgenError, status } = require('..');

const target = process.env.TRAJGEN_GRPC_TARGET;
const skip = target ? false : 'TRAJGEN_GRPC_TARGET is not set (no server to test against)';
const S = Number(process.env.TRAJGEN_TEST_NUM_SAMPLES || 8); // the variant the server warmed up
const GOALS = [
  { x: 5.0, y: 1.0, theta: 0.2 },
  { x: 3.0, y: -2.0, theta: -0.5, kappa0: 0.3, kappa_f: 0.1 },
  [8.0, 0.5, 0.1, -0.2, 0.0],
];
const goalOf = (g) => (Array.isArray(g) ? { x: g[0], y: g[1], theta: g[2] } : g);

test.describe('trajgen gRPC client', { skip }, () => {
  /** @type {TrajgenClient} */
  let client;
  test.before(async () => {
    client = new TrajgenClient(target, { deadlineMs: 60000 });
    await client.waitForReady(10000);
  });
  test.after(() => client && client.close());

  test('packed goals (the default) and goal messages get the same answers and errors', async () => {
    const packed = await client.generate(GOALS, { numSamples: S, statesEncoding: 'float32' });
    const messages = await client.generate(GOALS, { numSamples: S, statesEncoding: 'float32',
      goalEncoding: 'messages' });
    assert.deepEqual(packed.states, messages.states);
    assert.deepEqual(packed.trajectories.map((t) => t.params),
      messages.trajectories.map((t) => t.params));
    const fields = [];
    for (const goalEncoding of ['packed', 'messages']) {
      await assert.rejects(client.generate([GOALS[0], { x: 5, y: NaN, theta: 0 }],
        { numSamples: S, goalEncoding }), (e) => {
        assert.ok(e instanceof TrajgenError);
        assert.equal(e.code, status.INVALID_ARGUMENT);
        fields.push([e.field, e.details]);
        return true;
      });
    }
    assert.equal(fields[0][0], 'goals[1].y');
    assert.deepEqual(fields[0], fields[1]);
  });

  test('generate: shapes, finite values, endpoint within the reported endpoint error', async () => {
    const res = await client.generate(GOALS, { numSamples: S, requestId: 42 });
    assert.equal(res.requestId, 42);
    assert.equal(res.numSamples, S);
    assert.equal(res.trajectories.length, GOALS.length);
    assert.ok(res.model.name && res.model.version);
    assert.equal(res.states, null);
    for (const [i, t] of res.trajectories.entries()) {
      const p = t.params;
      for (const v of [p.kappa0, p.kappa1, p.kappa2, p.kappa3, p.arcLength]) {
        assert.ok(Number.isFinite(v), `params of goal ${i}`);
      }
      assert.ok(p.arcLength > 0);
      for (const col of ['s', 'x', 'y', 'theta', 'kappa']) {
        assert.ok(t.states[col] instanceof Float32Array);
        assert.equal(t.states[col].length, S, `${col} of goal ${i}`);
        assert.ok(t.states[col].every(Number.isFinite), `${col} of goal ${i} finite`);
      }
      assert.equal(t.states.s[0], 0);
      assert.ok(Math.abs(t.states.s[S - 1] - p.arcLength) < 1e-4);
      const goal = goalOf(GOALS[i]);
      const end = { x: t.states.x[S - 1], y: t.states.y[S - 1], theta: t.states.theta[S - 1] };
      for (const k of ['x', 'y', 'theta']) {
        const off = Math.abs(end[k] - goal[k]);
        assert.ok(off <= t.endpointError[k] + 1e-5,
          `goal ${i} ${k}: |end - goal| = ${off} > endpoint_error ${t.endpointError[k]}`);
        assert.ok(Math.abs(off - t.endpointError[k]) <= 1e-5);
        assert.ok(t.endpointError[k] < 0.1, `goal ${i} ${k} error ${t.endpointError[k]}`);
      }
      assert.equal(typeof t.inDomain, 'boolean');
      assert.equal(typeof t.feasible, 'boolean');
      assert.equal(t.converged, Math.max(...Object.values(t.endpointError)) <= 1e-3);
      assert.equal(t.jacobians, null);
    }
    assert.ok(res.timing.computeMs >= 0 && res.timing.batchRows >= GOALS.length);
  });

  test('float32 states decode to the packed columns', async () => {
    const packed = await client.generate(GOALS, { numSamples: S });
    const res = await client.generate(GOALS, { numSamples: S, statesEncoding: 'float32' });
    assert.ok(res.states instanceof Float32Array);
    assert.deepEqual(res.statesShape, [GOALS.length, S, 5]);
    assert.equal(res.states.length, GOALS.length * S * 5);
    const cols = ['s', 'x', 'y', 'theta', 'kappa'];
    for (const [i, t] of res.trajectories.entries()) {
      assert.equal(t.states, null);
      assert.equal(t.statesFloat32.length, S * 5);
      for (let j = 0; j < S; j++) {
        for (const [c, col] of cols.entries()) {
          const want = packed.trajectories[i].states[col][j];
          const got = res.states[(i * S + j) * 5 + c];
          assert.ok(Math.abs(got - want) <= 1e-6 * (1 + Math.abs(want)), `${i} ${j} ${col}`);
          assert.equal(t.statesFloat32[j * 5 + c], res.states[(i * S + j) * 5 + c]);
        }
      }
    }
  });

  // Each new variant compiles on first use (seconds on a loaded CPU): this file uses three, the
  // warmed-up one, the one with Jacobians and the VJP.
  test('jacobians', async () => {
    const res = await client.generate(GOALS, { numSamples: S, jacobians: true });
    for (const t of res.trajectories) {
      assert.equal(t.jacobians.params.length, 25);
      assert.equal(t.jacobians.states.length, S * 4 * 5);
      assert.ok(t.jacobians.params.every(Number.isFinite));
    }
  });

  test('computeVjp returns n x 5 finite goal gradients', async () => {
    const cot = Array.from({ length: GOALS.length }, (_, i) =>
      Array.from({ length: S }, (_, j) => [0.1 * i, 0.01 * j, 0.2, 0.0]));
    const res = await client.computeVjp(GOALS, cot);
    assert.deepEqual(res.shape, [GOALS.length, 5]);
    assert.equal(res.goalGradients.length, GOALS.length * 5);
    assert.ok(res.goalGradients.every(Number.isFinite));
    await assert.rejects(client.computeVjp(GOALS, [0, 0, 0], { numSamples: S }),
      (e) => e instanceof TrajgenError && e.code === status.INVALID_ARGUMENT
        && e.details.includes('state_cotangents'));
  });

  test('an invalid goal is INVALID_ARGUMENT naming the field', async () => {
    const bad = [
      [[{ x: 5, y: 0, theta: 4 }], {}, 'goals[0].theta'],
      [[GOALS[0], { x: 1, y: Infinity, theta: 0 }], {}, 'goals[1].y'],
      [[{ x: NaN, y: 1, theta: 0 }], {}, 'goals[0].x'],
      [[{ x: 5000, y: 0, theta: 0 }], {}, 'goals[0].x'],
      [[], {}, 'goals'],
      [[GOALS[0]], { numSamples: 1 }, 'num_samples'],
      [[GOALS[0]], { refineSteps: 11 }, 'refine_steps'],
      [[GOALS[0]], { vehicle: { wheelbase: 0, maxSteeringAngle: 0.4 } }, 'vehicle.wheelbase'],
      [[GOALS[0]], { timeoutMs: -5 }, 'timeout_ms'],
    ];
    for (const [goals, options, field] of bad) {
      await assert.rejects(client.generate(goals, { numSamples: S, ...options }), (e) => {
        assert.ok(e instanceof TrajgenError, String(e));
        assert.equal(e.code, status.INVALID_ARGUMENT);
        assert.equal(e.codeName, 'INVALID_ARGUMENT');
        assert.equal(e.field, field);
        assert.ok(e.details.includes(field), e.details);
        return true;
      }, field);
    }
    assert.equal((await client.generate([GOALS[0]], { numSamples: S })).trajectories.length, 1);
  });

  test('a passed gRPC deadline is DEADLINE_EXCEEDED', async () => {
    // a 1 ms deadline passes before the answer (the batcher alone waits up to 1 ms for rows)
    await assert.rejects(client.generate(GOALS, { numSamples: S, jacobians: true, deadlineMs: 1 }),
      (e) => e instanceof TrajgenError && e.code === status.DEADLINE_EXCEEDED);
    assert.equal((await client.generate([GOALS[0]], { numSamples: S })).trajectories.length, 1);
  });

  test('getModel returns the model document', async () => {
    const { model, info } = await client.getModel();
    assert.ok(model.name && model.version);
    assert.equal(info.model.version, model.version);
    assert.equal(info.limits.max_goals_per_request, 4096);
    assert.ok(Array.isArray(info.batching.bucket_sizes));
    assert.ok(Array.isArray(info.trained_domain.low));
  });

  test('generateStream answers in order, each for its own goal', async () => {
    const n = 300;
    const xs = Array.from({ length: n }, (_, i) => 2 + (7 * ((i * 37) % n)) / n);
    async function* requests() {
      for (const [i, x] of xs.entries()) {
        yield { goals: [{ x, y: 0.5, theta: 0.1 }], numSamples: S, requestId: i };
      }
    }
    const answers = [];
    for await (const r of client.generateStream(requests(), { deadlineMs: 60000 })) answers.push(r);
    assert.deepEqual(answers.map((a) => a.requestId), xs.map((_, i) => i));
    for (const [i, a] of answers.entries()) {
      assert.ok(Math.abs(a.trajectories[0].states.x[S - 1] - xs[i]) < 0.05, `answer ${i}`);
    }
  });

  test('openStream: sends resolve in order; an invalid request ends the stream', async () => {
    const stream = client.openStream();
    const sent = [3, 4, 5, 6].map((x, i) => stream.send([{ x, y: 0.2, theta: 0 }],
      { numSamples: S, requestId: 100 + i }));
    const got = await Promise.all(sent);
    assert.deepEqual(got.map((r) => r.requestId), [100, 101, 102, 103]);
    const bad = stream.send([{ x: 5, y: 0, theta: 9 }], { numSamples: S });
    await assert.rejects(bad, (e) => e.code === status.INVALID_ARGUMENT
      && e.field === 'goals[0].theta');
    await assert.rejects(stream.send([GOALS[0]], { numSamples: S }),
      (e) => e.code === status.INVALID_ARGUMENT);
    await assert.rejects(stream.end(), (e) => e.code === status.INVALID_ARGUMENT);

    const clean = client.openStream();
    assert.equal((await clean.send([GOALS[0]], { numSamples: S })).trajectories.length, 1);
    await clean.end();
  });

  test('generateStream: an invalid request rejects the iteration with its status', async () => {
    const seen = [];
    await assert.rejects((async () => {
      for await (const r of client.generateStream([
        { goals: [GOALS[0]], numSamples: S, requestId: 1 },
        { goals: [{ x: 5, y: 1, theta: 9 }], numSamples: S, requestId: 2 },
      ])) seen.push(r.requestId);
    })(), (e) => e instanceof TrajgenError && e.code === status.INVALID_ARGUMENT
      && e.field === 'goals[0].theta');
    assert.deepEqual(seen, [1]);
  });
  test('generateStream: breaking early cancels the call; a bad request item rejects', async () => {
    async function* forever() {
      for (let i = 0; ; i++) {
        yield { goals: [{ x: 4, y: 0.1 * (i % 5), theta: 0 }], numSamples: S, requestId: i };
        await new Promise((resolve) => setTimeout(resolve, 1));
      }
    }
    const ids = [];
    for await (const r of client.generateStream(forever())) {
      ids.push(r.requestId);
      if (ids.length === 5) break;
    }
    assert.deepEqual(ids, [0, 1, 2, 3, 4]);
    await assert.rejects((async () => {
      for await (const r of client.generateStream([{ goals: 'nope' }])) assert.fail(String(r));
    })(), TypeError);
    assert.equal((await client.generate([GOALS[0]], { numSamples: S })).trajectories.length, 1);
  });
});
