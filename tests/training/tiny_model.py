"""A small generated global descriptor for the tests of `vpr models export` (no hub is reachable here)."""

import torch
from torch import nn


class TinyNet(nn.Module):
    """Two convolutions, GeM pooling, a linear head: [B, 3, H, W] -> [B, 24], any H and W."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.conv1 = nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(8, 16, 3, stride=2, padding=1)
        self.head = nn.Linear(16, 24)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)

    def forward(self, x):
        x = torch.relu(self.conv2(torch.relu(self.conv1(x))))
        x = x.clamp(min=1e-6).pow(3).mean((2, 3)).pow(1 / 3)
        return self.head(x)


def not_a_module():
    return "hello"
