'use strict';
// Against a trajgen server with auth on: TRAJGEN_GRPC_AUTH_TARGET=host:port
// TRAJGEN_API_TOKEN=<token> node --test. Skipped without both variables.
const test = require('node:test');
const assert = require('node:assert/strict');
const { TrajgenClient, TrajgenError, status } = require('..');

const target = process.env.TRAJGEN_GRPC_AUTH_TARGET;
const token = process.env.TRAJGEN_API_TOKEN;
const skip = target && token ? false
  : 'TRAJGEN_GRPC_AUTH_TARGET and TRAJGEN_API_TOKEN are not set (no auth server)';
const S = Number(process.env.TRAJGEN_TEST_NUM_SAMPLES || 8);
const GOAL = { x: 5, y: 1, theta: 0.2 };
const unauthenticated = (e) => e instanceof TrajgenError && e.code === status.UNAUTHENTICATED
  && e.codeName === 'UNAUTHENTICATED';

test.describe('bearer token', { skip }, () => {
  const clients = [];
  const make = (options) => {
    const c = new TrajgenClient(target, { deadlineMs: 60000, ...options });
    clients.push(c);
    return c;
  };
  test.after(() => clients.forEach((c) => c.close()));

  test('no token and a wrong token are UNAUTHENTICATED', async () => {
    await assert.rejects(make({}).generate([GOAL], { numSamples: S }), unauthenticated);
    await assert.rejects(make({}).getModel(), unauthenticated);
    await assert.rejects(make({ token: 'wrong' }).generate([GOAL], { numSamples: S }),
      unauthenticated);
    const stream = make({}).openStream();
    await assert.rejects(stream.send([GOAL], { numSamples: S }), unauthenticated);
  });

  test('the right token is served, on every RPC', async () => {
    const client = make({ token });
    assert.equal((await client.generate([GOAL], { numSamples: S })).trajectories.length, 1);
    assert.ok((await client.getModel()).model.version);
    const stream = client.openStream();
    assert.equal((await stream.send([GOAL], { numSamples: S })).numSamples, S);
    await stream.end();
  });
});
