"""The small networks the project trains (torch; the ``train`` extra).

Both are one U-Net shape, :class:`UNet`: an encoder of four stride-2 stages
(3x3 convolutions, batch norm, ReLU) and a decoder that upsamples (bilinear) and
concatenates the encoder's features back up to ``out_stride``. At 96x96 input:

- :func:`depth_net`: one channel at stride 4 (24x24), log z-depth up to an additive
  constant; :class:`DepthHead` turns it into positive relative depth,
  ``exp(log_depth)``, which is what the exported model outputs (card
  ``output.kind: depth``).
- :func:`landmark_net`: one heatmap of logits per branch name at stride 4 (24x24);
  the peak's sigmoid is the landmark's visibility and the soft-argmax around it
  its position (card ``output.format: heatmaps``, ``visibility: logit``).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812


def _block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """(B, 3, S, S) normalized image -> (B, out_channels, S/out_stride, S/out_stride).

    Args:
        out_channels: channels of the head.
        out_stride: 2, 4 or 8 (the decoder stops there).
        widths: channels of the four encoder stages.
    """

    def __init__(self, out_channels: int, out_stride: int = 2,
                 widths: tuple[int, int, int, int] = (16, 32, 48, 96)) -> None:
        super().__init__()
        if out_stride not in (2, 4, 8):
            raise ValueError(f"out_stride must be 2, 4 or 8, got {out_stride}")
        w = widths
        self.enc = nn.ModuleList([_block(3, w[0], 2), _block(w[0], w[1], 2),
                                  _block(w[1], w[2], 2), _block(w[2], w[3], 2)])
        # decoder stage k upsamples to stride 2**(3-k) ... down to out_stride
        n_dec = {8: 1, 4: 2, 2: 3}[out_stride]
        self.dec = nn.ModuleList()
        c = w[3]
        for k in range(n_dec):
            skip = w[2 - k]
            self.dec.append(_block(c + skip, skip, 1))
            c = skip
        self.head = nn.Conv2d(c, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        for stage in self.enc:
            x = stage(x)
            feats.append(x)
        for k, stage in enumerate(self.dec):
            skip = feats[2 - k]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip], dim=1))
        out: torch.Tensor = self.head(x)
        return out


def depth_net() -> UNet:
    """Log z-depth (up to a constant) at stride 4."""
    return UNet(1, out_stride=4)


def landmark_net(n_names: int) -> UNet:
    """One heatmap of logits per branch name at stride 4."""
    return UNet(n_names, out_stride=4)


class DepthHead(nn.Module):
    """The exported depth model: a :func:`depth_net` whose log depth is made positive
    relative depth, ``exp(clamp(log_depth, -20, 20))``, (B, 1, h, w)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.exp(torch.clamp(self.net(x), -20.0, 20.0))
