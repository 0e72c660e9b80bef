"""The paper's CNN reconstructor (JATIS 9(4) 049005, "Neural Network Architecture"):

    reduced intensity (C x H x W)
      -> depth x [conv k x k, `channels` filters, 'same' padding, (BatchNorm), ReLU]   paper: 3 x 16 x 5x5
      -> conv k x k to 1 channel ('same', bias, no activation)
      -> pupil mask: keep only the pupil pixels (a fixed index table from the calibration)
      -> Linear to n_modes, no bias                                                 paper: 400 modes

Parameter count (BatchNorm off):
    convs  = channels*(C*k*k + 1) + (depth-1)*channels*(channels*k*k + 1) + (channels*k*k + 1)
    linear = n_mask * n_modes
The paper quotes ~5.1 M. At the paper's 2,820 valid pixels per pupil image the full-frame mask keeps
4 x 2,820 = 11,280 pixels, so linear = 4,512,000 and convs = 13,649: 4.53 M. The linear dominates, so
5.1 M means a mask of ~12,700 pixels, ~3,190 per pupil, e.g. four unobstructed discs of ~64 px across
(pi * 32^2 = 3,217): their mask was evidently a little wider than the valid-pixel table, which also
keeps the flux just outside the geometric pupils. Their "~1 M parameters removed" by the mask does not
fit either count (the unmasked 140 x 140 -> 400 linear alone is 7.84 M). The quadrant layout's mask is
the union over the four quadrants (~2,820 px), so its linear is a quarter: ~1.13 M parameters.

BatchNorm: off by default. The paper does not say, but it reports that the fixed input scale (1000)
matters and is a hyperparameter worth tuning; BatchNorm right after the first conv would cancel any
fixed input scale, so their blocks most likely had none. With batchnorm=True each block gets one, and
export.py folds it into the conv (the model format has no BatchNorm).
"""
import math
from dataclasses import dataclass

import torch
import torch.nn as nn


@dataclass
class ModelConfig:
    in_channels: int = 1      # 1 for the full frame, 4 for the quadrant layout
    height: int = 140         # network input size: the detector frame, or half of it for quadrants
    width: int = 140
    channels: int = 16        # filters per conv block (paper: 16)
    depth: int = 3            # conv blocks before the 1-channel projection (paper: 3)
    kernel: int = 5           # odd, so 'same' zero padding (k-1)/2 is symmetric (paper: 5x5)
    batchnorm: bool = False   # see the module docstring; folded away at export
    n_mask: int = 11280       # pupil pixels the mask layer keeps (the calibration's index table)
    n_modes: int = 400        # KL coefficients out (paper: the first 400 of 1603)
    layout: str = "full"      # "full" or "quadrants": recorded so export writes the right input


class ConvBlock(nn.Module):
    def __init__(self, cin, cout, k, batchnorm):
        super().__init__()
        # With BatchNorm the conv bias is redundant (BN subtracts the mean); folding restores one.
        self.conv = nn.Conv2d(cin, cout, k, padding=(k - 1) // 2, bias=not batchnorm)
        self.bn = nn.BatchNorm2d(cout) if batchnorm else None

    def forward(self, x):                       # (B, cin, H, W) -> (B, cout, H, W)
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return torch.relu(x)


class PupilMask(nn.Module):
    """Keeps the pixels of a fixed index table: (B, 1, H, W) -> (B, n) with out[:, j] = x.flat[idx[j]]."""

    def __init__(self, indices, n_pixels):
        super().__init__()
        indices = torch.as_tensor(indices, dtype=torch.long).flatten()
        if indices.numel() and (indices.min() < 0 or indices.max() >= n_pixels):
            raise ValueError(f"mask indices outside 0..{n_pixels - 1}")
        self.register_buffer("indices", indices)

    def forward(self, x):
        return x.flatten(1).index_select(1, self.indices)   # (B, n)


class PWFSNet(nn.Module):
    def __init__(self, cfg, mask_indices=None):
        super().__init__()
        if cfg.kernel % 2 != 1:
            raise ValueError(f"kernel must be odd for 'same' padding, got {cfg.kernel}")
        self.cfg = cfg
        cin = cfg.in_channels
        self.blocks = nn.ModuleList()
        for _ in range(cfg.depth):
            self.blocks.append(ConvBlock(cin, cfg.channels, cfg.kernel, cfg.batchnorm))
            cin = cfg.channels
        # The projection is linear: a ReLU here would zero every negative pupil pixel before the fc.
        self.proj = nn.Conv2d(cin, 1, cfg.kernel, padding=(cfg.kernel - 1) // 2)
        if mask_indices is None:   # placeholder until a checkpoint's buffer is loaded
            mask_indices = torch.zeros(cfg.n_mask, dtype=torch.long)
        if len(mask_indices) != cfg.n_mask:
            raise ValueError(f"n_mask = {cfg.n_mask} but {len(mask_indices)} mask indices given")
        self.mask = PupilMask(mask_indices, cfg.height * cfg.width)
        # No bias: a zero reduced intensity (flat wavefront) must give zero modes (paper).
        self.fc = nn.Linear(cfg.n_mask, cfg.n_modes, bias=False)

    def forward(self, x):                       # (B, C, H, W)
        for b in self.blocks:
            x = b(x)                            # (B, channels, H, W)
        x = self.proj(x)                        # (B, 1, H, W)
        x = self.mask(x)                        # (B, n_mask)
        return self.fc(x)                       # (B, n_modes), nm


def count_parameters(model):
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def parameter_formula(cfg):
    """The count by hand (see the module docstring); must equal count_parameters(PWFSNet(cfg))."""
    k2, c = cfg.kernel * cfg.kernel, cfg.channels
    n, cin = 0, cfg.in_channels
    for _ in range(cfg.depth):
        n += c * cin * k2 + (2 * c if cfg.batchnorm else c)   # weight + (BN gamma, beta | bias)
        cin = c
    n += cin * k2 + 1                                         # projection to 1 channel
    return n + cfg.n_mask * cfg.n_modes                       # bias-free linear


def conv_macs(cfg):
    """Multiply-adds of the convolutions for one input (the compute floor of inference)."""
    hw, k2 = cfg.height * cfg.width, cfg.kernel * cfg.kernel
    chans = [cfg.in_channels] + [cfg.channels] * cfg.depth + [1]
    return sum(hw * a * b * k2 for a, b in zip(chans[:-1], chans[1:]))


def describe(cfg):
    n = parameter_formula(cfg)
    return (f"{cfg.layout} {cfg.in_channels}x{cfg.height}x{cfg.width}, {cfg.depth}x{cfg.channels} "
            f"{cfg.kernel}x{cfg.kernel}{' +BN' if cfg.batchnorm else ''}, mask {cfg.n_mask} px -> "
            f"{cfg.n_modes} modes: {n:,} parameters ({n / 1e6:.2f} M; paper ~5.1 M), "
            f"conv {conv_macs(cfg) / 1e6:.0f} M MACs")


def init_seeded(cfg, mask_indices, seed):
    """The same weights for the same (cfg, seed) on every machine and every DDP rank."""
    g = torch.random.fork_rng(devices=[])
    with g:
        torch.manual_seed(seed)
        return PWFSNet(cfg, mask_indices)


if __name__ == "__main__":
    # Parameter counts of the paper network and the quadrant variant at the paper's mask size.
    for c in (ModelConfig(), ModelConfig(in_channels=4, height=70, width=70, n_mask=2820,
                                         layout="quadrants")):
        print(describe(c))
        assert parameter_formula(c) == count_parameters(PWFSNet(c))
    print(f"full 140 x 140 without a mask: {19600 * 400:,} in the linear alone "
          f"({math.ceil(5.1e6 / 400):,} mask px would give 5.1 M)")
