"""LMDrive's frozen vision encoder ("memfuser_baseline_e1d3_return_feature") in pure torch.

One module, :class:`LMDriveEncoder`, maps LMDrive's sensor dict to ``(B, n_tokens, d_model)``
tokens (106 × 256 at LMDrive's sizes). It is a re-implementation from the description in
``shared/reference/lmdrive_encoder/set_a/README.md``; with LMDrive's weights (imported by
:mod:`vldrive.checkpoint_lmdrive`) it reproduces the original's features to ~1e-6 in fp32.

Parts (names mirror the original state-dict keys, so a checkpoint loads directly):

* ``rgb_backbone``: timm-style ResNet-50d (deep 3-conv stem, stride on the 3×3 conv, avg-pool
  shortcut), shared by all 5 camera views; only the stride-32 layer-4 map is used.
* ``rgb_patch_embed.proj``: 1×1 conv 2048→C; its spatial mean is the view's global token.
  (The original's ``rgb_patch_embed.backbone`` is the *same* ResNet object as ``rgb_backbone``;
  it is kept once here, and the importer checks the duplicate keys.)
* ``lidar_backbone``: dynamic PointPillars (PointNet 9→32→32, max per pillar, 240² canvas),
  a conv backbone at strides 2/4/8 with transposed-conv upsampling to stride 2, a 2×2 stride-2
  conv to C channels and a crop to the 50² BEV grid.
* ``encoder`` (1 post-norm layer over the 118 camera tokens) and ``decoder`` (3 post-norm
  layers + final LayerNorm) whose queries are the 2500 BEV cells + 6 learned queries.

Output layout: ``bev_pool²`` average-pooled BEV decoder tokens (row-major), then the
traffic-light query, then the waypoint queries.
"""
from __future__ import annotations

import math
from typing import Mapping, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import EncoderConfig

__all__ = ["LMDriveEncoder", "sine_position_encoding", "INPUT_KEYS"]

# The dict LMDriveAgent passes to the encoder (``target_point`` is optional and unused).
INPUT_KEYS = ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center", "lidar",
              "num_points", "velocity")


# ------------------------------------------------------------------------------------------
# Positional encoding
# ------------------------------------------------------------------------------------------

_POS_CACHE: dict[tuple, Tensor] = {}


def sine_position_encoding(h: int, w: int, num_pos_feats: int, *, temperature: float = 10000.0,
                           device: torch.device | str | None = None) -> Tensor:
    """DETR sine encoding of an unmasked ``h × w`` grid → ``(2·num_pos_feats, h, w)`` float32.

    normalize=True, eps 1e-6, scale 2π. Channels ``[0, npf)`` encode the row (y), channels
    ``[npf, 2·npf)`` the column (x); within each half: sin(p/d_0), cos(p/d_1), sin(p/d_2), …
    with d_i = T^(2·⌊i/2⌋/npf).

    The original computes it in float32 from a grid of ones on every call. Here it is computed
    once per (h, w, npf, device) in float64 and rounded to float32: equal to the float32 values
    within ~1 ulp, and immune to the first-call sin() glitch of the CPU torch build the
    reference notes (a cached glitched value would otherwise stick forever).
    """
    device = torch.device(device) if device is not None else torch.device("cpu")
    key = (h, w, num_pos_feats, float(temperature), str(device))
    pos = _POS_CACHE.get(key)
    if pos is None:
        eps, scale = 1e-6, 2.0 * math.pi
        ones = torch.ones(h, w, dtype=torch.float64)
        y = ones.cumsum(0)                                   # (h, w): 1..h down the rows
        x = ones.cumsum(1)                                   # (h, w): 1..w along the cols
        y = y / (y[-1:, :] + eps) * scale                    # normalised to (0, 2π]
        x = x / (x[:, -1:] + eps) * scale
        i = torch.arange(num_pos_feats, dtype=torch.float64)
        dim_t = temperature ** (2.0 * torch.div(i, 2, rounding_mode="floor") / num_pos_feats)
        px = x[:, :, None] / dim_t                           # (h, w, npf)
        py = y[:, :, None] / dim_t
        # interleave: even channels sin of the even slots, odd channels cos of the odd slots
        px = torch.stack((px[:, :, 0::2].sin(), px[:, :, 1::2].cos()), dim=3).flatten(2)
        py = torch.stack((py[:, :, 0::2].sin(), py[:, :, 1::2].cos()), dim=3).flatten(2)
        pos = torch.cat((py, px), dim=2).permute(2, 0, 1)    # (2·npf, h, w): y first, then x
        pos = pos.to(torch.float32).contiguous().to(device)
        _POS_CACHE[key] = pos
    return pos


# ------------------------------------------------------------------------------------------
# Camera branch: ResNet-d
# ------------------------------------------------------------------------------------------

class Bottleneck(nn.Module):
    """ResNet bottleneck (1×1 → 3×3 (stride here, "ResNet-B/D") → 1×1 ×4) with a d-shortcut."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.downsample: Optional[nn.Sequential] = None
        if stride != 1 or inplanes != out:
            # ResNet-d shortcut: avg-pool (stride) then a 1×1 conv at stride 1, then BN. At
            # stride 1 (layer1.0) the pool is an Identity, which keeps the key indices .1/.2.
            pool: nn.Module = (nn.AvgPool2d(2, stride, ceil_mode=True, count_include_pad=False)
                               if stride != 1 else nn.Identity())
            self.downsample = nn.Sequential(pool, nn.Conv2d(inplanes, out, 1, bias=False),
                                            nn.BatchNorm2d(out))

    def forward(self, x: Tensor) -> Tensor:                # (N, Cin, H, W)
        shortcut = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))               # (N, planes, H/s, W/s)
        y = self.bn3(self.conv3(y))                       # (N, 4·planes, H/s, W/s)
        return F.relu(y + shortcut)


class ResNetD(nn.Module):
    """timm ``resnet50d`` as ``features_only, out_indices=[4]``: returns layer4 (stride 32).

    No ``fc``/global pool: with features_only the original has neither (not in the state dict).
    """

    def __init__(self, stem_width: int = 32, layers=(3, 4, 6, 3), base_width: int = 64):
        super().__init__()
        inplanes = 2 * stem_width
        # deep stem: 3×3 s2 3→w, BN, ReLU, 3×3 w→w, BN, ReLU, 3×3 w→2w; then bn1, ReLU, maxpool
        self.conv1 = nn.Sequential(
            nn.Conv2d(3, stem_width, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(stem_width), nn.ReLU(inplace=True),
            nn.Conv2d(stem_width, stem_width, 3, padding=1, bias=False),
            nn.BatchNorm2d(stem_width), nn.ReLU(inplace=True),
            nn.Conv2d(stem_width, inplanes, 3, padding=1, bias=False),
        )
        self.bn1 = nn.BatchNorm2d(inplanes)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        for i, n in enumerate(layers):
            planes = base_width * 2 ** i
            blocks = []
            for j in range(n):
                blocks.append(Bottleneck(inplanes, planes, stride=(1 if i == 0 or j > 0 else 2)))
                inplanes = planes * Bottleneck.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_channels = inplanes

    def forward(self, x: Tensor) -> Tensor:               # (N, 3, H, W)
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))  # (N, 2w, H/4, W/4)
        x = self.layer1(x)                                 # (N, 4b, H/4, W/4)
        x = self.layer2(x)                                 # (N, 8b, H/8, W/8)
        x = self.layer3(x)                                 # (N, 16b, H/16, W/16)
        return self.layer4(x)                              # (N, 32b, H/32, W/32)


class PatchEmbed(nn.Module):
    """The original's ``HybridEmbed`` minus its backbone reference (which is ``rgb_backbone``)."""

    def __init__(self, in_ch: int, d_model: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, d_model, 1)

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:   # (N, 2048, h, w)
        t = self.proj(feat)                                      # (N, C, h, w)
        return t, t.mean(dim=(2, 3))[:, :, None]                 # tokens, global (N, C, 1)


# ------------------------------------------------------------------------------------------
# LiDAR branch: dynamic PointPillars + conv backbone
# ------------------------------------------------------------------------------------------

class PointNet(nn.Module):
    def __init__(self, num_input: int, channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(num_input, channels), nn.BatchNorm1d(channels),
                                 nn.ReLU(inplace=True), nn.Linear(channels, channels),
                                 nn.BatchNorm1d(channels), nn.ReLU(inplace=True))

    def forward(self, x: Tensor) -> Tensor:               # (N, 9) → (N, C)
        return self.net(x)


class PointPillarNet(nn.Module):
    """Dynamic pillars: every in-range point is decorated, encoded, and max-pooled per pillar."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.min_x, self.max_x = (float(v) for v in cfg.lidar_x_range)
        self.min_y, self.max_y = (float(v) for v in cfg.lidar_y_range)
        self.ppm = float(cfg.pixels_per_meter)
        self.grid = cfg.grid_size                        # G (240): nx == ny (validated square)
        self.out_channels = cfg.pillar_channels
        self.point_net = PointNet(9, cfg.pillar_channels)

    def forward(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype,
                capture: Optional[dict] = None) -> Tensor:
        """lidar (B, P, 4), num_points (B,) or (B, 1) → canvas (B, C, G, G) in ``dtype``."""
        B, P, _ = lidar.shape
        G = self.grid
        dev = lidar.device
        # All index / bucketing math stays float32 (as the original: float32 points), whatever
        # the parameter dtype, so pillar indices are exact; only the PointNet input is cast.
        pts = lidar.float()                                            # (B, P, 4)
        with torch.no_grad():
            n = num_points.reshape(B, 1).to(dev)
            valid = torch.arange(P, device=dev)[None, :] < n             # (B, P) ragged rows
            x, y = pts[..., 0], pts[..., 1]
            valid &= (x >= self.min_x) & (x < self.max_x) & (y >= self.min_y) & (y < self.max_y)
            b_idx, p_idx = valid.nonzero(as_tuple=True)   # (N,), row-major: sample by sample
            p = pts[b_idx, p_idx]                                        # (N, 4)
            mins = torch.tensor([self.min_x, self.min_y], dtype=torch.float32, device=dev)
            # ix from x, iy from y; float32 (v − min)·ppm then truncation (values are ≥ 0)
            ixy = ((p[:, :2] - mins) * self.ppm).long()                  # (N, 2)
            ix, iy = ixy[:, 0], ixy[:, 1]
            # unique (b, ix, iy) ⇔ unique linear key; stride G+1 because float rounding can
            # give ix or iy == G for a value just under max (the original keeps such a pillar
            # and clamps it only when writing the canvas).
            S = G + 1
            key = (b_idx * S + ix) * S + iy                              # (N,)
            ukey, inv = torch.unique(key, return_inverse=True)            # (U,), (N,)
            U = ukey.numel()
            xyz = p[:, :3]                                               # (N, 3)
            mean = torch.zeros(U, 3, dtype=torch.float32, device=dev).scatter_reduce(
                0, inv[:, None].expand(-1, 3), xyz, reduce="mean", include_self=False)  # (U, 3)
            # QUIRK (copied from the original): the pillar centres are swapped — the x-centre
            # is built from iy with min_x, the y-centre from ix with min_y.
            x_centre = iy.to(torch.float32) / self.ppm + self.min_x          # (N,)
            y_centre = ix.to(torch.float32) / self.ppm + self.min_y
            feats = torch.cat([p,                                            # x, y, z, i
                               xyz - mean[inv],                              # to pillar mean
                               p[:, 0:1] - x_centre[:, None],
                               p[:, 1:2] - y_centre[:, None]], dim=1)        # (N, 9)
            if capture is not None:
                capture["num_points_in_range"] = int(b_idx.numel())
                capture["num_pillars"] = int(U)
        f = self.point_net(feats.to(dtype))                                 # (N, C)
        C = f.shape[1]
        pillar = torch.zeros(U, C, dtype=f.dtype, device=dev).scatter_reduce(
            0, inv[:, None].expand(-1, C), f, reduce="amax", include_self=False)  # (U, C)
        ub = ukey // (S * S)
        uix = (ukey // S) % S
        uiy = ukey % S
        # canvas[b, :, G-1-ix, iy]: +x points up the image (row 0 = farthest +x), y to the right
        row = (G - 1 - uix).clamp(0, G - 1)
        col = uiy.clamp(0, G - 1)
        canvas = torch.zeros(B * G * G, C, dtype=f.dtype, device=dev)
        canvas[(ub * G + row) * G + col] = pillar
        return canvas.view(B, G, G, C).permute(0, 3, 1, 2).contiguous()   # (B, C, G, G)


def _conv_relu_bn(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    # The original's order is Conv (no bias) → ReLU → BN (eps 1e-3): BN *after* the ReLU.
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.ReLU(inplace=True),
            nn.BatchNorm2d(cout, eps=1e-3)]


class ConvBackbone(nn.Module):
    """Strides 2/4/8 (4, 6, 6 convs), each upsampled back to stride 2 and concatenated."""

    def __init__(self, cin: int, channels: tuple[int, int, int]):
        super().__init__()
        c1, c2, c3 = channels
        self.conv1 = nn.Sequential(*_conv_relu_bn(cin, c1, 2),
                                   *[m for _ in range(3) for m in _conv_relu_bn(c1, c1)])
        self.conv2 = nn.Sequential(*_conv_relu_bn(c1, c2, 2),
                                   *[m for _ in range(5) for m in _conv_relu_bn(c2, c2)])
        self.conv3 = nn.Sequential(*_conv_relu_bn(c2, c3, 2),
                                   *[m for _ in range(5) for m in _conv_relu_bn(c3, c3)])
        up = c2   # each upsampling branch gives c2 channels (64 in LMDrive)
        self.upconv1 = nn.Sequential(nn.ConvTranspose2d(c1, up, 1, bias=False),
                                     nn.ReLU(inplace=True), nn.BatchNorm2d(up, eps=1e-3))
        self.upconv2 = nn.Sequential(nn.ConvTranspose2d(c2, up, 4, stride=2, padding=1, bias=False),
                                     nn.ReLU(inplace=True), nn.BatchNorm2d(up, eps=1e-3))
        self.upconv3 = nn.Sequential(nn.ConvTranspose2d(c3, up, 4, stride=4, padding=1,
                                                        output_padding=2, bias=False),
                                     nn.ReLU(inplace=True), nn.BatchNorm2d(up, eps=1e-3))
        self.output = nn.Sequential(*_conv_relu_bn(3 * up, 3 * up))
        self.out_channels = 3 * up

    def forward(self, x: Tensor) -> Tensor:               # (B, Cp, G, G)
        x1 = self.conv1(x)                                 # (B, c1, G/2, G/2)
        x2 = self.conv2(x1)                                # (B, c2, G/4, G/4)
        x3 = self.conv3(x2)                                # (B, c3, G/8, G/8)
        up = torch.cat([self.upconv1(x1), self.upconv2(x2), self.upconv3(x3)], dim=1)
        return self.output(up)                             # (B, 3·c2, G/2, G/2)


class LidarModel(nn.Module):
    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.point_pillar_net = PointPillarNet(cfg)
        self.backbone = ConvBackbone(cfg.pillar_channels, tuple(cfg.lidar_channels))
        self.reduce_size = nn.Conv2d(self.backbone.out_channels, cfg.d_model, 2, stride=2)
        self.crop = cfg.bev_crop

    def forward(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype,
                capture: Optional[dict] = None) -> Tensor:
        canvas = self.point_pillar_net(lidar, num_points, dtype, capture)   # (B, Cp, G, G)
        feat = self.backbone(canvas)                                        # (B, 192, G/2, G/2)
        bev = self.reduce_size(feat)                                        # (B, C, G/4, G/4)
        c = self.crop
        if c:
            bev = bev[:, :, c:-c, c:-c]                                     # (B, C, 50, 50)
        if capture is not None:
            capture["pillar_canvas"] = canvas
            capture["lidar_conv_out"] = feat
        return bev


# ------------------------------------------------------------------------------------------
# Transformer (post-norm, DETR style)
# ------------------------------------------------------------------------------------------

class TransformerEncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, src: Tensor) -> Tensor:              # (L, B, C), seq-first
        # LMDrive passes no positional embedding to the encoder: q = k = v = src, no mask
        a = self.self_attn(src, src, src, need_weights=False)[0]
        src = self.norm1(src + self.dropout1(a))
        f = self.linear2(self.dropout(F.gelu(self.linear1(src))))   # exact (erf) GELU
        return self.norm2(src + self.dropout2(f))


class TransformerDecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, tgt: Tensor, memory: Tensor, query_pos: Tensor) -> Tensor:
        # tgt, query_pos (Q, B, C); memory (L, B, C). query_pos goes on q and k of the
        # self-attention and on the query of the cross-attention; the memory gets no pos.
        q = tgt + query_pos
        a = self.self_attn(q, q, tgt, need_weights=False)[0]
        tgt = self.norm1(tgt + self.dropout1(a))
        a = self.multihead_attn(tgt + query_pos, memory, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.dropout2(a))
        f = self.linear2(self.dropout(F.gelu(self.linear1(tgt))))
        return self.norm3(tgt + self.dropout3(f))


class TransformerEncoder(nn.Module):
    def __init__(self, n: int, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(TransformerEncoderLayer(d, heads, ffn, dropout)
                                    for _ in range(n))

    def forward(self, src: Tensor) -> Tensor:
        for layer in self.layers:
            src = layer(src)
        return src                                         # no final norm in LMDrive


class TransformerDecoder(nn.Module):
    def __init__(self, n: int, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(TransformerDecoderLayer(d, heads, ffn, dropout)
                                    for _ in range(n))
        self.norm = nn.LayerNorm(d)

    def forward(self, tgt: Tensor, memory: Tensor, query_pos: Tensor) -> Tensor:
        for layer in self.layers:
            tgt = layer(tgt, memory, query_pos)
        return self.norm(tgt)


# ------------------------------------------------------------------------------------------
# The encoder
# ------------------------------------------------------------------------------------------

# view index into view_embed: front 0, left 1, right 2, center 3, rear 4
_VIEW_INDEX = {"front": 0, "left": 1, "right": 2, "center": 3, "rear": 4}
# index into global_embed: QUIRK — rear uses 5; index 4 is never used by the original
_GLOBAL_INDEX = {"front": 0, "left": 1, "right": 2, "center": 3, "rear": 5}
# memory order of the views (each: grid tokens then its global token)
_MEMORY_ORDER = ("front", "left", "right", "center", "rear")


class LMDriveEncoder(nn.Module):
    """LMDrive's vision encoder. ``forward(x) -> (B, n_tokens, d_model)``.

    ``x`` is LMDrive's dict: ``rgb_front (B,3,F,F)``, ``rgb_left/right/rear/center (B,3,S,S)``
    (ImageNet-normalised), ``lidar (B,P,4)`` zero-padded, ``num_points (B,1)`` int,
    ``velocity (B,1)`` m/s; ``target_point`` is accepted and ignored. Inputs are cast to the
    parameter dtype (so ``model.to(torch.bfloat16)`` works), except the LiDAR bucketing, which
    always runs in float32.
    """

    def __init__(self, cfg: EncoderConfig | None = None):
        super().__init__()
        cfg = cfg if cfg is not None else EncoderConfig()
        cfg.validate()
        self.cfg = cfg
        d = cfg.d_model
        self.rgb_backbone = ResNetD(cfg.stem_width, tuple(cfg.layers), cfg.base_width)
        self.rgb_patch_embed = PatchEmbed(self.rgb_backbone.out_channels, d)
        self.lidar_backbone = LidarModel(cfg)
        self.encoder = TransformerEncoder(cfg.enc_layers, d, cfg.n_heads, cfg.ffn_dim, cfg.dropout)
        self.decoder = TransformerDecoder(cfg.dec_layers, d, cfg.n_heads, cfg.ffn_dim, cfg.dropout)
        n_queries = 1 + cfg.num_waypoint_queries
        self.global_embed = nn.Parameter(torch.zeros(1, d, 6))     # [4] unused (quirk above)
        self.view_embed = nn.Parameter(torch.zeros(1, d, 5, 1))
        self.query_pos_embed = nn.Parameter(torch.zeros(1, d, n_queries))
        self.query_embed = nn.Parameter(torch.zeros(n_queries, 1, d))
        self.velocity_fc = nn.Linear(1, d)
        self.reset_parameters()

    @property
    def n_tokens(self) -> int:
        return self.cfg.n_tokens

    def reset_parameters(self) -> None:
        # Only for untrained use (tests, tiny presets); LMDrive's weights come from the importer.
        for p in (self.global_embed, self.view_embed, self.query_pos_embed, self.query_embed):
            nn.init.normal_(p, std=0.02)

    # --------------------------------------------------------------------------------------
    def _views(self, x: Mapping[str, Tensor], dtype, dev, capture, camera=None) -> Tensor:
        """Camera tokens in memory order → (L, B, C), L = f² + 1 + 4·(s² + 1).
        ``camera``: the backbone to run (default ``rgb_backbone``; the fast path passes its
        folded copy)."""
        camera = camera or self.rgb_backbone
        B = x["rgb_front"].shape[0]
        front = x["rgb_front"].to(dev, dtype)                          # (B, 3, F, F)
        # The four side views share a size: one backbone pass over (4B, 3, S, S) — BN is in
        # eval mode, so batching the views is exact up to float summation order.
        sides = torch.cat([x[f"rgb_{v}"].to(dev, dtype) for v in ("left", "right", "center",
                                                                  "rear")], dim=0)
        tf, gf = self.rgb_patch_embed(camera(front))                    # (B,C,f,f), (B,C,1)
        ts, gs = self.rgb_patch_embed(camera(sides))                    # (4B,C,s,s), (4B,C,1)
        per_view = {"front": (tf, gf)}
        for i, v in enumerate(("left", "right", "center", "rear")):
            per_view[v] = (ts[i * B:(i + 1) * B], gs[i * B:(i + 1) * B])
        if capture is not None:
            for v, (t, g) in per_view.items():
                capture[f"patch_embed_{v}"] = t
                capture[f"patch_embed_{v}_global"] = g
        tokens = []
        for v in _MEMORY_ORDER:
            t, g = per_view[v]
            vi, gi = _VIEW_INDEX[v], _GLOBAL_INDEX[v]
            pos = sine_position_encoding(t.shape[2], t.shape[3], self.cfg.d_model // 2,
                                         device=dev).to(dtype)          # (C, h, w)
            t = t + self.view_embed[:, :, vi:vi + 1, :] + pos[None]     # (B, C, h, w)
            tokens.append(t.flatten(2).permute(2, 0, 1))               # (h·w, B, C) row-major
            g = g + self.view_embed[:, :, vi, :] + self.global_embed[:, :, gi:gi + 1]
            tokens.append(g.permute(2, 0, 1))                          # (1, B, C)
        return torch.cat(tokens, dim=0)                                # (L, B, C)

    def _forward(self, x: Mapping[str, Tensor], capture: Optional[dict] = None,
                 backbones=None) -> Tensor:
        """``backbones``: (camera, lidar, decoder) replacements for ``rgb_backbone``,
        ``lidar_backbone`` and ``decoder`` with the same inputs and outputs
        (vldrive.fast_encoder); the embeddings are always this module's."""
        missing = [k for k in INPUT_KEYS if k not in x]
        if missing:
            raise ValueError(f"encoder input: missing key {missing[0]!r}")
        ref = self.query_embed
        dtype, dev = ref.dtype, ref.device
        cfg = self.cfg
        B = x["rgb_front"].shape[0]
        C = cfg.d_model

        camera, lidar, decoder = backbones if backbones is not None else (None, None, None)
        memory_in = self._views(x, dtype, dev, capture, camera)        # (118, B, C)
        memory = self.encoder(memory_in)                               # (118, B, C)

        if lidar is None:
            bev = self.lidar_backbone(x["lidar"].to(dev), x["num_points"], dtype, capture)
        else:
            bev = lidar(x["lidar"].to(dev), x["num_points"], dtype)
        # (B, C, 50, 50) at LMDrive's sizes
        n = bev.shape[-1]                                              # 50
        bev_pos = sine_position_encoding(n, n, C // 2, device=dev).to(dtype)   # (C, n, n)
        bev_tok = (bev + bev_pos[None]).flatten(2).permute(2, 0, 1)    # (n², B, C)
        vel = self.velocity_fc(x["velocity"].to(dev, dtype).reshape(B, 1))     # (B, C)
        # the same velocity feature is added to every learned query (traffic light + waypoints)
        queries = self.query_embed + vel[None]                         # (Q, B, C)
        tgt = torch.cat([bev_tok, queries], dim=0)                     # (n² + Q, B, C)
        query_pos = torch.cat([bev_pos.flatten(1).T[:, None, :].expand(-1, B, -1),
                               self.query_pos_embed.permute(2, 0, 1).expand(-1, B, -1)],
                              dim=0)                                   # (n² + Q, B, C)
        hs = (decoder or self.decoder)(tgt, memory, query_pos).permute(1, 0, 2)  # (B, n²+Q, C)

        grid = hs[:, :n * n].reshape(B, n, n, C).permute(0, 3, 1, 2)  # (B, C, n, n)
        pooled = F.adaptive_avg_pool2d(grid, cfg.bev_pool)             # (B, C, p, p)
        pooled = pooled.flatten(2).permute(0, 2, 1)                    # (B, p², C) row-major
        out = torch.cat([pooled, hs[:, n * n:]], dim=1)               # (B, p² + Q, C)
        if capture is not None:
            capture.update(encoder_in=memory_in, encoder_out=memory, lidar_bev=bev,
                           decoder_query_in=tgt, decoder_out=hs, features=out)
        return out

    def forward(self, x: Mapping[str, Tensor]) -> Tensor:
        return self._forward(x)

    def forward_with_intermediates(self, x: Mapping[str, Tensor]) -> tuple[Tensor, dict]:
        """As ``forward``, plus a dict of the stages the reference's stats.json describes
        (``patch_embed_<view>[_global]``, ``pillar_canvas``, ``lidar_conv_out``, ``lidar_bev``,
        ``encoder_in``/``encoder_out`` (L,B,C), ``decoder_query_in``, ``decoder_out`` (B,Q,C),
        ``num_points_in_range``, ``num_pillars``)."""
        capture: dict = {}
        out = self._forward(x, capture)
        return out, capture
