"""The paper's three fleets on the held-out intersection frames, ideal channel, k = 50.

- ``V2V-L``: every agent carries a roof LiDAR and runs CMT-L (the shipped checkpoint);
- ``V2V-C``: every agent, the ego included, carries four cameras and runs CMT-C
  (``model.camera_checkpoint``), whose queries the same fusion takes;
- ``V2V-H``: each vehicle's sensor drawn from the seed, half LiDAR, half cameras, the ego
  drawn as any other (``agents.modality``). As the paper builds V2V-H, the fusion is
  V2V-L's and the camera agents' detector is CMT-C's single-agent stage.

Each table gives no fusion, late fusion (plain and merging NMS) and CoCMT, AP@0.3/0.5/0.7
pooled over the test seeds' frames, and the Mb each sends per CAV message. No fusion in
V2V-L and V2V-C is the single-agent AP of CMT-L and CMT-C on the same frames.

    .venv/bin/python benchmarks/bench_modality.py [--frames 100] [--seeds 200-204]
        [--fleets L,C,H] [--set KEY.PATH=VALUE ...]
"""

from __future__ import annotations

import argparse

from common import IDEAL_CHANNEL, SCENARIO, TEST_SEEDS, parse_seeds, run_seeds

from cosim.core.config import load_scenario, parse_override

METHODS = ("no_fusion", "late", "late_merged", "cocmt")
KEYS = {"ap30": "0.3", "ap50": "0.5", "ap70": "0.7"}   # summary key -> IoU threshold
FLEETS = {
    "L": ("V2V-L", {"agents.modality.lidar": 1.0, "agents.modality.camera": 0.0,
                    "agents.modality.ego": "lidar"}),
    "C": ("V2V-C", {"agents.modality.lidar": 0.0, "agents.modality.camera": 1.0,
                    "agents.modality.ego": "camera"}),
    "H": ("V2V-H", {"agents.modality.lidar": 0.5, "agents.modality.camera": 0.5,
                    "agents.modality.ego": "fleet"}),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=TEST_SEEDS)
    parser.add_argument("--k", type=int, default=50)
    parser.add_argument("--fleets", default="L,C,H", help="which of L, C, H, in order")
    parser.add_argument("--set", action="append", default=[], type=parse_override,
                        metavar="KEY.PATH=VALUE", help="a scenario setting (repeatable)")
    args = parser.parse_args()
    fleets = [f.strip().upper() for f in args.fleets.split(",")]
    unknown = [f for f in fleets if f not in FLEETS]
    if unknown:
        parser.error(f"--fleets: unknown {', '.join(unknown)} (accepted L, C, H)")
    tables = {}
    for key in fleets:
        name, modality = FLEETS[key]
        overrides = {**IDEAL_CHANNEL, "model.k_max": args.k, "run.methods": list(METHODS),
                     **modality, **dict(args.set)}
        scenario = load_scenario(SCENARIO, overrides)
        summary, per_seed = run_seeds(scenario, args.seeds, args.frames, progress=True)
        tables[name] = summary["methods"]
        print(f"\n{name}: {summary['frames']} frames, seeds {summary['seed']}, k = {args.k}")
        print(f"{'method':<13}" + "".join(f"{'AP@' + t:>8}" for t in KEYS.values()) + f"{'Mb/message':>12}")
        for method, m in summary["methods"].items():
            print(f"{method:<13}" + "".join(f"{m[key]:>8.3f}" for key in KEYS)
                  + f"{m['mb_sent_per_message']:>12.3f}")
        print("per seed AP@0.7: " + ", ".join(
            f"{seed} " + "/".join(f"{s['methods'][m]['ap70']:.3f}" for m in METHODS)
            for seed, s in per_seed.items()) + f" ({'/'.join(METHODS)})")
    print(f"\n{'fleet':<7}" + "".join(f"{m + ' AP@.3/.5/.7':>24}" for m in METHODS))
    for name, methods in tables.items():
        print(f"{name:<7}" + "".join(f"{_triple(methods[m]):>24}" for m in METHODS))
    for name, methods in tables.items():
        for key, label in KEYS.items():
            c, late = methods["cocmt"][key], methods["late"][key]
            print(f"{name}: AP@{label} CoCMT > late fusion: {c:.3f} > {late:.3f}: {c > late}")
    if "V2V-L" in tables and "V2V-C" in tables:
        lid, cam = tables["V2V-L"]["no_fusion"], tables["V2V-C"]["no_fusion"]
        print(f"single agent AP@0.3/0.5/0.7: CMT-L {_triple(lid)}, CMT-C {_triple(cam)}")


def _triple(m: dict) -> str:
    return "/".join(f"{m[key]:.3f}" for key in KEYS)


if __name__ == "__main__":
    main()
