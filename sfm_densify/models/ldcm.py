"""LDCM point-map refiner network, written for this project (PyTorch).

This module holds the *network only*; pre- and post-processing (resizing,
padding, median normalisation, turning the point map into depth) live in
:mod:`sfm_densify.models.processing` as pure array functions, and the export to
the ONNX contract in :mod:`sfm_densify.models.export`. It is imported lazily
(torch is an optional dependency, needed only to export).

Architecture (LDCM paper, Method section "Depth Completion Network"):

* image encoder: a DINOv2-style ViT (patch 14, 4 register tokens, layer
  scale), four intermediate layers taken out, normalised and reshaped to
  feature maps at 1/14 of the input;
* depth encoder: a four-stage ConvNeXt-like CNN on 6 channels (normalised
  RGB, sparse log depth, sparse mask, coarse log depth), strides 4/8/16/32,
  whose stage outputs are the "depth prompts";
* prompt fusion: a DPT-style decoder; each fusion stage adds a convolved,
  resized depth prompt (PromptDA-style prompt fusion);
* point-map head: two decoder branches, one giving log depth (relative to
  the median of the sparse depth) and one giving the ray (x/z, y/z); the point
  map is ``[ray * z, z]`` with ``z = exp(clamp(log_depth, -10, 10)) * median``.

Parameter and buffer names follow the authors' published checkpoint
(``pretrained.*``, ``depth_encoder.*``, ``head.*``, ``image_mean``,
``image_std``), so :func:`load_ldcm_checkpoint` loads it with ``strict=True``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

logger = logging.getLogger(__name__)

from ..geometry import IMAGENET_MEAN, IMAGENET_STD
from ..geometry import VIT_PATCH_SIZE as PATCH_SIZE


@dataclass(frozen=True)
class LDCMConfig:
    """Sizes of one LDCM variant.

    Attributes
    ----------
    embed_dim, depth, num_heads : int
        ViT width, number of blocks and attention heads.
    layer_idxs : tuple of 4 int
        ViT blocks whose outputs feed the decoder.
    features : int
        Decoder width.
    out_channels : tuple of 4 int
        Widths of the four projected ViT feature maps.
    encoder_dims, encoder_depths : tuple of 4 int
        Depth-encoder stage widths and block counts.
    num_register_tokens : int
        ViT register tokens.
    pos_grid : int
        Side of the ViT's learned position-embedding grid (518 / 14 = 37).
    """

    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    layer_idxs: tuple = (2, 5, 8, 11)
    features: int = 128
    out_channels: tuple = (96, 192, 384, 768)
    encoder_dims: tuple = (128, 256, 512, 1024)
    encoder_depths: tuple = (3, 3, 27, 3)
    num_register_tokens: int = 4
    pos_grid: int = 37
    mlp_ratio: float = 4.0


CONFIGS = {
    # the published checkpoint (paper: ViT-B image encoder)
    "vitb": LDCMConfig(),
    # the same architecture, tiny, for tests and quick checks
    "small": LDCMConfig(
        embed_dim=48,
        depth=4,
        num_heads=2,
        layer_idxs=(0, 1, 2, 3),
        features=16,
        out_channels=(8, 16, 24, 48),
        encoder_dims=(16, 32, 48, 64),
        encoder_depths=(1, 1, 2, 1),
        pos_grid=37,
    ),
}


def get_config(config: "str | LDCMConfig") -> LDCMConfig:
    """Return the :class:`LDCMConfig` named ``config`` ("vitb" or "small")."""
    if isinstance(config, LDCMConfig):
        return config
    try:
        return CONFIGS[config]
    except KeyError:
        raise ValueError(f"unknown LDCM config {config!r}; known: {sorted(CONFIGS)}") from None


# --------------------------------------------------------------------------- ViT


class _LayerScale(nn.Module):
    def __init__(self, dim: int, value: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(value)))

    def forward(self, x):
        return x * self.gamma


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class _Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        h = self.num_heads
        q, k, v = self.qkv(x).reshape(b, n, 3, h, c // h).permute(2, 0, 3, 1, 4)
        scale = (c // h) ** -0.5
        attn = torch.softmax((q * scale) @ k.transpose(-2, -1), dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(b, n, c)
        return self.proj(out)


class _ViTBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, num_heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = _LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int = PATCH_SIZE):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class ImageEncoder(nn.Module):
    """DINOv2-style ViT with register tokens; returns four feature maps.

    Input (B, 3, H, W) ImageNet-normalised RGB, H and W multiples of 14.
    Output: list of four (B, embed_dim, H/14, W/14) tensors.
    """

    def __init__(self, cfg: LDCMConfig):
        super().__init__()
        d = cfg.embed_dim
        self.embed_dim = d
        self.num_register_tokens = cfg.num_register_tokens
        self.grid = cfg.pos_grid
        self.patch_embed = _PatchEmbed(d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, d))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference; kept for the checkpoint
        self.blocks = nn.ModuleList(
            [_ViTBlock(d, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)]
        )
        self.norm = nn.LayerNorm(d, eps=1e-6)
        # position embeddings computed ahead of time for a fixed grid (export)
        self._frozen_pos: dict = {}
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def position_embedding(self, gh: int, gw: int) -> torch.Tensor:
        """(1, 1 + gh*gw, D) position embedding for a gh x gw patch grid.

        The learned 37x37 grid is resampled bicubically with anti-aliasing and
        the +0.1 scale offset that DINOv2 checkpoints expect.
        """
        key = (gh, gw)
        if key in self._frozen_pos:
            return self._frozen_pos[key]
        m = self.grid
        if gh == m and gw == m:
            return self.pos_embed
        pos = self.pos_embed.float()
        grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(
            grid,
            scale_factor=((gh + 0.1) / m, (gw + 0.1) / m),
            mode="bicubic",
            antialias=True,
        )
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([pos[:, :1], grid], dim=1).to(self.pos_embed.dtype)

    def freeze_position_embedding(self, gh: int, gw: int) -> None:
        """Precompute the embedding for a fixed grid (so export sees a constant)."""
        with torch.no_grad():
            self._frozen_pos.pop((gh, gw), None)
            self._frozen_pos[(gh, gw)] = self.position_embedding(gh, gw).detach().clone()

    def forward(self, x: torch.Tensor, layer_idxs: Sequence[int]) -> list:
        b, _, h, w = x.shape
        gh, gw = int(h) // PATCH_SIZE, int(w) // PATCH_SIZE  # python ints: fixed grid when traced
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], dim=1)
        t = t + self.position_embedding(gh, gw)
        t = torch.cat([t[:, :1], self.register_tokens.expand(b, -1, -1), t[:, 1:]], dim=1)
        outs = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in layer_idxs:
                outs.append(t)
        skip = 1 + self.num_register_tokens
        return [
            self.norm(o)[:, skip:].reshape(b, gh, gw, -1).permute(0, 3, 1, 2).contiguous()
            for o in outs
        ]


# ------------------------------------------------------------------ depth encoder


class _GatedNorm(nn.Module):
    """x * conv1x1(LayerNorm_channels(x)), LayerNorm without affine terms."""

    def __init__(self, c: int):
        super().__init__()
        self.c = c
        self.conv = nn.Conv2d(c, c, kernel_size=1)

    def forward(self, x):
        n = F.layer_norm(x.permute(0, 2, 3, 1), (self.c,), eps=1e-6).permute(0, 3, 1, 2)
        return self.conv(n) * x


class _ConvBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(c, c, kernel_size=7, padding=3, groups=c),
            _GatedNorm(c),
            nn.Conv2d(c, 4 * c, kernel_size=1),
            nn.ReLU(),
            nn.Conv2d(4 * c, c, kernel_size=1),
        )

    def forward(self, x):
        return x + self.block(x)


def _down(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(_GatedNorm(cin), nn.Conv2d(cin, cout, kernel_size=2, stride=2))


class DepthEncoder(nn.Module):
    """CNN over [normalised RGB, sparse log depth, sparse mask, coarse log depth].

    Input (B, 6, H, W); output four prompts at strides 4, 8, 16, 32 with
    ``encoder_dims`` channels.
    """

    def __init__(self, cfg: LDCMConfig, in_chans: int = 6):
        super().__init__()
        d = list(cfg.encoder_dims)
        self.prompt_dims = d
        c0, c1 = d[0] // 4, d[0] // 2
        self.stem = nn.Sequential(nn.Conv2d(in_chans, c0, kernel_size=3, padding=1), _down(c0, c1))
        ins = [c1] + d[:3]
        for k in range(4):
            stage = nn.Sequential(_down(ins[k], d[k]), *[_ConvBlock(d[k]) for _ in range(cfg.encoder_depths[k])])
            setattr(self, f"layer{k + 1}", stage)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_normal_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        x = self.stem(x)
        outs = []
        for k in range(4):
            x = getattr(self, f"layer{k + 1}")(x)
            outs.append(x)
        return outs


# -------------------------------------------------------------------- decoder


def _uv_embedding(gh: int, gw: int, channels: int, aspect: float, dtype, device) -> torch.Tensor:
    """(channels, gh, gw) sinusoidal embedding of a centred, diagonal-normalised uv grid."""
    diag = math.sqrt(aspect * aspect + 1.0)
    sx, sy = aspect / diag, 1.0 / diag
    xs = torch.linspace(-sx * (gw - 1) / gw, sx * (gw - 1) / gw, gw, dtype=dtype, device=device)
    ys = torch.linspace(-sy * (gh - 1) / gh, sy * (gh - 1) / gh, gh, dtype=dtype, device=device)
    half = channels // 2
    freqs = 1.0 / (100.0 ** (torch.arange(half // 2, dtype=torch.float64, device=device) / (half / 2.0)))

    def sincos(v):  # (n,) -> (n, half)
        a = v.double()[:, None] * freqs[None, :]
        return torch.cat([a.sin(), a.cos()], dim=1).float()

    ex = sincos(xs)[None, :, :].expand(gh, gw, half)
    ey = sincos(ys)[:, None, :].expand(gh, gw, half)
    return torch.cat([ex, ey], dim=-1).permute(2, 0, 1).to(dtype)


class _ResidualConv(nn.Module):
    def __init__(self, f: int):
        super().__init__()
        self.conv1 = nn.Conv2d(f, f, 3, padding=1)
        self.conv2 = nn.Conv2d(f, f, 3, padding=1)

    def forward(self, x):
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class _Fusion(nn.Module):
    def __init__(self, f: int, prompt_dim: Optional[int] = None):
        super().__init__()
        self.out_conv = nn.Conv2d(f, f, 1)
        self.resConfUnit1 = _ResidualConv(f)
        self.resConfUnit2 = _ResidualConv(f)
        if prompt_dim:
            self.resConfUnit_prompt = nn.Sequential(
                nn.Conv2d(prompt_dim, f, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(f, f, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(f, f, 3, padding=1),
            )

    def forward(self, x, skip=None, prompt=None, size=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if prompt is not None and hasattr(self, "resConfUnit_prompt"):
            p = F.interpolate(prompt, size=x.shape[2:], mode="bilinear", align_corners=False)
            x = x + self.resConfUnit_prompt(p)
        if size is None:
            size = (2 * x.shape[2], 2 * x.shape[3])
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class PointMapHead(nn.Module):
    """Prompt-fusion decoder with a log-depth branch and a ray branch.

    ``forward(features, out_h, out_w, prompts) -> (log_depth (B,1,H,W), ray (B,2,H,W))``.
    """

    def __init__(self, cfg: LDCMConfig, in_channels: int, prompt_dims: Sequence[int]):
        super().__init__()
        f, oc = cfg.features, list(cfg.out_channels)
        self.projects = nn.ModuleList([nn.Conv2d(in_channels, c, 1) for c in oc])
        self.resize_layers = nn.ModuleList(
            [
                nn.Sequential(nn.ConvTranspose2d(oc[0], oc[0], 4, stride=4), nn.Conv2d(oc[0], oc[0], 3, padding=1, padding_mode="replicate")),
                nn.Sequential(nn.ConvTranspose2d(oc[1], oc[1], 2, stride=2), nn.Conv2d(oc[1], oc[1], 3, padding=1, padding_mode="replicate")),
                nn.Conv2d(oc[2], oc[2], 3, stride=1, padding=1),
                nn.Conv2d(oc[3], oc[3], 3, stride=2, padding=1),
            ]
        )
        s = nn.Module()
        for k in range(4):
            setattr(s, f"layer{k + 1}_rn", nn.Conv2d(oc[k], f, 3, padding=1, bias=False))
        for k in range(4):
            setattr(s, f"refinenet{k + 1}_depth", _Fusion(f, prompt_dims[k]))
        for k in range(4):
            setattr(s, f"refinenet{k + 1}_ray", _Fusion(f))
        for name, dim in (("depth", 1), ("ray", 2)):
            setattr(s, f"output_conv1_{name}", nn.Sequential(nn.Conv2d(f, f // 2, 3, padding=1)))
            setattr(
                s,
                f"output_conv2_{name}",
                nn.Sequential(nn.Conv2d(f // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, dim, 1)),
            )
        self.scratch = s

    @staticmethod
    def _add_uv(x, out_h, out_w):
        emb = _uv_embedding(x.shape[2], x.shape[3], x.shape[1], out_w / out_h, x.dtype, x.device)
        return x + 0.1 * emb[None]

    def forward(self, features, out_h: int, out_w: int, prompts):
        out_h, out_w = int(out_h), int(out_w)
        s = self.scratch
        lv = []
        for k, x in enumerate(features):
            x = self._add_uv(self.projects[k](x), out_h, out_w)
            lv.append(getattr(s, f"layer{k + 1}_rn")(self.resize_layers[k](x)))
        outs = []
        for name, use_prompt in (("depth", True), ("ray", False)):
            pr = prompts if use_prompt else [None] * 4
            y = getattr(s, f"refinenet4_{name}")(lv[3], prompt=pr[3], size=lv[2].shape[2:])
            y = getattr(s, f"refinenet3_{name}")(y, lv[2], prompt=pr[2], size=lv[1].shape[2:])
            y = getattr(s, f"refinenet2_{name}")(y, lv[1], prompt=pr[1], size=lv[0].shape[2:])
            y = getattr(s, f"refinenet1_{name}")(y, lv[0], prompt=pr[0])
            y = getattr(s, f"output_conv1_{name}")(y)
            y = F.interpolate(y, size=(out_h, out_w), mode="bilinear", align_corners=True)
            y = self._add_uv(y, out_h, out_w)
            outs.append(getattr(s, f"output_conv2_{name}")(y))
        return outs[0], outs[1]


# ---------------------------------------------------------------------- model


class LDCM(nn.Module):
    """LDCM refiner: (image, sparse depth, sparse mask, coarse depth, median) -> point map.

    Parameters
    ----------
    config : str or LDCMConfig
        "vitb" (the published checkpoint) or "small" (tests).

    Notes
    -----
    :meth:`forward` is the ONNX contract (``docs/models.md``):

    * ``image`` (B, 3, H, W) float32 RGB in [0, 1], H, W multiples of 14;
    * ``sparse_depth`` (B, 1, H, W) float32, scene units, 0 = missing;
    * ``sparse_mask`` (B, 1, H, W) float32, 1 where ``sparse_depth`` is valid;
    * ``coarse_depth`` (B, 1, H, W) float32 aligned (Poisson) depth, 0 = none;
    * ``depth_scale`` (B,) float32, the median of the valid sparse depths
      (1 when there are none);

    returns ``points`` (B, H, W, 3) float32 in the camera frame, scene units.
    """

    def __init__(self, config: "str | LDCMConfig" = "vitb"):
        super().__init__()
        cfg = get_config(config)
        self.config = cfg
        self.pretrained = ImageEncoder(cfg)
        self.depth_encoder = DepthEncoder(cfg)
        self.head = PointMapHead(cfg, cfg.embed_dim, self.depth_encoder.prompt_dims)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    @staticmethod
    def log_depth(depth, mask, scale):
        """log(depth / scale) where mask, else 0. (B,1,H,W) each; scale (B,1,1,1)."""
        safe = torch.where(mask, depth, torch.ones_like(depth))
        return torch.where(mask, torch.log(safe / scale), torch.zeros_like(depth))

    def forward(self, image, sparse_depth, sparse_mask, coarse_depth, depth_scale):
        h, w = image.shape[-2:]
        scale = depth_scale.reshape(-1, 1, 1, 1)
        smask = (sparse_mask > 0.5) & (sparse_depth > 0)
        cmask = coarse_depth > 0
        enc_in = torch.cat(
            [
                self.log_depth(sparse_depth, smask, scale),
                smask.to(image.dtype),
                self.log_depth(coarse_depth, cmask, scale),
            ],
            dim=1,
        )
        x = (image - self.image_mean) / self.image_std
        feats = self.pretrained(x, self.config.layer_idxs)
        prompts = self.depth_encoder(torch.cat([x, enc_in], dim=1))
        log_d, ray = self.head(feats, h, w, prompts)
        z = torch.exp(log_d.clamp(-10.0, 10.0)) * scale
        points = torch.cat([ray * z, z], dim=1)
        return points.permute(0, 2, 3, 1)


def clean_state_dict(state: dict) -> dict:
    """Unwrap a checkpoint dict and drop the frozen MoGe prior (``moge.*``) and DDP prefixes."""
    for k in ("state_dict", "model", "module"):
        if isinstance(state.get(k), dict) and not any(isinstance(v, torch.Tensor) for v in state.values()):
            state = state[k]
    out = {}
    for k, v in state.items():
        if k.startswith("module."):
            k = k[len("module.") :]
        if k.startswith("moge."):
            continue
        out[k] = v
    return out


def load_ldcm_checkpoint(path: "str | Path | None", config: "str | LDCMConfig" = "vitb", seed: int = 0) -> LDCM:
    """Build :class:`LDCM` and load the authors' checkpoint (``strict=True``).

    Parameters
    ----------
    path : path or None
        ``ldcm.pt`` from the authors' release; None gives random weights
        (seeded with ``seed``), for tests and timing.
    config : "vitb" or "small"

    Raises
    ------
    ValueError
        When the keys or shapes do not match, naming the file and the first
        missing / unexpected keys.
    """
    torch.manual_seed(seed)
    model = LDCM(config)
    if path is not None:
        path = Path(path)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - anything torch.load raises
            raise ValueError(f"{path}: not a PyTorch checkpoint torch.load can read ({exc})") from exc
        if not isinstance(state, dict):
            raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
        state = clean_state_dict(state)
        own = model.state_dict()
        missing = [k for k in own if k not in state]
        unexpected = [k for k in state if k not in own]
        shapes = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
        if missing or unexpected or shapes:
            raise ValueError(
                f"{path}: does not match LDCM config {config!r}: "
                f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected "
                f"(e.g. {unexpected[:3]}), {len(shapes)} with other shapes (e.g. {shapes[:3]})"
            )
        model.load_state_dict(state, strict=True)
        logger.info("loaded LDCM checkpoint %s (%d tensors)", path, len(state))
    return model.eval()
