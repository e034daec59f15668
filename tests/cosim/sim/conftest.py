"""Process trees of the sweep and agent tests: who is alive below a PID, and their sockets."""

from pathlib import Path

import pytest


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
