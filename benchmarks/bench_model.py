"""CoCMT speed on CPU: stage 1 batched over 5 agents and stage 2 fusion, per preset.

Prints a table of ms per frame (median of the repeats) beside parameter counts and
FLOPs counted by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions,
attention; element-wise work is not counted), and the GFLOP/s each reaches against
the machine's own peak, measured first: a 2048^3 matmul and a 3x3 64->64 convolution
over 5 x 128 x 128, in fp32 and bf16, with the instruction set oneDNN dispatches to.
The clouds are LiDAR-like: most points on the ground, denser near the sensor, the rest
on car-sized boxes.

    .venv/bin/python benchmarks/bench_model.py [--presets cpu paper] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from cocmt import SetLoss, build_model, deep_supervision_loss
from cocmt.config import PRESETS


def lidar_like_cloud(rng: np.random.Generator, points: int, range_m: float) -> np.ndarray:
    """(points, 4) float32: 80 % ground (range ~ 1/r density), 20 % on 30 box surfaces."""
    n_ground = int(points * 0.8)
    r = np.exp(rng.uniform(np.log(3.0), np.log(range_m * 1.3), n_ground))
    a = rng.uniform(-np.pi, np.pi, n_ground)
    ground = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(-1.8, 0.03, n_ground)]
    centres = rng.uniform(-range_m * 0.8, range_m * 0.8, (30, 2))
    which = rng.integers(0, 30, points - n_ground)
    local = (rng.random((points - n_ground, 3)) - 0.5) * [4.5, 1.9, 1.5]
    boxes = np.c_[centres[which] + local[:, :2], local[:, 2] - 1.05]
    xyz = np.concatenate([ground, boxes])
    return np.c_[xyz, rng.random(points)].astype(np.float32)


def timed_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(min, median) ms. On a shared machine the minimum is the better estimate of the
    uncontended cost; a median far above it says the cores were busy."""
    fn()  # warm-up (allocator, oneDNN kernels)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return min(times), statistics.median(times)


def gflops(fn: Callable[[], object]) -> float:
    counter = FlopCounterMode(display=False)
    # Grad mode on: the counter's module tracker trips over parameters sliced under no_grad.
    with torch.enable_grad(), counter:
        fn()
    return counter.get_total_flops() / 1e9


def matrix_flags() -> str:
    """The CPU's matrix and low-precision extensions as Linux lists them (AMX tiles,
    AVX-512 BF16 and VNNI): what bf16 can be fast on."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return "unknown (no /proc/cpuinfo)"
    flags = sorted({f for line in text.splitlines() if line.startswith("flags")
                    for f in line.split(":", 1)[1].split()
                    if f.startswith(("amx", "avx512_bf16", "avx512_vnni", "avx_vnni"))})
    return ", ".join(flags) or "none (no AMX, no AVX-512 BF16 or VNNI)"


def peaks(repeats: int = 5) -> dict[str, float]:
    """GFLOP/s of a 2048^3 matmul and a 3x3 conv (64 -> 64 channels, 5 x 128 x 128) in
    fp32 and bf16 on this machine, with the current torch threads."""
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    x, w = torch.randn(5, 64, 128, 128), torch.randn(64, 64, 3, 3)
    conv_flop = 2 * 5 * 64 * 64 * 9 * 128 * 128
    out = {}
    for dtype in (torch.float32, torch.bfloat16):
        name = "fp32" if dtype == torch.float32 else "bf16"
        ad, bd, xd, wd = a.to(dtype), b.to(dtype), x.to(dtype), w.to(dtype)
        ms, _ = timed_ms(lambda: ad @ bd, repeats)
        out[f"matmul {name}"] = 2 * n ** 3 / ms / 1e6
        ms, _ = timed_ms(lambda: torch.nn.functional.conv2d(xd, wd, padding=1), repeats)
        out[f"conv3x3 {name}"] = conv_flop / ms / 1e6
    return out


def params_m(module: torch.nn.Module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


def bench(name: str, agents: int, points: int, k: int, repeats: int, train: bool) -> list[tuple]:
    cfg = PRESETS[name]()
    model = build_model(cfg, 0).eval()
    rng = np.random.default_rng(0)
    clouds = [lidar_like_cloud(rng, points, cfg.range_xy_m) for _ in range(agents)]
    poses = [np.eye(4)] + [np.array([[1, 0, 0, 8.0 * i], [0, 1, 0, 3.0], [0, 0, 1, 0], [0, 0, 0, 1]])
                           for i in range(1, agents)]
    rows = []
    with torch.no_grad():
        det = model.detect(clouds)
        msgs = [model.message(det, i, k=k, pose=poses[i], agent_id=i, frame=0) for i in range(agents)]
        stage1 = lambda: model.detect(clouds)  # noqa: E731
        fusion = lambda: model.fuse(msgs[0], msgs[1:])  # noqa: E731
        rows.append((name, f"stage 1, {agents} agents x {points // 1000}k pts", params_m(model.detector),
                     gflops(stage1), *timed_ms(stage1, repeats)))
        rows.append((name, f"fusion, {agents} agents x k={k}", params_m(model.fusion),
                     gflops(fusion), *timed_ms(fusion, max(repeats, 5))))
        post = lambda: model.boxes(model.fuse(msgs[0], msgs[1:]))  # noqa: E731
        rows.append((name, "fusion + post-processing (NMS)", params_m(model.fusion), gflops(post),
                     *timed_ms(post, max(repeats, 5))))
    if train:
        model.train()
        loss = SetLoss(classification=cfg.classification)
        targets = [torch.tensor([[10.0, 5.0, -1.0, 4.5, 1.9, 1.5, 0.2]] * 20)]
        opt = torch.optim.AdamW(model.parameters(), lr=2e-4)

        def step() -> None:
            d = model.detect(clouds)
            m = [model.message(d, i, k=cfg.fusion_queries, pose=poses[i], agent_id=i, frame=0)
                 for i in range(agents)]
            f = model.fuse(m[0], m[1:])
            terms = deep_supervision_loss(loss, d.layer_codes[:, :1], d.layer_logits[:, :1], f.layer_codes,
                                          f.layer_logits, f.valid, targets)
            opt.zero_grad()
            terms.total.backward()
            opt.step()

        rows.append((name, f"train step, 1 frame ({agents} clouds, k={cfg.fusion_queries})",
                     params_m(model), gflops(step), *timed_ms(step, repeats)))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"], choices=sorted(PRESETS))
    parser.add_argument("--threads", type=int, nargs="+", default=[2])
    parser.add_argument("--agents", type=int, default=5)
    parser.add_argument("--points", type=int, default=40_000)
    parser.add_argument("--k", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train", action="store_true", help="also time one training step (cpu preset)")
    args = parser.parse_args(argv)
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name in args.presets:
            repeats = args.repeats if name != "paper" else max(2, args.repeats // 2)
            rows += [(threads, *r) for r in
                     bench(name, args.agents, args.points, args.k, repeats, args.train and name != "paper")]
    print(f"torch {torch.__version__}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"oneDNN dispatches to {torch.backends.cpu.get_cpu_capability()}; "
          f"matrix extensions: {matrix_flags()}")
    peak = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        peak[threads] = peaks()
        print(f"peak with {threads} threads, GFLOP/s: " + ", ".join(
            f"{k} {v:.0f}" for k, v in peak[threads].items()))
    print(f"{'thr':>3} {'preset':<7} {'what':<44} {'params M':>9} {'GFLOP':>8} {'min ms':>9} {'median':>9}"
          f" {'GFLOP/s':>8} {'of fp32 / bf16 matmul':>22}")
    for threads, name, what, p, f, lo, med in rows:
        rate = f / lo * 1e3
        share = (f"{rate / peak[threads]['matmul fp32']:.0%} / "
                 f"{rate / peak[threads]['matmul bf16']:.0%}")
        print(f"{threads:>3} {name:<7} {what:<44} {p:>9.2f} {f:>8.2f} {lo:>9.1f} {med:>9.1f}"
              f" {rate:>8.1f} {share:>22}")
    for name in args.presets:
        c = PRESETS[name]()
        print(f"{name}: grid {c.grid_size}x{c.grid_size} ({c.pillar_m} m), tokens {c.token_grid_size}^2, "
              f"Q={c.num_queries}, decoder {c.decoder_layers}, backbone {c.backbone_layers} x "
              f"{c.backbone_channels}, N={c.fusion_queries}, L={c.max_agents}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
