"""Process-wide numeric settings of torch, applied once where a process starts."""

from __future__ import annotations


def flush_denormals(on: bool = True) -> None:
    """Treat denormal floats as zero (``on``) in this thread and every thread it starts.

    Measured: a stage-1 training step of the partly trained model took 1.25 s with
    denormals (the gradients of sharp attention) and 0.57 s without, on this CPU. Worker
    threads inherit the floating-point environment when they are created, so this must
    run before the first parallel torch operation. ``on=False`` restores IEEE arithmetic
    in this thread (threads already started keep the setting they inherited).
    """
    import torch

    torch.set_flush_denormal(on)
