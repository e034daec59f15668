"""Parameter initialisation from an injected ``torch.Generator``.

Modules are built inside :func:`seeded_build`, which hides torch's default
initialisation from the global RNG (its state is restored afterwards), then every
parameter is drawn again from the caller's generator: a model is a pure function of
(config, seed). Modules with special starting values (class bias -2.19, MLN as a plain
LayerNorm, uniform reference points) define ``reset_extra_parameters(generator)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import torch
from torch import nn

M = TypeVar("M", bound=nn.Module)


def initialise(module: nn.Module, generator: torch.Generator) -> None:
    """Xavier for linear layers, Kaiming (fan-out, ReLU) for convs, identity norms."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight, generator=generator)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.kaiming_uniform_(m.weight, mode="fan_out", nonlinearity="relu", generator=generator)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d, nn.LayerNorm)):
            if getattr(m, "weight", None) is not None:
                nn.init.ones_(m.weight)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
    for m in module.modules():
        reset = getattr(m, "reset_extra_parameters", None)
        if reset is not None:
            reset(generator)


def seeded_build(factory: Callable[[], M], generator: torch.Generator | int | None) -> M:
    """Build with ``factory()`` and initialise from ``generator`` (a seed or None means seed 0)."""
    if not isinstance(generator, torch.Generator):
        generator = torch.Generator().manual_seed(0 if generator is None else int(generator))
    with torch.random.fork_rng(devices=[]):
        module = factory()
    initialise(module, generator)
    return module
