"""The `trajgen` command: parse arguments, call one library function, report (Flax main.py style)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from trajgen.errors import InvalidRequest, TrajgenError
from trajgen.limits import (
    DEFAULT_NUM_SAMPLES,
    EVENT_LOOP_CHOICES,
    KERNEL_CHOICES,
    SOLVER_MAX_ITERATIONS,
    SOLVER_TOLERANCE,
)

# Exit statuses: 0 success, 1 a failure while running, 2 bad input or usage (argparse uses 2 too).
EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2

SOLVE_COLUMNS = ("x", "y", "theta", "kappa0", "kappa1", "kappa2", "kappa3", "arc_length",
                 "converged", "residual", "feasible", "iterations")


def _cmd_solve(args: argparse.Namespace) -> int:
    from trajgen.core.solver import solve
    from trajgen.tables import read_goals_csv, write_csv_atomic

    goals = read_goals_csv(args.goals)
    result = solve(goals, tolerance=args.tolerance, max_iterations=args.max_iterations)
    rows = (
        [*goal[:3], *params, bool(ok), float(res), bool(feas), int(it)]
        for goal, params, ok, res, feas, it in zip(
            goals, result.params, result.converged, result.residual, result.feasible,
            result.iterations)
    )
    write_csv_atomic(args.output, SOLVE_COLUMNS, rows)
    n, ok = len(goals), int(result.converged.sum())
    print(f"solved {n} goals: {ok} converged, {n - ok} not converged, "
          f"{int(result.feasible.sum())} feasible -> {args.output}", file=sys.stderr)
    return 0


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shard must be I/N, e.g. 0/4, got {text!r}") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"shard must satisfy 0 <= I < N, got {text!r}")
    return index, count


def _cmd_lut(args: argparse.Namespace) -> int:
    from trajgen.offline import lut
    from trajgen.offline.grid import grid_from_specs, grid_from_toml

    if args.merge:
        meta = lut.merge_lut(args.parts or lut.default_parts_dir(args.output), args.output,
                             keep_parts=args.keep_parts)
        _print_lut_counts(meta, args.output)
        return 0
    specs = {name: getattr(args, name) for name in ("x", "y", "theta", "kappa0", "kappa_f")}
    if args.config:
        grid = grid_from_toml(args.config)
        overrides = {k: v for k, v in specs.items() if v is not None}
        if overrides:
            grid = grid_from_specs({**{n: a["spec"] for n, a in grid.to_dict().items()}, **overrides})
    else:
        grid = grid_from_specs(specs)
    print(f"lut: {grid.size:,} goals {grid.shape} in chunks of {args.chunk_size:,}", file=sys.stderr)
    meta = lut.build_lut(grid, args.output, parts=args.parts, chunk_size=args.chunk_size,
                         workers=args.workers, shard=args.shard, progress=not args.quiet,
                         keep_parts=args.keep_parts,
                         settings=lut.SolverSettings(args.tolerance, args.max_iterations))
    if meta is None:
        print(f"lut: shard {args.shard[0]}/{args.shard[1]} done; merge with "
              f"`trajgen lut --merge -o {args.output}` once every shard has finished", file=sys.stderr)
        return 0
    _print_lut_counts(meta, args.output)
    return 0


def _print_lut_counts(meta: dict, output: Path) -> None:
    c = meta["counts"]
    wall = meta["seconds"]["wall"]
    took = f" in {wall:.1f} s" if wall is not None else ""
    print(f"lut: {c['goals']:,} goals{took}: {c['valid']:,} valid, {c['invalid']:,} invalid "
          f"(no solution found), {c['feasible']:,} feasible, {c['infeasible']:,} valid but "
          f"infeasible -> {output}", file=sys.stderr)


GENERATE_COLUMNS = ("x", "y", "theta", "kappa0", "kappa1", "kappa2", "kappa3", "arc_length",
                    "error_x", "error_y", "error_theta", "in_domain", "feasible", "converged")


def _cmd_generate(args: argparse.Namespace) -> int:
    from trajgen.engine.planner import Planner
    from trajgen.tables import read_goals_csv, write_csv_atomic

    goals = read_goals_csv(args.goals)
    planner = Planner.load(args.model)
    plan = planner.generate(goals, num_samples=args.num_samples if args.states else 0,
                            refine_steps=args.refine_steps)
    rows = ([*goal[:3], *params, *err, bool(a), bool(b), bool(c)] for goal, params, err, a, b, c in
            zip(goals, plan.params, plan.endpoint_error, plan.in_domain, plan.feasible, plan.converged))
    write_csv_atomic(args.output, GENERATE_COLUMNS, rows)
    if args.states:
        write_csv_atomic(args.states, ("goal", "s", "x", "y", "theta", "kappa"),
                         ([i, *state] for i, states in enumerate(plan.states) for state in states))
    print(f"generated {len(goals)} trajectories: {int(plan.converged.sum())} within 1 mm / 1 mrad, "
          f"{int((~plan.in_domain).sum())} outside the trained domain -> {args.output}",
          file=sys.stderr)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from trajgen.offline import train

    config = train.default_train_config(epochs=args.epochs, seed=args.seed,
                                        centres_per_region=args.centres)
    result = train.train(args.lut, args.output, config, workdir=args.workdir,
                         progress=not args.quiet)
    last = result.log[-1]
    print(f"train: {result.seconds:.0f} s, {last['stage']} epoch {last['epoch']}: train MSE "
          f"{last['train_mse']:.3e}, validation MSE {last['val_mse']:.3e} -> {args.output}",
          file=sys.stderr)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from trajgen.model.artifact import bundled_model_dir, load_model
    from trajgen.offline.evaluate import evaluate

    model_dir = args.model or bundled_model_dir()
    config, params, metadata = load_model(model_dir)
    report = evaluate(config, params, metadata, args.output, lut_path=args.lut,
                      set_w_size=args.set_w, seed=args.seed)
    p, w = report["set_p"]["mean"], report["set_w"]["mean"]
    print(f"evaluate {model_dir}: set P mean |error| x {p['x']:.4f} m, y {p['y']:.4f} m, theta "
          f"{p['theta']:.4f} rad; set W x {w['x']:.4f} m, y {w['y']:.4f} m, theta "
          f"{w['theta']:.4f} rad -> {args.output}/report.md", file=sys.stderr)
    return 0


def _serve_overrides(args: argparse.Namespace) -> dict:
    """Settings from the flags that were given (the rest come from TRAJGEN_* or defaults)."""
    out: dict = {}
    for flag, key in (("host", "host"), ("model", "model"), ("drain_grace_s", "drain_grace_s"),
                      ("compile_cache_dir", "compile_cache_dir"), ("kernels", "kernels"),
                      ("cpu_async_dispatch", "cpu_async_dispatch"),
                      ("colocate_threads", "colocate_threads"), ("event_loop", "event_loop")):
        if getattr(args, flag) is not None:
            out[key] = getattr(args, flag)
    groups = {"http": {"port": args.http_port, "cors_origins": args.cors_origin},
              "grpc": {"port": args.grpc_port},
              "batcher": {"max_batch_rows": args.max_batch_rows, "max_delay_s": args.max_delay_s,
                          "max_queue_rows": args.max_queue_rows,
                          "default_timeout_s": args.default_timeout_s,
                          "inline_max_rows": args.inline_max_rows}}
    for group, values in groups.items():
        given = {k: v for k, v in values.items() if v is not None}
        if given:
            out[group] = given
    return out


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from pydantic import ValidationError

    from trajgen.config import Settings
    from trajgen.engine import COMPILED, loops
    from trajgen.engine.planner import Planner, set_cpu_async_dispatch
    from trajgen.transports.service import Ports, run_service

    try:
        settings = Settings(**_serve_overrides(args))
    except ValidationError as exc:
        raise InvalidRequest(f"bad settings: {exc}") from None
    event_loop = loops.resolve(settings.event_loop)  # before loading: "uvloop" may be missing
    set_cpu_async_dispatch(settings.cpu_async_dispatch)  # before JAX starts its backend
    try:
        planner = Planner.load(settings.model, kernels=settings.kernels)
    except ValueError as exc:  # kernels="native" where they are unavailable
        raise InvalidRequest(str(exc)) from None

    engines: list = []

    def on_ports(ports: Ports, engine: object) -> None:
        engines.append(engine)
        print(f"trajgen serve: REST on http://{settings.host}:{ports.http}, gRPC on "
              f"{settings.host}:{ports.grpc} ({event_loop} event loop, batcher "
              f"{'compiled' if COMPILED['batcher'] else 'from its Python source'}); warming up",
              file=sys.stderr, flush=True)

    def on_ready() -> None:
        print("trajgen serve: ready", file=sys.stderr, flush=True)

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await run_service(settings, planner, stop=stop, on_ports=on_ports, on_ready=on_ready)

    loops.run(serve(), event_loop)
    summary = f" ({_drain_summary(engines[0])})" if engines else ""
    print(f"trajgen serve: drained, exiting{summary}", file=sys.stderr, flush=True)
    return 0


def _drain_summary(engine) -> str:
    """Requests the engine answered OK, and accepted ones its drain failed, over its lifetime.

    Read from the engine's request counter: outcome "NotReady" is raised only by the batcher for
    work it had admitted (the engine checks readiness itself first, label "not_ready"), which
    is exactly what the drain did not finish within drain_grace_s.
    """
    counts = engine.metrics.requests.outcomes()
    return (f"{counts.get('ok', 0)} requests answered OK, {counts.get('NotReady', 0)} accepted "
            "requests dropped")


def _cmd_bench(args: argparse.Namespace) -> int:
    import json

    from trajgen.engine.benchmark import planner_throughput
    from trajgen.engine.planner import Planner, Variant, set_cpu_async_dispatch
    from trajgen.offline.evaluate import set_p

    set_cpu_async_dispatch()  # as `trajgen serve` runs by default
    planner = Planner.load(args.model)
    variant = Variant(num_samples=args.num_samples, jacobians=args.jacobians,
                      refine_steps=args.refine_steps)
    variant.check()
    result = planner_throughput(planner, set_p(), variant, repeats=args.repeats)
    if args.json:
        print(json.dumps(result, indent=2))
        return EXIT_OK
    print(f"set P, {result['goals']} goals (bucket {result['bucket']}), {args.num_samples} states, "
          f"jacobians {args.jacobians}, refine_steps {args.refine_steps}; {result['device']}")
    print(f"  median {result['median_ms']:.3f} ms = {result['hz']:,.0f} calls/s = "
          f"{result['goals_per_s']:,.0f} goals/s (best {result['best_ms']:.3f} ms, p90 "
          f"{result['p90_ms']:.3f} ms, {result['repeats']} calls); first call "
          f"{result['compile_s']:.2f} s (compilation)")
    return EXIT_OK


def _add_solver_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tolerance", type=float, default=SOLVER_TOLERANCE,
                        help="converged when max |endpoint residual| <= this (m, rad); "
                             "default %(default)g")
    parser.add_argument("--max-iterations", type=int, default=SOLVER_MAX_ITERATIONS,
                        help="Newton iterations per initial guess; default %(default)s")


def build_parser() -> argparse.ArgumentParser:
    from trajgen import __version__
    from trajgen.offline.grid import PAPER_GRID_SPEC
    from trajgen.engine.benchmark import DEFAULT_REPEATS
    from trajgen.offline.lut import DEFAULT_CHUNK_SIZE

    parser = argparse.ArgumentParser(
        prog="trajgen",
        description="Cubic-spiral trajectory generation for car-like robots (IRBFN): "
                    "exact solver, look-up tables, training, evaluation and the planning service.")
    parser.add_argument("--version", action="version", version=f"trajgen {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "serve", help="run the REST + gRPC planning service",
        description="Run the planning service (REST and gRPC, one process, one engine) on the "
                    "bundled model or --model. Every setting can also come from TRAJGEN_* "
                    "environment variables (nested groups with __, e.g. TRAJGEN_HTTP__PORT, "
                    "TRAJGEN_BATCHER__MAX_QUEUE_ROWS); TRAJGEN_API_TOKEN turns bearer-token auth "
                    "on. Flags win over the environment. SIGTERM/SIGINT: readiness 503, health "
                    "NOT_SERVING, queued work finishes, exit 0.")
    p.add_argument("--host", help="bind address (default 0.0.0.0)")
    p.add_argument("--http-port", type=int, help="REST port (default 8000; 0 = any free port)")
    p.add_argument("--grpc-port", type=int, help="gRPC port (default 50051; 0 = any free port)")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument("--max-batch-rows", type=int, help="goal rows per device execution")
    p.add_argument("--max-delay-s", type=float,
                   help="batching delay, seconds (default 0: dispatch as soon as the device is "
                        "free; rows queued meanwhile share the next execution)")
    p.add_argument("--max-queue-rows", type=int, help="queue bound in goal rows (then 429)")
    p.add_argument("--default-timeout-s", type=float, help="deadline of requests without one")
    p.add_argument("--inline-max-rows", type=int,
                   help="batches of at most this many rows run on the event loop when the device "
                        "is idle (default 0: never; see docs/service.md)")
    p.add_argument("--drain-grace-s", type=float, help="SIGTERM: time to finish queued work")
    p.add_argument("--compile-cache-dir", type=Path,
                   help="persistent JAX compilation cache: restarts skip compiling (created if "
                        "missing; must be writable by the service and by nobody else)")
    p.add_argument("--kernels", choices=KERNEL_CHOICES,
                   help="planner implementation: the native CPU kernels, pure JAX, or auto "
                        "(native where built and on the CPU; the default)")
    p.add_argument("--cpu-async-dispatch", action=argparse.BooleanOptionalAction, default=None,
                   help="JAX's asynchronous dispatch on the CPU backend (default off: a planner "
                        "call runs on the thread that makes it)")
    p.add_argument("--colocate-threads", action=argparse.BooleanOptionalAction, default=None,
                   help="pin the event loop and the batcher's device thread to one CPU (Linux; "
                        "default off): faster for small requests where the process has its CPUs "
                        "to itself")
    p.add_argument("--event-loop", choices=EVENT_LOOP_CHOICES,
                   help="asyncio event loop: uvloop, asyncio's own, or auto (uvloop where "
                        "installed; the default)")
    p.add_argument("--cors-origin", action="append", metavar="ORIGIN",
                   help="allow this origin (repeatable; default: CORS off)")
    p.set_defaults(run=_cmd_serve)

    p = sub.add_parser("solve", help="solve goals from a CSV file exactly (damped Newton, float64)",
                       description="Solve each goal of GOALS.csv exactly. Input header: "
                                   "x,y,theta[,kappa0,kappa_f]. Output columns: "
                                   + ",".join(SOLVE_COLUMNS) + " (kappa0 and kappa3 are the goal's "
                                   "start and end curvature). Goals without a solution are written "
                                   "with converged=false. Bad input exits with status 2 and "
                                   "writes nothing.")
    p.add_argument("goals", type=Path, help="input CSV with a header row")
    p.add_argument("-o", "--output", type=Path, required=True, help="output CSV")
    _add_solver_options(p)
    p.set_defaults(run=_cmd_solve)

    p = sub.add_parser(
        "generate", help="generate trajectories with the trained IRBFN",
        description="Generate trajectories for the goals of GOALS.csv (header x,y,theta[,kappa0,"
                    "kappa_f]) with the model. Output columns: " + ",".join(GENERATE_COLUMNS) +
                    " (error_* = |endpoint - goal|; converged = within 1 mm / 1 mrad).")
    p.add_argument("goals", type=Path, help="input CSV with a header row")
    p.add_argument("-o", "--output", type=Path, required=True, help="output CSV, one row per goal")
    p.add_argument("--states", type=Path, help="also write sampled states (goal,s,x,y,theta,kappa)")
    p.add_argument("--num-samples", type=int, default=100, help="states per trajectory (default 100)")
    p.add_argument("--refine-steps", type=int, default=0,
                   help="Newton steps after the network (default 0: raw network)")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.set_defaults(run=_cmd_generate)

    p = sub.add_parser(
        "lut", help="build a look-up table of exact solutions over a goal grid",
        description="Solve a grid of goals and store goal -> params (.npz plus a .json sidecar). "
                    "Axes are START:STOP:STEP (stop inclusive) or one VALUE; numbers may use pi, "
                    "e.g. -pi/2:pi/2:pi/32. The default is the paper's grid (3,996,993 goals). "
                    "Chunks are written to OUTPUT.parts/ as they finish; rerunning the same command "
                    "resumes. With --shard I/N several machines share one parts directory; "
                    "then run --merge.")
    for name, spec in PAPER_GRID_SPEC.items():
        flag = "--" + name.replace("_", "-")
        p.add_argument(flag, dest=name, default=None, metavar="SPEC",
                       help=f"axis {name} (default {spec})")
    p.add_argument("--config", type=Path, help="TOML file with a [grid] table (flags override it)")
    p.add_argument("-o", "--output", type=Path, required=True, help="merged LUT file (.npz)")
    p.add_argument("--parts", type=Path, help="chunk directory (default OUTPUT.parts)")
    p.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE,
                   help="goals per chunk (default %(default)s)")
    p.add_argument("--workers", type=int, help="processes (default: one per core on CPU)")
    p.add_argument("--shard", type=_parse_shard, default=(0, 1), metavar="I/N",
                   help="build only every N-th chunk starting at I (default 0/1: all)")
    p.add_argument("--merge", action="store_true", help="only merge a complete parts directory")
    p.add_argument("--keep-parts", action="store_true", help="keep the chunks after merging")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_solver_options(p)
    p.set_defaults(run=_cmd_lut)

    p = sub.add_parser(
        "train", help="train an IRBFN on a look-up table",
        description="Train the IRBFN on a LUT built by `trajgen lut`: centres on the data, "
                    "per-region least squares for the heads, then optional Adam epochs. Checkpoints "
                    "and logs (train_log.csv, loss.png) go to the work directory; rerunning the "
                    "same command resumes. The defaults reproduce the bundled model.")
    p.add_argument("--lut", type=Path, default=Path("data/lut-paper.npz"),
                   help="LUT file (default %(default)s)")
    p.add_argument("-o", "--output", type=Path, required=True, help="model directory to write")
    p.add_argument("--workdir", type=Path, help="checkpoints and logs (default OUTPUT.work)")
    p.add_argument("--epochs", type=int, default=None, help="Adam epochs after least squares")
    p.add_argument("--centres", type=int, default=None, help="kernel centres per region")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_cmd_train)

    p = sub.add_parser(
        "evaluate", help="evaluate a model against the paper's tables",
        description="Reproduce the paper's Table II (set P), a wide random set W, the paper's "
                    "bound and Fig. 3 with a model; writes report.json, report.md and PNGs.")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument("-o", "--output", type=Path, default=Path("artifacts/evaluation"),
                   help="report directory (default %(default)s)")
    p.add_argument("--lut", type=Path, default=Path("data/lut-paper.npz"),
                   help="training LUT for the bound (skipped if missing; default %(default)s)")
    p.add_argument("--set-w", type=int, default=5000, help="size of set W (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of set W (default %(default)s)")
    p.set_defaults(run=_cmd_evaluate)

    p = sub.add_parser(
        "bench", help="time the planner on this machine (the paper's benchmark)",
        description="Time the compiled planner on the paper's set P (500 goals, fresh noise per "
                    "call) on this machine's default JAX device. The full benchmarks, side by "
                    "side with their baselines, are the scripts in bench/ of the repository.")
    p.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    p.add_argument("--num-samples", type=int, default=DEFAULT_NUM_SAMPLES,
                   help="states per trajectory (default %(default)s)")
    p.add_argument("--jacobians", action="store_true", help="also compute Jacobians")
    p.add_argument("--refine-steps", type=int, default=0, help="Newton steps after the network")
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                   help="timed calls (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(run=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except InvalidRequest as exc:
        print(f"trajgen {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrajgenError as exc:
        print(f"trajgen {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print(f"trajgen {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
