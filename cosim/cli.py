"""The ``cosim`` command: a thin layer that parses, loads and calls the library.

Library code raises typed errors from :mod:`cosim.core.errors`; only ``main`` turns them
into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from cosim.core import units
from cosim.core.config import Scenario, load_scenario, parse_override, parse_pose_noise
from cosim.core.errors import ConfigError, CosimError
from cosim.core.runtime import END_WITH_PARENT_ENV, end_with_parent, flush_denormals


def _scenario(args: argparse.Namespace) -> Scenario:
    overrides = dict(parse_override(text) for text in getattr(args, "set", None) or [])
    return load_scenario(args.scenario, overrides)


def _validate(args: argparse.Namespace) -> int:
    from cosim import wire

    s = _scenario(args)
    wire.check_codec(s.channel.codec)     # at the default width: the model is not loaded
    net, traffic, agents, lidar = s.network, s.traffic, s.agents, s.lidar
    mix = ", ".join(f"{k} {v:g}" for k, v in traffic.mix.items())
    print(f"{s.name}: {net.kind}, {net.lanes} lane(s) each way, "
          f"{'buildings' if net.buildings else 'no buildings'}, {s.frame_rate_hz:g} Hz")
    print(f"  traffic: {traffic.vehicles_per_hour:g} veh/h per entry, mix {mix}, "
          f"CAV share {traffic.cav_share:g}")
    print(f"  agents: ego {agents.ego}, comm range {agents.comm_range_m:g} m, "
          f"at most {agents.max_agents} agents fused, "
          f"{'every CAV in range' if agents.senders == 'in_range' else 'only those'} on the air "
          f"(at most {agents.cav_slots})")
    noise = agents.pose_noise
    print(f"  time and pose: captures {agents.sync}"
          + (f", CAVs {agents.age_s * 1e3:g} ms older" if agents.age_s else "")
          + (f"; pose error {noise.xy_m:g} m / {math.degrees(noise.yaw_rad):g} deg"
             + (f" + bias {noise.bias_xy_m:g} m / {math.degrees(noise.bias_yaw_rad):g} deg"
                if noise.bias_xy_m or noise.bias_yaw_rad else "")
             if noise.enabled else "; exact poses"))
    print(f"  lidar: {lidar.beams} beams x {lidar.azimuth_steps} steps = {lidar.rays} rays, "
          f"range {lidar.range_m:g} m")
    print(f"  evaluation: +-{s.evaluation.range_m:g} m, IoU {s.evaluation.iou_thresholds}")
    return 0


def _dataset(args: argparse.Namespace) -> int:
    from cosim.learn.dataset import export

    s = _scenario(args)
    figure = None
    if s.camera.enabled:    # matplotlib only where there is something to draw
        from cosim.sim.plots import camera_views as figure
    summary = export(s, Path(args.out), frames=args.frames, seed=args.seed,
                     progress=not args.quiet, camera_figure=figure)
    print(f"wrote {summary.frames} frames to {summary.directory}: "
          f"{summary.multi_agent_frames} with 3+ agents, "
          f"{summary.only_cav_objects} object-frames seen only by a CAV")
    return 0


def _run_overrides(args: argparse.Namespace) -> dict:
    overrides = dict(parse_override(text) for text in args.set or [])
    if args.loss is not None:
        overrides["channel.loss.model"] = "bernoulli"
        overrides["channel.loss.probability"] = args.loss
    if args.latency is not None:
        overrides["channel.latency.fixed"] = args.latency
    if args.pose_noise is not None:
        xy, yaw = parse_pose_noise(args.pose_noise)
        overrides["agents.pose_noise.xy"] = f"{xy:g}m"
        overrides["agents.pose_noise.yaw"] = f"{yaw:g}deg"
    if args.age is not None:
        overrides["agents.age"] = args.age
    if args.bw is not None:
        overrides["run.budget"] = args.bw
    if args.frames is not None:
        overrides["run.frames"] = args.frames
    if args.no_ladder:
        overrides["run.ladder"] = [1.0]
    if args.device is not None:
        overrides["model.device"] = args.device
    return overrides


def _run(args: argparse.Namespace) -> int:
    import time

    from cosim.sim.runner import run

    overrides = _run_overrides(args)
    scenario = load_scenario(args.scenario, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    result = run(scenario, out=out, seed=args.seed, progress=not args.quiet, agents=args.agents,
                 figures=not args.no_figures,
                 invocation={"scenario": str(args.scenario), "overrides": overrides})
    print(format_summary(result.summary))
    print(f"results in {result.directory}")
    return 0


def format_summary(summary: dict) -> str:
    w = max([13] + [len(name) + 1 for name in summary["methods"]])   # the longest name
    lines = [f"{summary['scenario']}: {summary['frames']} frames, seed {summary['seed']}, "
             f"budget {summary['budget_bits'] / 1e6:g} Mb per CAV message",
             f"{'method':<{w}}{'AP@0.3':>8}{'AP@0.5':>8}{'AP@0.7':>8}{'Mb sent':>9}{'Mb dlvd':>9}"
             f"{'items':>7}{'loss':>7}{'coll.':>7}{'late':>7}"]
    for name, m in summary["methods"].items():
        lines.append(f"{name:<{w}}{m['ap30']:>8.3f}{m['ap50']:>8.3f}{m['ap70']:>8.3f}"
                     f"{m['mb_sent_per_message']:>9.3f}{m['mb_delivered_per_message']:>9.3f}"
                     f"{m['items_per_message']:>7.1f}{m['loss_share']:>7.1%}"
                     f"{m['collision_share']:>7.1%}{m['late_share']:>7.1%}")
    ladder = summary.get("ladder", [])
    if len(ladder) > 1:
        names = list(ladder[-1]["methods"])
        lines.append(f"AP@0.7 by budget (the ladder):\n{'Mb':>9}" +
                     "".join(f"{n:>13}" for n in names))
        for point in ladder:
            lines.append(f"{point['budget_bits'] / 1e6:>9.4g}" + "".join(
                f"{point['methods'][n]['ap70']:>13.3f}" for n in names))
    return "\n".join(lines)


def _agent(args: argparse.Namespace) -> int:
    from cosim.sim.agent import serve
    from cosim.sim.weights import load_model
    from cosim.link.transport import Keys, LinkSpec

    overrides = dict(parse_override(t) for t in args.set or [])
    if args.bw is not None:
        overrides["run.budget"] = args.bw
    if args.frames is not None:
        overrides["run.frames"] = args.frames
    if args.no_ladder:
        overrides["run.ladder"] = [1.0]
    scenario = load_scenario(args.scenario, overrides)
    problem = scenario.transport.endpoint_problem(args.connect)
    if problem:
        raise ConfigError(f"--connect: {problem}")
    if not 1 <= args.slot <= scenario.agents.cav_slots:
        raise ConfigError(f"--slot {args.slot}: CAV slots are 1..{scenario.agents.cav_slots}")
    model, _ = load_model(scenario)
    t = scenario.transport
    spec = LinkSpec.joining((args.connect,), t.mode, Keys(t.key_prefix, args.run_id),
                            sender_timeout_s=t.sender_timeout_s,
                            connect_timeout_s=t.connect_timeout_s)
    sent = serve(scenario, args.slot, spec, seed=scenario.seed if args.seed is None else args.seed,
                 frames=scenario.run.frames, budget_bits=scenario.run.budget_bits, model=model)
    print(f"slot {args.slot}: sent {sent} frames")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from cosim.core.files import writable_directory
    from cosim.sim.sweep import sweep

    overrides = dict(parse_override(t) for t in args.set or [])
    scenario = load_scenario(args.scenario, overrides)
    budgets = [b.strip() for b in args.bw.split(",") if b.strip()]
    if not budgets:
        raise ConfigError(f"--bw {args.bw!r}: name at least one budget")
    for b in budgets:  # each point's `cosim run` reads its budget so: refuse one now, not then
        try:
            load_scenario(args.scenario, {**overrides, "run.budget": b})
        except ConfigError as exc:
            raise ConfigError(f"--bw {b}: {exc.detail}") from None
    try:
        losses = [float(x) for x in args.loss.split(",")]
    except ValueError:
        raise ConfigError(f"--loss {args.loss!r}: expected comma-separated probabilities") from None
    if any(not 0 <= x <= 1 for x in losses):
        raise ConfigError(f"--loss {args.loss!r}: probabilities lie in [0, 1]")
    poses = [parse_pose_noise(p, what="--pose-noise")
             for p in args.pose_noise.split(",")]
    ages = []
    for text in args.age.split(","):
        try:
            ages.append(units.duration_s(text.strip()) * 1e3)
        except ValueError as exc:
            raise ConfigError(f"--age {args.age!r}: {exc}") from None
    for a in ages:       # each point's `cosim run` checks its age so: refuse one now
        try:
            load_scenario(args.scenario, {**overrides, "agents.age": f"{a:g}ms"})
        except ConfigError as exc:
            raise ConfigError(f"--age {a:g}ms: {exc.detail}") from None
    extra = [f"--set={t}" for t in args.set or []]
    if args.frames is not None:
        extra += ["--frames", str(args.frames)]
    if args.seed is not None:
        extra += ["--seed", str(args.seed)]
    out = writable_directory(Path(args.out) if args.out else Path("runs") / f"{scenario.name}-sweep")
    if args.scheduler and args.executor != "dask":
        raise ConfigError("--scheduler names a Dask scheduler: give --executor dask with it")
    results = sweep(str(args.scenario), budgets, losses, out, poses=poses, ages_ms=ages,
                    workers=args.workers,
                    executor=args.executor, scheduler=args.scheduler, extra=extra,
                    point_figures=args.point_figures,
                    on_point=lambda p: print(f"done {p.name}", flush=True))
    axes = ["budget_bits", "loss"] + [a for a in ("pose_xy_m", "pose_yaw_deg", "age_ms")
                                      if results[a].nunique() > 1]
    table = results.pivot_table(index=axes, columns="method", values="ap50")
    print(f"AP@0.5 by {', '.join(axes)}:")
    print(table.round(3).to_string())
    print(f"results in {out}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from cosim.learn.training import load_train_config, train

    options = {"stage": args.stage, **dict(parse_override(text) for text in args.option or [])}
    model = dict(parse_override(text) for text in args.model or [])
    cfg = load_train_config(options, model)
    path = train(cfg, [Path(d) for d in args.data], Path(args.out),
                 val=[Path(d) for d in args.val or []], init=Path(args.init) if args.init else None,
                 resume=args.resume, progress=not args.quiet,
                 stop_after_s=args.stop_after_s)
    print(f"model: {path}" if path.exists() else f"stopped; resume with --resume ({args.out})")
    return 0


def _ship(args: argparse.Namespace) -> int:
    from cosim.learn.release import ship

    stages = []
    for text in args.stages:
        name, sep, path = text.partition("=")
        if not sep:
            raise ConfigError(f"ship: {text!r} is not NAME=MODEL.pt")
        stages.append((name.strip(), Path(path)))
    print(f"shipped {ship(stages, Path(args.out), part=args.part)}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with a usage error in one line, as every other error of the command."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cosim", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True)

    def scenario_command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        p.add_argument("scenario", help="scenario YAML file")
        p.add_argument("--set", action="append", metavar="KEY.PATH=VALUE",
                       help="override a scenario value (repeatable)")
        return p

    p = scenario_command("validate", "check a scenario file and print a summary")
    p.set_defaults(func=_validate)

    p = scenario_command("dataset", "simulate frames and write point clouds + ground truth")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_dataset)

    p = scenario_command("run", "run the co-simulation and score every method")
    p.add_argument("--bw", help="budget per CAV message: a size (0.5Mb, 64KB) or a rate "
                   "(5Mbps, divided by the frame rate); a negative one as --bw=-1Mb")
    p.add_argument("--loss", type=float,
                   help="Bernoulli fragment loss probability (collisions come on top)")
    p.add_argument("--latency", help="fixed latency on top of airtime, e.g. 20ms")
    p.add_argument("--pose-noise", help="every agent's pose error per frame: standard "
                   "(0.2 m / 0.2 deg), none, or X/Y in metres / degrees (agents.pose_noise)")
    p.add_argument("--age", help="each CAV captures this long before the ego, e.g. 100ms "
                   "(agents.age)")
    p.add_argument("--frames", type=int)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", help="run directory (default runs/<scenario>-<time>)")
    p.add_argument("--agents", choices=("inline", "spawn", "external"), default="inline",
                   help="CAVs in this process, one process each, or `cosim agent` elsewhere")
    p.add_argument("--no-ladder", action="store_true",
                   help="the budget alone, not the ladder of fractions of it (run.ladder)")
    p.add_argument("--device", choices=("cpu", "cuda"),
                   help="where stage 1 and the fusion run (model.device; default cpu)")
    p.add_argument("--no-figures", action="store_true",
                   help="write the tables only, not the run's PNG figures (a few seconds a run)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run)

    p = scenario_command("agent", "serve one CAV slot of a run hosted elsewhere (--agents external)")
    p.add_argument("--slot", type=int, required=True, help="CAV slot, 1 = nearest CAV")
    p.add_argument("--connect", required=True, help="the run's hub endpoint (transport.listen)")
    p.add_argument("--run-id", required=True, help="the run's transport.run_id")
    p.add_argument("--bw")
    p.add_argument("--frames", type=int)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--no-ladder", action="store_true", help="as the run it joins")
    p.set_defaults(func=_agent)

    p = scenario_command("sweep", "run a grid of budgets x loss rates (x pose errors x "
                         "ages), resumable")
    p.add_argument("--bw", required=True,
                   help="comma-separated budgets as run's --bw, e.g. 0.05Mb,0.1Mb,5Mbps")
    p.add_argument("--loss", default="0", help="comma-separated Bernoulli loss rates")
    p.add_argument("--pose-noise", default="none",
                   help="comma-separated pose errors as run's --pose-noise, e.g. "
                   "none,standard,0.4/0.4")
    p.add_argument("--age", default="0ms",
                   help="comma-separated capture ages as run's --age, e.g. 0ms,50ms,100ms")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", choices=("local", "dask"), default="local")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:8786) for --executor dask; "
                   "default $DASK_SCHEDULER_ADDRESS, else a local cluster of --workers")
    p.add_argument("--frames", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--out")
    p.add_argument("--point-figures", action="store_true",
                   help="every point's run figures too (default: the sweep's curves only)")
    p.set_defaults(func=_sweep)

    p = sub.add_parser("train", help="train CoCMT on datasets written by `cosim dataset`")
    p.add_argument("--data", nargs="+", required=True, help="training dataset directories")
    p.add_argument("--val", nargs="*", help="validation dataset directories")
    p.add_argument("--stage", type=int, choices=(1, 2, 3), required=True,
                   help="1 the detector, 2 the fusion, 3 the feature-map baselines "
                   "(--model map_fusion=true; --option map_part=compressors with map_ratios)")
    p.add_argument("--out", required=True, help="training directory (last.pt, log.csv, model.pt)")
    p.add_argument("--init", help="stage 2: the stage-1 model.pt; stage 1: a model to extend "
                   "(with --model refine_points=N; in stage 2 --model cohead_residual=true)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="training option (steps, batch, lr, warmup_steps, ...)")
    p.add_argument("--model", action="append", metavar="KEY=VALUE",
                   help="ModelConfig override (stage 1, e.g. num_queries=150; with --init, only "
                   "settings that add weights)")
    p.add_argument("--stop-after-s", type=float, default=None,
                   help="checkpoint and stop after this many seconds")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_train)

    p = sub.add_parser("ship", help="the last stage's weights in float16, with every stage's "
                       "training record (the shipped checkpoint)")
    p.add_argument("stages", nargs="+", metavar="NAME=MODEL.pt",
                   help="each stage's model.pt in training order; the last one's weights ship")
    p.add_argument("--out", required=True, help="the checkpoint to write")
    p.add_argument("--part", choices=["fusion", "maps", "camera"], default=None,
                   help="ship one part's weights only, bound to the detector they were "
                        "trained on: the fusion (model.compensated_checkpoint), the "
                        "feature-map baselines' (model.maps_checkpoint) or the camera "
                        "detector (model.camera_checkpoint)")
    p.set_defaults(func=_ship)
    return parser


def _terminated(signum: int, frame: object) -> NoReturn:
    # SIGTERM unwinds like an exception, so open sessions close and a run's socket goes.
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    parent = os.environ.pop(END_WITH_PARENT_ENV, None)   # set by `cosim sweep` for its runs
    if parent:
        end_with_parent(int(parent), signal.SIGTERM)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed in one line
        return exc.code if isinstance(exc.code, int) else 2
    flush_denormals()
    default_sigterm = signal.signal(signal.SIGTERM, _terminated)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except CosimError as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cosim: interrupted", file=sys.stderr)
        return 130
    finally:
        flush_denormals(False)  # a caller in the same process gets IEEE arithmetic back
        signal.signal(signal.SIGTERM, default_sigterm)


if __name__ == "__main__":
    sys.exit(main())
