"""Fixtures of the end-to-end tests: a tiny real CoCMT, a private perception cache, and
process trees (who is alive below a PID, and their sockets)."""

from pathlib import Path

import pytest
import torch

from cocmt.config import ModelConfig
from cocmt.model import build_model


@pytest.fixture(scope="module")
def model():
    """Untrained but real; residual co-heads, as the shipped weights, so the ego's own box
    codes go through the perception cache."""
    torch.manual_seed(0)
    return build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16, score_threshold=0.0,
                                        detection_threshold=0.0, cohead_residual=True), 0).eval()


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


class ProcessTree:
    """Reads /proc (Linux): every live process and its parent, at the time of the call."""

    @staticmethod
    def children() -> dict[int, int]:
        """PID -> parent PID of every live (not zombie) process."""
        tree = {}
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                tree[int(stat.parent.name)] = int(fields[1])
        return tree

    def descendants(self, root: int) -> set[int]:
        tree, found = self.children(), {root}
        while True:
            more = {pid for pid, parent in tree.items() if parent in found} - found
            if not more:
                return found - {root}
            found |= more

    def alive(self, pids) -> set[int]:
        tree = self.children()
        return {p for p in pids if p in tree}

    @staticmethod
    def sockets(pids) -> list[Path]:
        return [f for pid in pids for f in Path("/tmp").glob(f"*-{pid}-*.sock*")]


@pytest.fixture
def processes() -> ProcessTree:
    return ProcessTree()
