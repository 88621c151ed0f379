"""The classifier of paper §4 / Fig. 6: conv, batch-norm, ReLU and dropout on the mapped images.

Shape legend: B batch, K descriptor channels, k grid side (32), C classes, H hidden width.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from gwcnn_repro.errors import GWCNNError


class GWCNNClassifier(nn.Module):
    """Conv blocks (3×3 conv → batch-norm → ReLU → 2×2 max-pool), dropout, two FC layers.

    The text gives the layer types of Fig. 6 (convolution, batch normalisation, ReLU, dropout)
    but not their sizes, so we chose them for the data: SHREC'11 has 300–480 training images of
    3 × 32 × 32. Three blocks of 16/32/64 channels take 32×32 to 4×4 (receptive field 22 cells,
    two thirds of the grid) with 23k conv weights; the FC head 1024 → 128 → C adds 130k. A
    probe with 8/16/32 channels and a 512 → 128 head reached 97.5 % (split 16) / 88.8 %
    (split 10) on a fixed grid (docs/facts.md#classifier-probe); wider nets only overfit 480
    images faster. Dropout
    0.5 sits before each FC layer, as in the classic conv-net recipe. The 128-d activation
    after the first FC layer (post-ReLU) is the descriptor used for retrieval (§5 mAP).

    Args:
        in_channels: K.
        n_classes: C.
        grid_size: k; must be divisible by 2**len(channels).
        channels: output channels of each conv block.
        hidden: H, width of the penultimate layer.
        dropout: drop probability before each FC layer.
    """

    def __init__(
        self,
        in_channels: int,
        n_classes: int,
        grid_size: int = 32,
        channels: Sequence[int] = (16, 32, 64),
        hidden: int = 128,
        dropout: float = 0.5,
    ):
        super().__init__()
        if in_channels < 1 or n_classes < 2:
            raise GWCNNError(
                f"classifier needs >= 1 input channel and >= 2 classes, got {in_channels}, "
                f"{n_classes}"
            )
        if grid_size % (2 ** len(channels)) != 0:
            raise GWCNNError(
                f"grid_size {grid_size} is not divisible by 2**{len(channels)} (one max-pool "
                "per conv block)"
            )
        blocks: list[nn.Module] = []
        c_in = in_channels
        for c in channels:
            blocks += [
                nn.Conv2d(c_in, c, 3, padding=1, bias=False),
                nn.BatchNorm2d(c),
                nn.ReLU(inplace=True),
                nn.MaxPool2d(2),
            ]
            c_in = c
        self.features = nn.Sequential(*blocks)
        side = grid_size // 2 ** len(channels)
        self.embed = nn.Sequential(
            nn.Flatten(),
            nn.Dropout(dropout),
            nn.Linear(c_in * side * side, hidden),
            nn.ReLU(inplace=True),
        )
        self.head = nn.Sequential(nn.Dropout(dropout), nn.Linear(hidden, n_classes))
        self.in_channels, self.n_classes, self.grid_size = in_channels, n_classes, grid_size

    def descriptor(self, x: Tensor) -> Tensor:
        """(B,H) penultimate-layer descriptors of images (B,K,k,k), for retrieval."""
        return self.embed(self.features(x))

    def forward(self, x: Tensor) -> Tensor:
        """(B,C) class logits of images (B,K,k,k)."""
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise GWCNNError(
                f"classifier expects images (B,{self.in_channels},k,k), got {tuple(x.shape)}"
            )
        return self.head(self.descriptor(x))

    def conv_activations(self, x: Tensor) -> list[Tensor]:
        """Outputs (after ReLU) of each conv block, for feature visualisation (Fig. 9)."""
        acts = []
        h = x
        for m in self.features:
            h = m(h)
            if isinstance(m, nn.ReLU):
                acts.append(h)
        return acts


def weight_penalty(model: nn.Module, l1: float, l2: float) -> Tensor:
    """l1·Σ|w| + l2·Σw² over the conv and linear weights (not biases or batch-norm scales)."""
    total = torch.zeros(())
    for m in model.modules():
        if isinstance(m, nn.Conv2d | nn.Linear):
            w = m.weight
            total = total.to(w.device)
            if l1:
                total = total + l1 * w.abs().sum()
            if l2:
                total = total + l2 * w.square().sum()
    return total
