"""The channel's physical layer and medium beside published figures.

Three tables, each with the published values it should be read against:

1. SINR for 10 % PER per 802.11p MCS and frame size (NIST error-rate model, as ns-3
   and Veins compute it; WiLabV2Xsim's soft-decision link-level curves beside);
2. per-fragment loss against distance, LOS / NLOSv / NLOS, urban and highway: the mean
   over TR 37.885 shadowing (and, for NLOSv, the blockage draw behind a 3 m truck,
   both antennas below it), for a 1,398 B fragment and a 300 B beacon at 6 Mbps;
3. the medium's capacity per 100 ms: how many 1,398 B fragments at 6 Mbps reach the
   receiver collision-free when N senders always have one to send, back to back
   (scheduled), and with EDCA access (AC_BE), and the share of frames that collide.

    .venv/bin/python benchmarks/bench_phy.py [--draws 4000] [--frames 300]
"""

from __future__ import annotations

import argparse

import numpy as np

from cosim.link import phy
from cosim.link.channel import Link, OnAir, Physical
from cosim.link.medium import Medium

MAC_HEADER_BITS = 240.0          # the scenarios' 30 B MAC header
SIZES_B = (190, 300, 550, 1398, 1434)
# (MCS, frame bytes) -> SINR for 10 % PER (dB) as published
NIST_PUBLISHED = {("QPSK 1/2", 300): 6.5, ("QPSK 1/2", 1434): 7.0, ("64-QAM 3/4", 1434): 22.6}
WILAB_PUBLISHED = {("QPSK 1/2", 190): 2.9, ("QPSK 1/2", 550): 3.4}
# urban NLOS, 1,398 B fragment at 6 Mbps: mean loss at 50 / 70 m as published
NLOS_LOSS_PUBLISHED = {"NIST": (0.013, 0.112), "WiLabV2Xsim": (0.0035, 0.046)}
DISTANCES_M = (10, 25, 50, 70, 100, 150, 200, 300, 500)
TRUCK_HEIGHT_M = 3.0
BY_NAME = {m.name: m for m in phy.MCS_TABLE}
CAPACITY_PUBLISHED = {"back to back": 51, "with access, no collisions": 46,
                      "4 senders, CSMA/CA collisions (31 % collide)": 39}


def sinr_table() -> None:
    print("1. SINR (dB) for 10 % PER, by MCS and frame (MPDU) size; published beside")
    print(f"{'rate':>6} {'MCS':<11}" + "".join(f"{str(b) + ' B':>9}" for b in SIZES_B)
          + "   published")
    for mcs in phy.MCS_TABLE:
        cells = [phy.sinr_for_per(0.1, 8 * b, mcs.rate_bps) for b in SIZES_B]
        notes = [f"NIST {v} dB @ {b} B" for (name, b), v in NIST_PUBLISHED.items()
                 if name == mcs.name]
        notes += [f"WiLab {v} dB @ {b} B" for (name, b), v in WILAB_PUBLISHED.items()
                  if name == mcs.name]
        print(f"{mcs.rate_bps / 1e6:>5g}M {mcs.name:<11}" + "".join(f"{c:>9.2f}" for c in cells)
              + ("   " + "; ".join(notes) if notes else ""))
    gaps = [abs(phy.sinr_for_per(0.1, 8 * b, BY_NAME[name].rate_bps) - v)
            for (name, b), v in NIST_PUBLISHED.items()]
    print(f"largest gap to the NIST model's published points: {max(gaps):.2f} dB")


def mean_loss(model: Physical, d: float, condition: str, payload_bytes: int,
              shadow: np.ndarray, block: np.ndarray) -> float:
    """Mean PER over the given shadowing and blockage draws (the same at every distance)."""
    air = OnAir(np.array([8.0 * payload_bytes + MAC_HEADER_BITS]), 6e6, np.zeros(1))
    blocker = TRUCK_HEIGHT_M if condition == "NLOSv" else 0.0
    per = [model.error_rates(Link(d, condition, 1.6, 1.6, blocker, z, b), air)[0]
           for z, b in zip(shadow, block)]
    return float(np.mean(per))


def distance_table(draws: int) -> None:
    print(f"\n2. mean per-fragment loss against distance at 6 Mbps (QPSK 1/2), {draws} "
          "shadowing draws per cell; NLOSv behind a 3 m truck")
    rng = np.random.default_rng(2024)
    shadow, block = rng.standard_normal(draws), rng.standard_normal(draws)
    for environment in ("urban", "highway"):
        model = Physical(environment=environment)
        conditions = ("LOS", "NLOSv", "NLOS") if environment == "urban" else ("LOS", "NLOSv")
        print(f"{environment:<8}{'size':>7}" + "".join(f"{d:>8}m" for d in DISTANCES_M))
        for condition in conditions:
            for size in (1398, 300):
                row = [mean_loss(model, d, condition, size, shadow, block) for d in DISTANCES_M]
                print(f"{condition:<8}{size:>5} B" + "".join(f"{x:>9.2%}" for x in row))
    print("published, urban NLOS 1,398 B at 50 / 70 m: " + "; ".join(
        f"{name} {a:.2%} / {b:.1%}" for name, (a, b) in NLOS_LOSS_PUBLISHED.items()))
    los70 = mean_loss(Physical(), 70.0, "LOS", 1398, shadow, block)
    print(f"a 38-fragment message at 70 m urban LOS arrives whole with probability "
          f"{(1 - los70) ** 38:.4f}")


def capacity(senders: int, access: str, frames: int) -> tuple[float, float]:
    medium = Medium(rate_bps=6e6, header_bits=MAC_HEADER_BITS, access=access)
    got = collided = sent = 0
    for f in range(frames):
        s = medium.schedule([np.full(80, 1398 * 8.0)] * senders, list(range(senders)),
                            seed=0, frame=f)
        within = np.concatenate(s.end_s) <= 0.1
        hit = np.concatenate(s.collided())[within]
        got, collided = got + int((~hit).sum()), collided + int(hit.sum())
        sent += int(within.sum())
    return got / frames, collided / sent


def capacity_table(frames: int) -> None:
    print(f"\n3. 1,398 B fragments delivered collision-free per 100 ms at 6 Mbps, saturated "
          f"senders ({frames} frames)")
    print(f"{'senders':>8}{'scheduled':>11}{'EDCA AC_BE':>12}{'collided':>10}"
          f"{'Bianchi 1-(1-2/17)^(n-1)':>26}")
    for n in (1, 2, 4, 8, 16):
        back, _ = capacity(n, "scheduled", frames)
        edca, share = capacity(n, "edca", frames)
        print(f"{n:>8}{back:>11.1f}{edca:>12.1f}{share:>10.1%}{1 - (1 - 2 / 17) ** (n - 1):>26.1%}")
    print("published: " + "; ".join(f"{k} {v}" for k, v in CAPACITY_PUBLISHED.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=4000, help="shadowing draws per cell")
    parser.add_argument("--frames", type=int, default=300, help="100 ms frames per capacity cell")
    args = parser.parse_args()
    sinr_table()
    distance_table(args.draws)
    capacity_table(args.frames)


if __name__ == "__main__":
    main()
