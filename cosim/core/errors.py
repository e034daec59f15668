"""Typed exceptions of the simulator. Only ``cosim.cli`` turns them into exit codes."""

from __future__ import annotations


class CosimError(Exception):
    """Base of every error the simulator raises on bad input or a failed component."""


class UnitError(CosimError, ValueError):
    """A quantity string that is not a number followed by an accepted unit."""


class ConfigError(CosimError):
    """A scenario file that does not validate; names the file and the dotted key path."""

    def __init__(self, message: str, *, source: str | None = None, path: str | None = None):
        self.source = source
        self.path = path
        self.detail = message
        where = ": ".join(p for p in (source, path) if p)
        super().__init__(f"{where}: {message}" if where else message)


class OutputError(CosimError):
    """An output path that cannot be made a writable directory (a file, read-only, ...)."""


class PacketError(CosimError):
    """A malformed, truncated or inconsistent packet; counted and dropped by the ego."""


class ModelLoadError(CosimError):
    """A model the simulator cannot load: its checkpoint is missing, truncated, foreign or
    of the wrong version (``cocmt.checkpoint.CheckpointError``, re-raised as this at the
    simulator's boundary), or a training run cannot resume from it."""


class SumoError(CosimError):
    """SUMO failed to build the scene or to simulate it."""


class TransportError(CosimError):
    """A Zenoh session could not be opened or an endpoint is unreachable."""
