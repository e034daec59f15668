"""Bytes of an ETSI CPM against the number of boxes it carries, beside the project's own
messages.

For n boxes: the CPM (``cosim/wire/cpm.py``: originating vehicle, sensor information and
perceived object containers; segmented at the MTU where one CPM would not fit) bare and
as the ``cpm`` method sends it (each segment framed as a type-5 record, 24 B), its
packets and its bytes on the air with the ITS-G5 header stack on every packet
(``channel.stack``, 169 B); the project's box message (late fusion, per-fragment layout)
and a CoCMT message of k = n queries (fp32, with their boxes) the same way. Sizes do not
depend on the values: UPER writes every constrained field at a fixed width.

    .venv/bin/python benchmarks/bench_cpm.py [--counts 0,1,5,10,20,50,100,255]
"""

from __future__ import annotations

import argparse

import numpy as np

from cosim import wire
from cosim.core.config import CodecConfig, StackConfig
from cosim.scene.world import pose_matrix
from cosim.wire.cpm import CPM_OVERHEAD_BYTES, cpm_packets, segment_cpm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="0,1,5,10,20,50,100,255")
    args = parser.parse_args()
    mtu = CodecConfig().mtu_bytes
    stack = int(StackConfig().total_bits // 8)
    rng = np.random.default_rng(0)
    pose = pose_matrix(120.0, -40.0, 1.9, 0.4)
    print(f"MTU {mtu} B, header stack {stack} B a packet\n")
    print("| boxes | CPM B | as sent B | packets | on air B | box message B | on air | "
          "CoCMT k = n B | on air |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in (int(c) for c in args.counts.split(",")):
        boxes = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-1.5, -0.5, n),
                      rng.uniform(3.5, 12, n), rng.uniform(1.6, 2.5, n), rng.uniform(1.4, 3.5, n),
                      rng.uniform(-np.pi, np.pi, n)]
        scores = rng.uniform(0.05, 1, n)
        bare = sum(map(len, segment_cpm(1, 10.0, pose, boxes, scores,
                                        max_bytes=mtu - CPM_OVERHEAD_BYTES)))
        packets = cpm_packets(1, 0, 10.0, pose, boxes, scores, message_id=0, mtu_bytes=mtu)
        sent = sum(map(len, packets))
        row = [n, bare, sent, len(packets), sent + stack * len(packets)]
        for kind in ("box", "query"):
            b = wire.encoded_bits(n, kind=kind, mtu_bytes=mtu) // 8
            packets = max(1, wire.fragment_count(n, kind=kind, mtu_bytes=mtu))
            row += [b, b + stack * packets]
        print("| " + " | ".join(f"{v:,}" for v in row) + " |")


if __name__ == "__main__":
    main()
