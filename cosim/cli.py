"""The ``cosim`` command: a thin layer that parses, loads and calls the library.

Library code raises typed errors from :mod:`cosim.errors`; only ``main`` turns them
into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from cosim.config import Scenario, load_scenario, parse_override
from cosim.errors import CosimError


def _scenario(args: argparse.Namespace) -> Scenario:
    overrides = dict(parse_override(text) for text in getattr(args, "set", None) or [])
    return load_scenario(args.scenario, overrides)


def _validate(args: argparse.Namespace) -> int:
    s = _scenario(args)
    net, traffic, agents, lidar = s.network, s.traffic, s.agents, s.lidar
    mix = ", ".join(f"{k} {v:g}" for k, v in traffic.mix.items())
    print(f"{s.name}: {net.kind}, {net.lanes} lane(s) each way, "
          f"{'buildings' if net.buildings else 'no buildings'}, {s.frame_rate_hz:g} Hz")
    print(f"  traffic: {traffic.vehicles_per_hour:g} veh/h per entry, mix {mix}, "
          f"CAV share {traffic.cav_share:g}")
    print(f"  agents: ego {agents.ego}, comm range {agents.comm_range_m:g} m, "
          f"at most {agents.max_agents} agents")
    print(f"  lidar: {lidar.beams} beams x {lidar.azimuth_steps} steps = {lidar.rays} rays, "
          f"range {lidar.range_m:g} m")
    print(f"  evaluation: +-{s.evaluation.range_m:g} m, IoU {s.evaluation.iou_thresholds}")
    return 0


def _dataset(args: argparse.Namespace) -> int:
    from cosim.dataset import export

    s = _scenario(args)
    summary = export(s, Path(args.out), frames=args.frames, seed=args.seed,
                     progress=not args.quiet)
    print(f"wrote {summary.frames} frames to {summary.directory}: "
          f"{summary.multi_agent_frames} with 3+ agents, "
          f"{summary.only_cav_objects} object-frames seen only by a CAV")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cosim", description=__doc__.splitlines()[0])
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
