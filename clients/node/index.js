'use strict';
/**
 * Promise-based Node client for the trajgen planning service (gRPC, package trajgen.v1).
 *
 * Loads the published contract protos/trajgen/v1/trajgen.proto at run time (no generated code,
 * no build step): from this repository by default, or from `options.protoPath` /
 * the TRAJGEN_PROTO_PATH environment variable.
 *
 *   const { TrajgenClient } = require('./clients/node');
 *   const client = new TrajgenClient('127.0.0.1:50051', { token: process.env.TRAJGEN_API_TOKEN });
 *   const res = await client.generate([{ x: 5, y: 1, theta: 0.2 }], { numSamples: 20 });
 *   console.log(res.trajectories[0].params);
 *   client.close();
 *
 * Errors are `TrajgenError`s: the gRPC status `code` / `codeName`, the server's `details`, and
 * the trailing metadata the server sends: `field` ("trajgen-field", e.g. "goals[0].theta") and
 * `retryAfterMs` ("retry-after-ms", with RESOURCE_EXHAUSTED).
 */

const fs = require('node:fs');
const os = require('node:os');
const path = require('node:path');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

/** The contract in this repository (clients/node -> protos/trajgen/v1/trajgen.proto). */
const DEFAULT_PROTO_PATH = path.resolve(__dirname, '..', '..', 'protos', 'trajgen', 'v1',
  'trajgen.proto');
/** Default deadline of a unary call, ms (streams have none unless asked). */
const DEFAULT_DEADLINE_MS = 30000;
/** The server sends messages up to 512 MiB; gRPC's default receive limit is 4 MiB. */
const DEFAULT_MAX_RECEIVE_MESSAGE_BYTES = 512 * 1024 * 1024;
/** The server receives messages up to 16 MiB. */
const DEFAULT_MAX_SEND_MESSAGE_BYTES = 16 * 1024 * 1024;

const PRIORITIES = { realtime: 'PRIORITY_REALTIME', bulk: 'PRIORITY_BULK' };
const ENCODINGS = { packed: 'STATES_ENCODING_PACKED', float32: 'STATES_ENCODING_FLOAT32_LE' };
const CODE_NAMES = Object.fromEntries(Object.entries(grpc.status).map(([k, v]) => [v, k]));
const LITTLE_ENDIAN = os.endianness() === 'LE';

/** @type {Map<string, any>} loaded packages by proto path */
const loaded = new Map();

/**
 * The proto path to use: the argument, else TRAJGEN_PROTO_PATH, else the repository's contract.
 * @param {string} [protoPath]
 * @returns {string}
 */
function resolveProtoPath(protoPath) {
  return path.resolve(protoPath || process.env.TRAJGEN_PROTO_PATH || DEFAULT_PROTO_PATH);
}

/**
 * The trajgen.v1 package object of @grpc/grpc-js, loaded once per proto path.
 * Field names stay as in the .proto (snake_case); enums decode as names, uint64 as Number.
 * @param {string} [protoPath]
 * @returns {any} `{ TrajectoryService, ... }`
 */
function loadTrajgenPackage(protoPath) {
  const file = resolveProtoPath(protoPath);
  let pkg = loaded.get(file);
  if (!pkg) {
    if (!fs.existsSync(file)) {
      throw new Error(`trajgen.proto not found at ${file} (set TRAJGEN_PROTO_PATH or protoPath)`);
    }
    const definition = protoLoader.loadSync(file, {
      keepCase: true, longs: Number, enums: String, defaults: true, oneofs: true,
      includeDirs: [path.dirname(file)],
    });
    pkg = /** @type {any} */ (grpc.loadPackageDefinition(definition)).trajgen.v1;
    loaded.set(file, pkg);
  }
  return pkg;
}

/** A failed call: the gRPC status plus the server's trailing metadata. */
class TrajgenError extends Error {
  /**
   * @param {import('@grpc/grpc-js').ServiceError | any} error a grpc-js call error
   */
  constructor(error) {
    const code = typeof error.code === 'number' ? error.code : grpc.status.UNKNOWN;
    const codeName = CODE_NAMES[code] || 'UNKNOWN';
    const details = error.details || error.message || '';
    super(`${codeName}: ${details}`);
    this.name = 'TrajgenError';
    /** @type {number} gRPC status code, e.g. grpc.status.INVALID_ARGUMENT (3) */
    this.code = code;
    /** @type {string} e.g. "INVALID_ARGUMENT" */
    this.codeName = codeName;
    /** @type {string} the server's message */
    this.details = details;
    /** @type {import('@grpc/grpc-js').Metadata | undefined} trailing metadata */
    this.metadata = error.metadata;
    const first = (/** @type {string} */ key) => {
      const values = error.metadata && typeof error.metadata.get === 'function'
        ? error.metadata.get(key) : [];
      return values.length ? String(values[0]) : undefined;
    };
    /** @type {string | undefined} the failing field ("trajgen-field"), e.g. "goals[0].theta" */
    this.field = first('trajgen-field');
    const retry = first('retry-after-ms');
    /** @type {number | undefined} when to retry ("retry-after-ms"; RESOURCE_EXHAUSTED) */
    this.retryAfterMs = retry === undefined ? undefined : Number(retry);
    this.cause = error;
  }
}

/** @param {any} error @returns {TrajgenError} */
function mapError(error) {
  return error instanceof TrajgenError ? error : new TrajgenError(error);
}

/**
 * @typedef {{x: number, y: number, theta: number, kappa0?: number, kappa_f?: number,
 *   kappaF?: number} | number[]} GoalLike
 *   a goal pose relative to the start (m, m, rad, 1/m, 1/m), or [x, y, theta, kappa0?, kappa_f?]
 */

/** @param {GoalLike} goal @param {number} i */
function toGoal(goal, i) {
  if (Array.isArray(goal) || ArrayBuffer.isView(goal)) {
    const g = /** @type {number[]} */ (goal);
    return { x: Number(g[0]), y: Number(g[1]), theta: Number(g[2]), kappa0: Number(g[3] || 0),
      kappa_f: Number(g[4] || 0) };
  }
  if (goal === null || typeof goal !== 'object') {
    throw new TypeError(`goals[${i}] must be an object {x, y, theta} or an array`);
  }
  const kf = goal.kappa_f !== undefined ? goal.kappa_f : goal.kappaF;
  return { x: Number(goal.x), y: Number(goal.y), theta: Number(goal.theta),
    kappa0: Number(goal.kappa0 || 0), kappa_f: Number(kf || 0) };
}

/** @param {GoalLike[]} goals */
function toGoals(goals) {
  if (!Array.isArray(goals)) throw new TypeError('goals must be an array');
  return goals.map(toGoal);
}

/**
 * The goals as `goals_float64_le`: one buffer of little-endian float64, five values a goal (x, y,
 * theta, kappa0, kappa_f), which the server parses without a message per goal.
 * @param {GoalLike[]} goals
 */
function packGoals(goals) {
  const rows = toGoals(goals);
  const view = new DataView(new ArrayBuffer(rows.length * 40));
  rows.forEach((g, i) => {
    [g.x, g.y, g.theta, g.kappa0, g.kappa_f].forEach((v, c) => view.setFloat64(i * 40 + c * 8, v,
      true));
  });
  return Buffer.from(view.buffer);
}

/**
 * @typedef {object} GenerateOptions
 * @property {number} [numSamples] states per trajectory: 0 or 2..1000 (server default 100)
 * @property {boolean} [jacobians] also return d(params, states)/d(goal)
 * @property {number} [refineSteps] damped Newton steps after the network, 0..10
 * @property {{wheelbase: number, maxSteeringAngle: number}} [vehicle] m, rad (default F1TENTH)
 * @property {number} [timeoutMs] the server-side deadline from arrival (0 < . <= 60000)
 * @property {'realtime'|'bulk'|string|number} [priority] queue class
 * @property {number} [requestId] echoed in the response
 * @property {'packed'|'float32'|string|number} [statesEncoding] 'float32': all states in one
 *   Float32Array `result.states` (n x S x 5), cheaper for large responses
 * @property {'packed'|'messages'} [goalEncoding] 'packed' (the default): the goals as one float64
 *   bytes field (`goals_float64_le`); 'messages': a Goal message a goal, for a server from before
 *   that field
 * @property {number} [deadlineMs] gRPC deadline of this call (default: the client's)
 * @property {import('@grpc/grpc-js').Metadata} [metadata] extra call metadata
 */

/**
 * A GenerateRequest message (proto field names) from goals and options.
 * @param {GoalLike[]} goals
 * @param {GenerateOptions} [options]
 */
function generateRequest(goals, options = {}) {
  /** @type {Record<string, any>} */
  const req = {};
  const encoding = options.goalEncoding === undefined ? 'packed' : options.goalEncoding;
  if (encoding === 'packed') {
    req.goals_float64_le = packGoals(goals);
  } else if (encoding === 'messages') {
    req.goals = toGoals(goals);
  } else {
    throw new TypeError(`goalEncoding must be 'packed' or 'messages', got ${String(encoding)}`);
  }
  if (options.numSamples !== undefined) req.num_samples = options.numSamples;
  if (options.jacobians !== undefined) req.jacobians = Boolean(options.jacobians);
  if (options.refineSteps !== undefined) req.refine_steps = options.refineSteps;
  if (options.vehicle) {
    const v = /** @type {any} */ (options.vehicle);
    req.vehicle = {
      wheelbase_m: Number(v.wheelbase !== undefined ? v.wheelbase : v.wheelbase_m),
      max_steering_angle_rad: Number(v.maxSteeringAngle !== undefined ? v.maxSteeringAngle
        : v.max_steering_angle_rad),
    };
  }
  if (options.timeoutMs !== undefined) req.timeout_ms = options.timeoutMs;
  if (options.priority !== undefined) {
    req.priority = PRIORITIES[/** @type {string} */ (options.priority)] || options.priority;
  }
  if (options.requestId !== undefined) req.request_id = options.requestId;
  if (options.statesEncoding !== undefined) {
    req.states_encoding = ENCODINGS[/** @type {string} */ (options.statesEncoding)]
      || options.statesEncoding;
  }
  return req;
}

/** Little-endian float32 bytes -> a Float32Array (a copy; any alignment, any host). */
function float32le(/** @type {Buffer | Uint8Array} */ bytes) {
  if (bytes.length % 4 !== 0) throw new Error(`float32 bytes of odd length ${bytes.length}`);
  const out = new Float32Array(bytes.length / 4);
  if (LITTLE_ENDIAN) {
    new Uint8Array(out.buffer).set(bytes);
  } else {
    const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    for (let i = 0; i < out.length; i++) out[i] = view.getFloat32(4 * i, true);
  }
  return out;
}

/**
 * @typedef {object} Trajectory
 * @property {{kappa0: number, kappa1: number, kappa2: number, kappa3: number,
 *   arcLength: number}} params curvatures (1/m) at s = 0, sf/3, 2 sf/3, sf, and sf (m)
 * @property {{x: number, y: number, theta: number}} endpointError |endpoint - goal| (m, m, rad)
 * @property {boolean} inDomain
 * @property {boolean} feasible
 * @property {boolean} converged
 * @property {{s: Float32Array, x: Float32Array, y: Float32Array, theta: Float32Array,
 *   kappa: Float32Array} | null} states packed columns (S each); null with float32 encoding
 *   or numSamples 0
 * @property {Float32Array | null} statesFloat32 with float32 encoding: this trajectory's rows of
 *   `result.states` (S x 5, columns s, x, y, theta, kappa; a view)
 * @property {{params: Float32Array, states: Float32Array} | null} jacobians 5 x 5 and S x 4 x 5
 *   row-major, when asked for
 */

/**
 * @typedef {object} GenerateResult
 * @property {{name: string, version: string}} model
 * @property {Trajectory[]} trajectories one per goal, in order
 * @property {{queueMs: number, computeMs: number, batchRows: number}} timing
 * @property {number} requestId
 * @property {number} numSamples S
 * @property {Float32Array | null} states with float32 encoding: n x S x 5 row-major
 *   (columns s, x, y, theta, kappa); else null
 * @property {number[] | null} statesShape [n, S, 5] with float32 encoding
 */

/**
 * A decoded GenerateResponse.
 * @param {any} msg
 * @returns {GenerateResult}
 */
function decodeGenerate(msg) {
  const n = msg.trajectories.length;
  const S = msg.num_samples;
  const bytes = msg.states_float32_le;
  const states = bytes && bytes.length ? float32le(bytes) : null;
  if (states && states.length !== n * S * 5) {
    throw new Error(`states_float32_le holds ${states.length} floats, expected ${n} x ${S} x 5`);
  }
  const f32 = (/** @type {number[]} */ a) => Float32Array.from(a);
  const trajectories = msg.trajectories.map((/** @type {any} */ t, /** @type {number} */ i) => ({
    params: { kappa0: t.params.kappa0, kappa1: t.params.kappa1, kappa2: t.params.kappa2,
      kappa3: t.params.kappa3, arcLength: t.params.arc_length_m },
    endpointError: { x: t.endpoint_error.x_m, y: t.endpoint_error.y_m,
      theta: t.endpoint_error.theta_rad },
    inDomain: t.in_domain, feasible: t.feasible, converged: t.converged,
    states: t.states ? { s: f32(t.states.s_m), x: f32(t.states.x_m), y: f32(t.states.y_m),
      theta: f32(t.states.theta_rad), kappa: f32(t.states.kappa_per_m) } : null,
    statesFloat32: states ? states.subarray(i * S * 5, (i + 1) * S * 5) : null,
    jacobians: t.jacobians ? { params: f32(t.jacobians.params), states: f32(t.jacobians.states) }
      : null,
  }));
  const timing = msg.timing || {};
  return {
    model: { name: msg.model ? msg.model.name : '', version: msg.model ? msg.model.version : '' },
    trajectories,
    timing: { queueMs: timing.queue_ms, computeMs: timing.compute_ms,
      batchRows: timing.batch_rows },
    requestId: msg.request_id,
    numSamples: S,
    states,
    statesShape: states ? [n, S, 5] : null,
  };
}

/** Resolve once a backed-up stream drains (or closes). */
function writable(/** @type {import('node:stream').Writable} */ stream) {
  return new Promise((resolve) => {
    const done = () => {
      stream.off('drain', done);
      stream.off('close', done);
      resolve(undefined);
    };
    stream.on('drain', done);
    stream.on('close', done);
  });
}

/** google.protobuf.Value (decoded with oneofs) -> plain JS. */
function fromValue(/** @type {any} */ v) {
  if (!v) return null;
  switch (v.kind) {
    case 'structValue': return fromStruct(v.structValue);
    case 'listValue': return (v.listValue.values || []).map(fromValue);
    case 'nullValue': return null;
    default: return v.kind ? v[v.kind] : null;
  }
}

/** google.protobuf.Struct -> plain JS object. */
function fromStruct(/** @type {any} */ s) {
  /** @type {Record<string, any>} */
  const out = {};
  for (const [k, v] of Object.entries((s && s.fields) || {})) out[k] = fromValue(v);
  return out;
}

/**
 * @typedef {object} ClientOptions
 * @property {string} [token] bearer token (metadata "authorization: Bearer <token>")
 * @property {number} [deadlineMs] default deadline of unary calls (30000; 0 or Infinity: none)
 * @property {string} [protoPath] trajgen.proto (default: TRAJGEN_PROTO_PATH, else the repo's)
 * @property {import('@grpc/grpc-js').ChannelCredentials} [credentials] default insecure
 * @property {Record<string, any>} [channelOptions] extra grpc-js channel options
 * @property {number} [maxReceiveMessageBytes] default 512 MiB (the server's send limit)
 */

class TrajgenClient {
  /**
   * @param {string} target "host:port" of the gRPC server, e.g. "127.0.0.1:50051"
   * @param {ClientOptions} [options]
   */
  constructor(target, options = {}) {
    const pkg = loadTrajgenPackage(options.protoPath);
    this.target = target;
    this.token = options.token || null;
    this.deadlineMs = options.deadlineMs === undefined ? DEFAULT_DEADLINE_MS : options.deadlineMs;
    this.stub = new pkg.TrajectoryService(target,
      options.credentials || grpc.credentials.createInsecure(), {
        'grpc.max_receive_message_length':
          options.maxReceiveMessageBytes || DEFAULT_MAX_RECEIVE_MESSAGE_BYTES,
        'grpc.max_send_message_length': DEFAULT_MAX_SEND_MESSAGE_BYTES,
        ...(options.channelOptions || {}),
      });
  }

  /** Call metadata: the bearer token plus `extra`. */
  _metadata(/** @type {import('@grpc/grpc-js').Metadata | undefined} */ extra) {
    const md = extra ? extra.clone() : new grpc.Metadata();
    if (this.token && !md.get('authorization').length) {
      md.set('authorization', `Bearer ${this.token}`);
    }
    return md;
  }

  /** @param {number | undefined} deadlineMs @param {boolean} unary */
  _callOptions(deadlineMs, unary) {
    const ms = deadlineMs !== undefined ? deadlineMs : (unary ? this.deadlineMs : undefined);
    return ms && Number.isFinite(ms) ? { deadline: new Date(Date.now() + ms) } : {};
  }

  /** One unary call as a promise; errors as TrajgenError. */
  _unary(/** @type {string} */ method, /** @type {any} */ request,
    /** @type {{deadlineMs?: number, metadata?: any}} */ options = {}) {
    return new Promise((resolve, reject) => {
      this.stub[method](request, this._metadata(options.metadata),
        this._callOptions(options.deadlineMs, true),
        (/** @type {any} */ err, /** @type {any} */ res) => (err ? reject(mapError(err))
          : resolve(res)));
    });
  }

  /**
   * Trajectories for up to 4096 goals, one per goal, in order.
   * @param {GoalLike[]} goals
   * @param {GenerateOptions} [options]
   * @returns {Promise<GenerateResult>}
   */
  async generate(goals, options = {}) {
    return decodeGenerate(await this._unary('Generate', generateRequest(goals, options), options));
  }

  /**
   * The model document of REST GET /v1/model (version, domain, accuracy, batching, limits).
   * @param {{deadlineMs?: number, metadata?: any}} [options]
   * @returns {Promise<{model: {name: string, version: string}, info: Record<string, any>}>}
   */
  async getModel(options = {}) {
    const res = await this._unary('GetModel', {}, options);
    return { model: { name: res.model.name, version: res.model.version },
      info: fromStruct(res.info) };
  }

  /**
   * Gradient of a loss of the states with respect to the goals.
   * @param {GoalLike[]} goals n goals
   * @param {ArrayLike<number> | number[][][]} stateCotangents dL/d(x, y, theta, kappa) per
   *   state: n x S x 4 (flat row-major, or nested arrays)
   * @param {{numSamples?: number, refineSteps?: number, timeoutMs?: number,
   *   deadlineMs?: number, metadata?: any}} [options] numSamples: S (default: inferred)
   * @returns {Promise<{model: {name: string, version: string}, goalGradients: Float32Array,
   *   shape: number[]}>} n x 5 row-major: dL/d(x, y, theta, kappa0, kappa_f)
   */
  async computeVjp(goals, stateCotangents, options = {}) {
    const g = toGoals(goals);
    const flat = Array.isArray(stateCotangents) ? stateCotangents.flat(2)
      : Array.from(stateCotangents);
    const S = options.numSamples !== undefined ? options.numSamples
      : (g.length ? Math.floor(flat.length / (g.length * 4)) : 0);
    /** @type {Record<string, any>} */
    const req = { goals: g, num_samples: S, state_cotangents: flat };
    if (options.refineSteps !== undefined) req.refine_steps = options.refineSteps;
    if (options.timeoutMs !== undefined) req.timeout_ms = options.timeoutMs;
    const res = await this._unary('ComputeVjp', req, options);
    return { model: { name: res.model.name, version: res.model.version },
      goalGradients: Float32Array.from(res.goal_gradients), shape: [g.length, 5] };
  }

  /**
   * A long-lived bidirectional stream for continuous replanning: `send()` returns the promise
   * of its own answer (the server answers in order). An invalid request ends the stream with
   * its status: that request and every later one reject with the TrajgenError.
   * @param {{deadlineMs?: number, metadata?: any}} [options] no deadline unless given
   */
  openStream(options = {}) {
    const call = this.stub.GenerateStream(this._metadata(options.metadata),
      this._callOptions(options.deadlineMs, false));
    /** @type {{resolve: (r: GenerateResult) => void, reject: (e: Error) => void}[]} */
    const pending = [];
    /** @type {TrajgenError | null} */
    let failed = null;
    let ended = false;
    const done = new Promise((resolve, reject) => {
      call.on('data', (/** @type {any} */ msg) => {
        const next = pending.shift();
        if (!next) return;
        try {
          next.resolve(decodeGenerate(msg));
        } catch (e) {
          next.reject(/** @type {Error} */ (e));
        }
      });
      call.on('error', (/** @type {any} */ err) => {
        failed = mapError(err);
        for (const p of pending.splice(0)) p.reject(failed);
        reject(failed);
      });
      call.on('end', () => {
        const closed = new Error('the stream ended before answering');
        for (const p of pending.splice(0)) p.reject(closed);
        resolve(undefined);
      });
    });
    done.catch(() => {}); // observed through send() / end()
    return {
      /** the underlying grpc-js ClientDuplexStream */
      call,
      /**
       * @param {GoalLike[]} goals
       * @param {Omit<GenerateOptions, 'deadlineMs' | 'metadata'>} [opts]
       * @returns {Promise<GenerateResult>}
       */
      send(goals, opts = {}) {
        if (failed) return Promise.reject(failed);
        if (ended) return Promise.reject(new Error('the stream was ended'));
        let request;
        try { request = generateRequest(goals, opts); } catch (e) { return Promise.reject(e); }
        return new Promise((resolve, reject) => {
          pending.push({ resolve, reject });
          call.write(request);
        });
      },
      /** Half-close; resolves once the server has finished (rejects with its error, if any). */
      end() {
        if (!ended) { ended = true; call.end(); }
        return done;
      },
      /** Cancel the call (pending answers reject with CANCELLED). */
      cancel() { call.cancel(); },
    };
  }

  /**
   * Send every request of an (async) iterable on one stream and yield the answers in order.
   * @param {Iterable<GenerateOptions & {goals: GoalLike[]}> |
   *   AsyncIterable<GenerateOptions & {goals: GoalLike[]}>} requests
   * @param {{deadlineMs?: number, metadata?: any}} [options] no deadline unless given
   * @returns {AsyncGenerator<GenerateResult>}
   */
  async* generateStream(requests, options = {}) {
    const call = this.stub.GenerateStream(this._metadata(options.metadata),
      this._callOptions(options.deadlineMs, false));
    /** @type {unknown} */
    let writeError = null;
    let finished = false;
    (async () => {
      try {
        for await (const r of requests) {
          if (finished || call.destroyed) return;
          const { goals, ...opts } = r;
          if (!call.write(generateRequest(goals, opts))) await writable(call);
        }
        if (!finished) call.end();
      } catch (e) {
        writeError = e;
        call.cancel();
      }
    })();
    try {
      for await (const msg of call) yield decodeGenerate(msg);
    } catch (e) {
      if (writeError) throw writeError;
      throw mapError(e);
    } finally {
      // also when the consumer stops early: cancel the call; the writer stops at its next item
      finished = true;
      call.cancel();
    }
    if (writeError) throw writeError;
  }

  /**
   * Resolve once the channel is connected (or reject after `timeoutMs`).
   * @param {number} [timeoutMs]
   * @returns {Promise<void>}
   */
  waitForReady(timeoutMs = 10000) {
    return new Promise((resolve, reject) => {
      this.stub.waitForReady(new Date(Date.now() + timeoutMs),
        (/** @type {Error | undefined} */ err) => (err ? reject(err) : resolve()));
    });
  }

  /** Close the channel. */
  close() { this.stub.close(); }
}

module.exports = {
  TrajgenClient,
  TrajgenError,
  loadTrajgenPackage,
  resolveProtoPath,
  generateRequest,
  decodeGenerate,
  fromStruct,
  float32le,
  grpc,
  status: grpc.status,
  DEFAULT_PROTO_PATH,
};
