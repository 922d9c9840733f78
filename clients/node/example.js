'use strict';
// node example.js   (TRAJGEN_GRPC_TARGET=host:port, default localhost:50051; TRAJGEN_API_TOKEN
// when the server has auth on)
const { TrajgenClient, TrajgenError } = require('./index.js');

const fmt = (o) => Object.entries(o).map(([k, v]) => `${k}=${v.toFixed(4)}`).join(' ');

async function main() {
  const target = process.env.TRAJGEN_GRPC_TARGET || 'localhost:50051';
  const client = new TrajgenClient(target, { token: process.env.TRAJGEN_API_TOKEN });
  try {
    // One request, several goals (x, y in m, theta in rad, optional kappa0 / kappa_f in 1/m);
    // 100 states per trajectory, the variant the server compiles before it is ready.
    const res = await client.generate([{ x: 5, y: 1, theta: 0.2 }, { x: 8, y: -2, theta: -0.4 }]);
    for (const [i, t] of res.trajectories.entries()) {
      const end = t.states.x.length - 1;
      console.log(`goal ${i}: ${fmt(t.params)}`);
      console.log(`  end x=${t.states.x[end].toFixed(4)} y=${t.states.y[end].toFixed(4)}`,
        `| endpoint error ${fmt(t.endpointError)} | converged=${t.converged}`,
        `feasible=${t.feasible}`);
    }

    // Large responses: all states in one Float32Array, n x S x 5 (s, x, y, theta, kappa).
    const big = await client.generate([[6, 0.5, 0.1], [7, 1, 0.2]], { statesEncoding: 'float32' });
    const [n, S] = big.statesShape;
    const lastX = big.states[(1 * S + S - 1) * 5 + 1]; // goal 1, state S - 1, column x
    console.log(`float32 states ${n} x ${S} x 5; last x of goal 1: ${lastX}`);

    // Continuous replanning on one stream: each send() resolves with its own answer, in order.
    const stream = client.openStream();
    const answers = await Promise.all([4, 5, 6].map((x, i) =>
      stream.send([{ x, y: 0.5, theta: 0 }], { requestId: i })));
    console.log('stream answers', answers.map((a) => a.requestId));
    await stream.end();

    const { model, info } = await client.getModel();
    console.log('model', model, 'max goals per request', info.limits.max_goals_per_request);

    // Errors carry the gRPC status and the failing field.
    try {
      await client.generate([{ x: 5, y: 0, theta: 4 }]);
    } catch (e) {
      if (!(e instanceof TrajgenError)) throw e;
      console.log('rejected:', e.codeName, 'field', e.field);
    }
  } finally {
    client.close();
  }
}

main().catch((e) => {
  console.error(e);
  process.exit(1);
});
