"""SA-UNet (Guo et al. 2020, "SA-UNet: Spatial Attention U-Net for Retinal Vessel Segmentation").

A 3-level U-Net with ``base_channels`` (16) channels at full resolution, doubling per level
(16, 32, 64, bottleneck 128). Every conv block is ``conv3x3 -> DropBlock -> BatchNorm -> ReLU``
twice; the bottleneck has one spatial-attention block between its two convolutions; up-sampling
is a stride-2 3x3 transposed convolution, as in the paper's reference code. With the defaults the
model has 537,011 parameters (the paper reports 0.54 M).

Input: (B, 1, H, W) float32 image, H and W multiples of 8 (the three poolings). Output: (B, 1, H,
W) logits (apply a sigmoid for the wire probability).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["SAUNetConfig", "SAUNet", "DropBlock2d", "SpatialAttention", "count_parameters",
           "inference_copy"]


@dataclass(frozen=True)
class SAUNetConfig:
    """Architecture: ``base_channels`` at full resolution; DropBlock ``block_size_px`` (7 in the
    paper) and ``drop_prob`` (the fraction of activations dropped while training)."""

    base_channels: int = 16
    block_size_px: int = 7
    drop_prob: float = 0.1

    def __post_init__(self) -> None:
        if self.base_channels < 1 or self.block_size_px < 1 or not 0 <= self.drop_prob < 1:
            raise ValueError(f"invalid SAUNetConfig {self}")


class DropBlock2d(nn.Module):
    """DropBlock (Ghiasi et al. 2018): drops contiguous ``block_size`` squares of a feature map
    while training (identity in eval mode), rescaling the rest to keep the expected sum."""

    def __init__(self, drop_prob: float, block_size: int):
        super().__init__()
        self.drop_prob, self.block_size = float(drop_prob), int(block_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.drop_prob == 0.0:
            return x
        _, _, h, w = x.shape
        block = min(self.block_size, h, w)
        # Seed rate so that about drop_prob of the activations end up inside a dropped block.
        valid = max((h - block + 1) * (w - block + 1), 1)
        gamma = self.drop_prob * h * w / (block * block * valid)
        seeds = (torch.rand_like(x) < gamma).to(x.dtype)
        mask = 1.0 - F.max_pool2d(seeds, block, stride=1, padding=block // 2)
        if block % 2 == 0:
            mask = mask[:, :, :h, :w]
        return x * mask * (mask.numel() / mask.sum().clamp_min(1.0))


class SpatialAttention(nn.Module):
    """Channel-wise max and mean -> 7x7 conv -> sigmoid; the input is multiplied by the map."""

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=False)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """The (B, 1, H, W) attention map in (0, 1)."""
        pooled = torch.cat([x.amax(dim=1, keepdim=True), x.mean(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.conv(pooled))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.attention(x)


def _conv(cin: int, cout: int, cfg: SAUNetConfig) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, padding=1), DropBlock2d(cfg.drop_prob, cfg.block_size_px),
            nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


def _block(cin: int, cout: int, cfg: SAUNetConfig) -> nn.Sequential:
    return nn.Sequential(*_conv(cin, cout, cfg), *_conv(cout, cout, cfg))


class SAUNet(nn.Module):
    """The SA-UNet; see the module docstring for the shapes."""

    def __init__(self, config: SAUNetConfig = SAUNetConfig()):
        super().__init__()
        self.config = config
        c = config.base_channels
        self.enc = nn.ModuleList([_block(1, c, config), _block(c, 2 * c, config),
                                  _block(2 * c, 4 * c, config)])
        self.bottleneck_in = nn.Sequential(*_conv(4 * c, 8 * c, config))
        self.attention = SpatialAttention(7)
        self.bottleneck_out = nn.Sequential(*_conv(8 * c, 8 * c, config))
        self.up = nn.ModuleList([
            nn.ConvTranspose2d(8 * c, 4 * c, 3, stride=2, padding=1, output_padding=1),
            nn.ConvTranspose2d(4 * c, 2 * c, 3, stride=2, padding=1, output_padding=1),
            nn.ConvTranspose2d(2 * c, c, 3, stride=2, padding=1, output_padding=1)])
        self.dec = nn.ModuleList([_block(8 * c, 4 * c, config), _block(4 * c, 2 * c, config),
                                  _block(2 * c, c, config)])
        self.head = nn.Conv2d(c, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] % 8 or x.shape[3] % 8:
            raise ValueError(f"SAUNet wants (B, 1, H, W) with H, W multiples of 8, got "
                             f"{tuple(x.shape)}")
        skips = []
        for block in self.enc:
            x = block(x)
            skips.append(x)
            x = F.max_pool2d(x, 2)
        x = self.bottleneck_out(self.attention(self.bottleneck_in(x)))
        for up, dec, skip in zip(self.up, self.dec, reversed(skips)):
            x = dec(torch.cat([up(x), skip], dim=1))
        return self.head(x)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _folded(block: nn.Sequential) -> nn.Sequential:
    """``block`` without its DropBlocks, each BatchNorm folded into the convolution before it."""
    kept: list[nn.Module] = []
    for layer in block:
        if isinstance(layer, DropBlock2d):
            continue
        if isinstance(layer, nn.BatchNorm2d) and kept and isinstance(kept[-1], nn.Conv2d):
            kept[-1] = fuse_conv_bn_eval(kept[-1], layer)
            continue
        kept.append(layer)
    return nn.Sequential(*kept)


class _Folded(nn.Module):
    """The folded network of :func:`inference_copy` (kept as ``net``) run as one function over
    its tensors: the ~40 module calls of the layer-by-layer forward cost about a tenth of a
    64 px region on one core. Same kernels, same order: the logits equal ``net``'s exactly."""

    def __init__(self, net: SAUNet):
        super().__init__()
        self.net = net
        self._enc = [_weights(b) for b in net.enc]
        self._dec = [_weights(b) for b in net.dec]
        self._mid_in, self._mid_out = _weights(net.bottleneck_in), _weights(net.bottleneck_out)
        self._up = [(u.weight, u.bias) for u in net.up]
        w0, b0 = self._enc[0][0]
        # The one input channel: a grouped convolution of the copied channel (the same sums,
        # 2-3x faster than the 1-channel im2col path at 48-96 px).
        self._first = (w0.contiguous(), b0, w0.shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] % 8 or x.shape[3] % 8:
            raise ValueError(f"SAUNet wants (B, 1, H, W) with H, W multiples of 8, got "
                             f"{tuple(x.shape)}")
        skips = []
        w, b, c = self._first
        x = torch.relu_(F.conv2d(x.expand(-1, c, -1, -1), w, b, 1, 1, 1, c))
        for level, convs in enumerate(self._enc):
            x = _convs(convs[1:] if level == 0 else convs, x)
            skips.append(x)
            x = F.max_pool2d(x, 2)
        x = self.net.attention(_convs(self._mid_in, x))
        x = _convs(self._mid_out, x)
        for (w, b), convs, skip in zip(self._up, self._dec, reversed(skips)):
            x = _convs(convs, torch.cat([F.conv_transpose2d(x, w, b, 2, 1, 1), skip], dim=1))
        return self.net.head(x)


def _weights(block: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight, bias) of each conv of a folded block (conv -> ReLU pairs)."""
    convs = [layer for layer in block if isinstance(layer, nn.Conv2d)]
    assert all(isinstance(layer, (nn.Conv2d, nn.ReLU)) for layer in block)
    return [(c.weight, c.bias) for c in convs]


def _convs(convs: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    for w, b in convs:
        x = torch.relu_(F.conv2d(x, w, b, 1, 1))
    return x


def inference_copy(model: SAUNet) -> nn.Module:
    """An eval-mode copy of ``model`` for inference only: each BatchNorm (with its running
    statistics) folded into the convolution before it, the DropBlocks (the identity in eval
    mode) removed, and the weights in channels-last layout (feed it channels-last input). Its
    logits equal ``model.eval()``'s up to float rounding (about 1e-5). On one core it runs
    1.3-1.45x faster than the eval model at 64 and 128 px, most of it from the layout
    (interleaved medians, ``experiments/saunet_speed.py``). The folded SAUNet is the returned
    module's ``net``; its forward runs the layers as one function (:class:`_Folded`, the same
    logits bit for bit, about a tenth faster at 48-64 px). Not for training (no BatchNorm, no
    DropBlock), and a snapshot: later changes to ``model`` do not reach it."""
    net = copy.deepcopy(model).eval()
    net.enc = nn.ModuleList([_folded(b) for b in net.enc])
    net.dec = nn.ModuleList([_folded(b) for b in net.dec])
    net.bottleneck_in = _folded(net.bottleneck_in)
    net.bottleneck_out = _folded(net.bottleneck_out)
    return _Folded(net.requires_grad_(False).to(memory_format=torch.channels_last))
