"""Small torch modules shared by the tests."""
from __future__ import annotations

import torch


class DepthScale(torch.nn.Module):
    """A learnable global depth scale: ``d -> s d`` (stands in for an upstream depth network)."""

    def __init__(self) -> None:
        super().__init__()
        self.s = torch.nn.Parameter(torch.tensor(1.0))

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        return d * self.s
