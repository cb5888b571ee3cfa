"""LDCM-small: a CPU-sized point-map refiner with the LDCM refiner contract (PyTorch).

The network only; data, losses and the training loop are in the sibling modules, and
the pre- and post-processing around the ONNX file in :mod:`sfm_densify.models`.

Contract (``docs/models.md``, version 1): inputs ``image`` (N, 3, H, W) RGB in [0, 1],
``sparse_depth`` (N, 1, H, W) and ``coarse_depth`` (N, 1, H, W) in scene units (0 = none),
``sparse_mask`` (N, 1, H, W), ``depth_scale`` (N,); output ``points`` (N, H, W, 3) in the
camera frame, depth = z. H and W are multiples of :data:`MULTIPLE`.

Design for 2 CPU cores: almost all the work runs at a quarter of the input resolution.

* input channels (full resolution): ImageNet-normalised RGB, the sparse log depth
  ``log(sparse / depth_scale)`` and its mask, the coarse log depth and its mask;
* stem: two stride-2 3x3 convolutions to 1/4;
* a U-Net from 1/4 to 1/32 (residual blocks with group norm) and back to 1/4;
* pixel shuffle from 1/4 to a thin full-resolution feature map, concatenated with the
  raw inputs, and two 3x3 convolutions (so that depth edges can land on image edges);
* outputs a correction of the coarse log depth (``l = log(coarse / scale) + delta``) and
  the rays ``(x/z, y/z) = exp(s) * (normalised pixel coordinates about the centre)``,
  with one scalar ``s`` per image from the pooled bottleneck (the field of view; the
  contract passes no intrinsics). ``points = [ray * z, z]`` with
  ``z = exp(clamp(l, -10, 10)) * depth_scale``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import IMAGENET_MEAN, IMAGENET_STD

#: sides of the network input must be multiples of this (stride of the deepest level)
MULTIPLE = 32


@dataclass(frozen=True)
class LDCMSmallConfig:
    """Widths of LDCM-small.

    Attributes
    ----------
    stem : channels after the first stride-2 convolution (1/2).
    widths : channels at 1/4, 1/8, 1/16 and 1/32.
    blocks : residual blocks per level on the way down.
    head : channels of the full-resolution feature map (after the pixel shuffle).
    head_width : channels of the two full-resolution convolutions.
    groups : group-norm groups.
    """

    stem: int = 24
    widths: tuple = (32, 48, 64, 96)
    blocks: tuple = (1, 1, 1, 2)
    head: int = 8
    head_width: int = 12
    groups: int = 8

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "LDCMSmallConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _conv(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)


class _ResBlock(nn.Module):
    def __init__(self, c: int, groups: int):
        super().__init__()
        self.conv1, self.norm1 = _conv(c, c), nn.GroupNorm(groups, c)
        self.conv2, self.norm2 = _conv(c, c), nn.GroupNorm(groups, c)

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(x + self.norm2(self.conv2(y)))


class _Down(nn.Module):
    def __init__(self, cin: int, cout: int, blocks: int, groups: int):
        super().__init__()
        self.conv, self.norm = _conv(cin, cout, stride=2), nn.GroupNorm(groups, cout)
        self.blocks = nn.Sequential(*[_ResBlock(cout, groups) for _ in range(blocks)])

    def forward(self, x):
        return self.blocks(F.relu(self.norm(self.conv(x))))


class _Up(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int, groups: int):
        super().__init__()
        self.conv, self.norm = _conv(cin + cskip, cout), nn.GroupNorm(groups, cout)
        self.block = _ResBlock(cout, groups)

    def forward(self, x, skip):
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.block(F.relu(self.norm(self.conv(torch.cat([x, skip], 1)))))


def _centred_coordinates(like: torch.Tensor) -> torch.Tensor:
    """(N, 2, H, W): pixel centres about the image centre, in units of half the width
    (x) and of half the width too for y (square pixels), built from the input's shape
    with cumulative sums so that the ONNX graph keeps dynamic sides."""
    ones = torch.ones_like(like[:, :1])
    xs = torch.cumsum(ones, dim=3) - 0.5  # j + 0.5
    ys = torch.cumsum(ones, dim=2) - 0.5
    half_w = xs[:, :, :1, -1:] + 0.5  # W
    half_h = ys[:, :, -1:, :1] + 0.5  # H
    half_w, half_h = half_w * 0.5, half_h * 0.5
    return torch.cat([(xs - half_w) / half_w, (ys - half_h) / half_w], 1)


class LDCMSmall(nn.Module):
    """The network; ``forward`` takes the contract's five inputs and returns ``points``.

    ``forward_parts`` returns the log depth (N, 1, H, W, relative to ``depth_scale``)
    and the rays (N, 2, H, W) for the losses.
    """

    def __init__(self, config: LDCMSmallConfig = LDCMSmallConfig()):
        super().__init__()
        self.config = config
        c, g = config.widths, config.groups
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1))
        n_in = 7
        self.stem1 = _conv(n_in, config.stem, stride=2)
        self.stem2 = _conv(config.stem, c[0], stride=2)
        self.level0 = nn.Sequential(*[_ResBlock(c[0], g) for _ in range(config.blocks[0])])
        self.down = nn.ModuleList([_Down(c[k - 1], c[k], config.blocks[k], g) for k in range(1, len(c))])
        self.up = nn.ModuleList([_Up(c[k], c[k - 1], c[k - 1], g) for k in range(len(c) - 1, 0, -1)])
        self.to_full = nn.Conv2d(c[0], config.head * 16, 1)
        hw = config.head_width
        self.head1 = _conv(config.head + n_in, hw)
        self.head2 = _conv(hw, hw)
        self.out_depth = _conv(hw, 1)
        self.out_fov = nn.Linear(c[-1], 1)
        # start close to the coarse depth, but not exactly: with all-zero weights the L1 losses'
        # sign gradients keep them oscillating around 0 and no gradient reaches the layers
        # before (measured: no change of the validation REL in 500 steps)
        nn.init.normal_(self.out_depth.weight, std=1e-3)
        nn.init.zeros_(self.out_depth.bias)
        nn.init.zeros_(self.out_fov.weight)
        nn.init.constant_(self.out_fov.bias, -0.35)  # tan(half FOV) ~ 0.7 at the start

    def inputs(self, image, sparse_depth, sparse_mask, coarse_depth, depth_scale):
        """The 7 input channels and the coarse log depth (0 where there is none)."""
        scale = depth_scale.view(-1, 1, 1, 1).clamp_min(1e-12)
        m_s = ((sparse_mask > 0.5) & (sparse_depth > 0)).to(image.dtype)
        m_c = (coarse_depth > 0).to(image.dtype)
        s_log = torch.log(torch.where(m_s > 0, sparse_depth, scale) / scale) * m_s
        c_log = torch.log(torch.where(m_c > 0, coarse_depth, scale) / scale) * m_c
        rgb = (image - self.image_mean) / self.image_std
        return torch.cat([rgb, s_log, m_s, c_log, m_c], 1), c_log

    def forward_parts(self, image, sparse_depth, sparse_mask, coarse_depth, depth_scale):
        x, c_log = self.inputs(image, sparse_depth, sparse_mask, coarse_depth, depth_scale)
        f = F.relu(self.stem1(x))
        f = self.level0(F.relu(self.stem2(f)))
        skips = [f]
        for down in self.down:
            f = down(f)
            skips.append(f)
        bottleneck = f
        for k, up in enumerate(self.up):
            f = up(f, skips[-2 - k])
        full = F.pixel_shuffle(self.to_full(f), 4)
        h = F.relu(self.head1(torch.cat([full, x], 1)))
        h = F.relu(self.head2(h))
        log_depth = c_log + self.out_depth(h)
        fov = torch.exp(self.out_fov(bottleneck.mean(dim=(2, 3)))).view(-1, 1, 1, 1)
        rays = _centred_coordinates(image) * fov
        return log_depth, rays

    def forward(self, image, sparse_depth, sparse_mask, coarse_depth, depth_scale):
        log_depth, rays = self.forward_parts(image, sparse_depth, sparse_mask, coarse_depth, depth_scale)
        z = torch.exp(log_depth.clamp(-10.0, 10.0)) * depth_scale.view(-1, 1, 1, 1)
        points = torch.cat([rays * z, z], 1)
        return points.permute(0, 2, 3, 1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
