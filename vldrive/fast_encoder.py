"""Inference fast path of `LMDriveEncoder`: the same function, fewer and cheaper operations.

Built once from a loaded (eval-mode) encoder by :func:`build_fast_encoder`; it holds derived
copies of the weights (never saved, never loaded) and computes what ``LMDriveEncoder.forward``
computes, equal to it up to float rounding (fp32: ≲ 1e-5; tests/test_fast_encoder.py).
Serving uses it; training and the reference tests use the eager encoder. What it changes,
each measured by bench/encoder.py:

* **Conv + BN folding (cameras).** Every ResNet-d BatchNorm directly follows a convolution, so
  in eval mode it is an affine map folded into that convolution's weight and bias: 27 fewer
  passes over the activations per view.
* **Packed oneDNN convolutions** (`PackedConv`): the weight reordered once into oneDNN's
  blocked layout instead of on every call, the ReLU and the ResNet's residual add fused into
  the convolution, activations channels_last throughout.
* **LiDAR: compute only what the crop keeps.** The BEV map is cropped ``[c:-c]`` after the
  2×2 stride-2 ``reduce_size`` conv, so only a ``2(R-2c)``-wide window of the stride-2 map and a
  one-pixel halo of the 3×3 ``output`` conv's input are ever read: ``output`` and
  ``reduce_size`` run on that window only (at the shipped sizes 42² of 60² pixels: ~a quarter
  of the encoder's FLOPs were spent on cells the crop throws away).
* **Pillars without ``torch.unique``** (`FastPillars`): bucketing, decoration and the
  per-pillar max as compiled passes (`vldrive.pillars_kernel`, numba, GIL released), the
  PointNet (BatchNorms folded into its linears) as two GEMMs; without numba, a torch version
  over a dense (B, G+1, G+1) cell grid with the points sorted by cell.
* **The DETR decoder batch-first** (`FastDecoder`), over the eager decoder's weights.

BatchNorms that follow a ReLU (the LiDAR conv stack: Conv → ReLU → BN) cannot fold into the
conv before them, and folding them into the next conv is inexact at the zero-padded border;
they stay as they are.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import pillars_kernel
from .encoder import LMDriveEncoder, LidarModel, PointPillarNet, ResNetD
from .precision import native_bf16, native_fp16

__all__ = ["FastEncoder", "build_fast_encoder", "fold_conv_bn"]


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """conv followed by eval-mode bn → one conv with bias (computed in float64)."""
    w = conv.weight.detach().double()
    b = conv.bias.detach().double() if conv.bias is not None else torch.zeros(
        w.shape[0], dtype=torch.float64, device=w.device)
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
    shift = bn.bias.detach().double() - bn.running_mean.double() * scale
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                    conv.padding, conv.dilation, conv.groups, bias=True,
                    padding_mode=conv.padding_mode, device=w.device, dtype=conv.weight.dtype)
    with torch.no_grad():
        out.weight.copy_((w * scale[:, None, None, None]).to(conv.weight.dtype))
        out.bias.copy_((b * scale + shift).to(conv.weight.dtype))
    return out


def _fold_linear_bn(lin: nn.Linear, bn: nn.BatchNorm1d) -> nn.Linear:
    w, b = lin.weight.detach().double(), lin.bias.detach().double()
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
    shift = bn.bias.detach().double() - bn.running_mean.double() * scale
    out = nn.Linear(lin.in_features, lin.out_features, device=w.device, dtype=lin.weight.dtype)
    with torch.no_grad():
        out.weight.copy_((w * scale[:, None]).to(lin.weight.dtype))
        out.bias.copy_((b * scale + shift).to(lin.weight.dtype))
    return out


# oneDNN's fused convolution (the op inductor's freezing pass emits): a weight reordered once
# into oneDNN's blocked layout, the ReLU and the residual sum fused into the convolution
_MKLDNN = (torch.backends.mkldnn.is_available()
           and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
           and hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"))


# oneDNN's bf16 / fp16 convolutions need the CPU's own instructions for them
# (vldrive.precision): without them (an AVX2-only AMD EPYC, say) the op raises instead of
# falling back, so those dtypes take the plain-conv path there
def _packable(dtype: torch.dtype) -> bool:
    if dtype == torch.bfloat16:
        return native_bf16()
    if dtype == torch.float16:
        return native_fp16()
    return dtype == torch.float32


def packed_path(dtype: torch.dtype) -> bool:
    """Whether `PackedConv` runs oneDNN's fused convolution here for a convolution computed in
    ``dtype`` (the weight's, or autocast's)."""
    return _MKLDNN and _packable(dtype)


class PackedConv(nn.Module):
    """``conv`` (zero padding, any bias) then optionally ``+ residual`` then optionally ReLU,
    as ONE oneDNN call on channels_last activations, the weight packed once per input shape.

    Without packing, oneDNN reorders the weight on every call: for the 128→512 3×3 conv of a
    4×4 map that reorder was 70% of the call (bf16, batch 1). Falls back to plain torch ops
    where the oneDNN ops are absent or this CPU cannot run them in the dtype the conv
    computes in (the weight's, or autocast's)."""

    def __init__(self, conv: nn.Conv2d, relu: bool = False):
        super().__init__()
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError("encoder: packed convolutions need explicit zero padding")
        self.weight = conv.weight.detach().clone()
        self.bias = None if conv.bias is None else conv.bias.detach().clone()
        self.padding, self.stride = list(conv.padding), list(conv.stride)
        self.dilation, self.groups = list(conv.dilation), conv.groups
        self.relu = relu
        self._packed: dict = {}            # input (C, H, W) → packed weight

    def _packed_weight(self, x: Tensor) -> Tensor:
        key = tuple(x.shape[1:])
        w = self._packed.get(key)
        if w is None:            # a race between workers only packs twice: same result
            w = torch._C._nn.mkldnn_reorder_conv2d_weight(
                self.weight.to_mkldnn(), self.padding, self.stride, self.dilation,
                self.groups, [1, *x.shape[1:]])
            self._packed[key] = w
        return w

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        # under autocast the op runs in the autocast dtype whatever the weight's
        dtype = (torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu")
                 and x.device.type == "cpu" else self.weight.dtype)
        if not packed_path(dtype):
            y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation,
                         self.groups)
            y = y if residual is None else y + residual
            return F.relu(y) if self.relu else y
        args = (self.padding, self.stride, self.dilation, self.groups)
        if residual is None:
            return torch.ops.mkldnn._convolution_pointwise(
                x, self._packed_weight(x), self.bias, *args, "relu" if self.relu else "none",
                [], "")
        residual = residual.contiguous(memory_format=torch.channels_last)
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x, residual, self._packed_weight(x), self.bias, *args, "add", 1.0,
            "relu" if self.relu else None, [], "")


class FastResNet(nn.Module):
    """The ResNet-d with every BatchNorm folded into the conv before it, each conv packed,
    ReLUs and the residual sums fused into the convolutions (channels_last throughout)."""

    def __init__(self, src: ResNetD):
        super().__init__()
        stem = src.conv1
        self.stem = nn.ModuleList([PackedConv(fold_conv_bn(stem[0], stem[1]), relu=True),
                                   PackedConv(fold_conv_bn(stem[3], stem[4]), relu=True),
                                   PackedConv(fold_conv_bn(stem[6], src.bn1), relu=True)])
        self.maxpool = src.maxpool
        self.blocks = nn.ModuleList()
        for i in range(1, 5):
            for blk in getattr(src, f"layer{i}"):
                b = nn.Module()
                b.conv1 = PackedConv(fold_conv_bn(blk.conv1, blk.bn1), relu=True)
                b.conv2 = PackedConv(fold_conv_bn(blk.conv2, blk.bn2), relu=True)
                # relu(bn3(conv3(y)) + shortcut): the sum and the ReLU fused into conv3
                b.conv3 = PackedConv(fold_conv_bn(blk.conv3, blk.bn3), relu=True)
                b.pool, b.down = None, None
                if blk.downsample is not None:
                    pool, conv, bn = blk.downsample
                    b.pool, b.down = pool, PackedConv(fold_conv_bn(conv, bn))
                self.blocks.append(b)

    def forward(self, x: Tensor) -> Tensor:                             # (N, 3, H, W)
        x = x.contiguous(memory_format=torch.channels_last)
        for conv in self.stem:
            x = conv(x)
        x = self.maxpool(x)                                             # (N, 2w, H/4, W/4)
        for b in self.blocks:
            shortcut = x if b.down is None else b.down(b.pool(x))
            x = b.conv3(b.conv2(b.conv1(x)), residual=shortcut)
        return x                                                        # (N, 32b, H/32, W/32)


def _packed_conv_relu_bn(seq: nn.Sequential) -> nn.Sequential:
    """[Conv, ReLU, BN] × n (the LiDAR stack) → [PackedConv(+ReLU), BN] × n."""
    mods = list(seq)
    out = []
    for i in range(0, len(mods), 3):
        conv, relu, bn = mods[i:i + 3]
        assert isinstance(conv, nn.Conv2d) and isinstance(relu, nn.ReLU)
        out += [PackedConv(conv, relu=True), bn]
    return nn.Sequential(*out)


class FastPillars(nn.Module):
    """`PointPillarNet` with a dense pillar grid instead of ``torch.unique``.

    Same decoration, same float32 bucketing, same canvas layout, including the original's
    quirks: the swapped pillar centres, and pillars at index G (a coordinate rounding up to
    the range's end) clamped onto the last canvas row / column, where — as in the original's
    sorted write — the pillar with the larger key wins."""

    def __init__(self, src: PointPillarNet):
        super().__init__()
        self.min_x, self.max_x = src.min_x, src.max_x
        self.min_y, self.max_y = src.min_y, src.max_y
        self.ppm, self.grid = src.ppm, src.grid
        net = src.point_net.net
        self.lin1 = _fold_linear_bn(net[0], net[1])
        self.lin2 = _fold_linear_bn(net[3], net[4])
        # the compiled bucketing / scatter (vldrive.pillars_kernel) where numba is installed
        self.use_kernel = pillars_kernel.AVAILABLE
        self._lo = np.array([self.min_x, self.max_x, self.min_y, self.max_y], np.float32)

    def forward(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype) -> Tensor:
        if self.use_kernel and lidar.device.type == "cpu":
            return self._forward_kernel(lidar, num_points, dtype)
        return self._forward_torch(lidar, num_points, dtype)

    def _forward_kernel(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype) -> Tensor:
        B, P, _ = lidar.shape
        G, S = self.grid, self.grid + 1
        pts = lidar.detach().float().contiguous().numpy()              # (B, P, 4)
        # (a bf16 PointNet's canvas holds bf16 values either way)
        counts = num_points.reshape(B).to(torch.int64).clamp(0, P).numpy()
        feats = np.empty((B * P, 9), np.float32)
        cells = np.empty(B * P, np.int64)
        offsets = np.empty(B + 1, np.int64)
        N = pillars_kernel.decorate(pts, counts, self._lo, np.float32(self.ppm), G, feats,
                                    cells, offsets)
        x = torch.from_numpy(feats[:N]).to(dtype)                        # (N, 9)
        f = F.relu(self.lin2(F.relu(self.lin1(x))))                      # (N, C) ≥ 0
        C = f.shape[1]
        # numba has no bf16: a bf16 PointNet's outputs are maxed in fp32 (exact: a max)
        f32 = f.detach().float()
        out = torch.zeros(B, G, G, C)                                    # (B, G, G, C)
        pillars_kernel.scatter(f32.numpy(), cells[:N], offsets, G, out.numpy())
        return out.to(dtype).permute(0, 3, 1, 2)                         # (B, C, G, G) NHWC

    def _forward_torch(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype) -> Tensor:
        B, P, _ = lidar.shape
        G, S = self.grid, self.grid + 1
        dev = lidar.device
        pts = lidar.float().reshape(B * P, 4)                          # (B·P, 4)
        n = num_points.reshape(B, 1).to(dev)
        x, y = pts[:, 0], pts[:, 1]
        valid = (torch.arange(P, device=dev)[None, :] < n).reshape(-1)  # (B·P,) ragged rows
        valid &= (x >= self.min_x) & (x < self.max_x) & (y >= self.min_y) & (y < self.max_y)
        mins = torch.tensor([self.min_x, self.min_y], dtype=torch.float32, device=dev)
        ixy = ((pts[:, :2] - mins) * self.ppm).long()                   # (B·P, 2) in [0, G]
        b_idx = torch.arange(B, device=dev).repeat_interleave(P)
        # dense cell id over (b, G - ix, iy): canvas row G-1-ix is cell row G-ix minus one, so
        # the canvas is a slice of the grid; cell row 0 (ix = G) clamps onto canvas row 0.
        # Points out of range get the id past the last cell and sort to the end.
        cells = B * S * S
        key = torch.where(valid, (b_idx * S + (G - ixy[:, 0])) * S + ixy[:, 1], cells)
        # points in cell order: every scatter / gather below then walks memory forwards (on
        # random order the per-cell max alone cost ~6× more, in cache misses)
        key, order = key.sort()
        N = int(valid.sum())
        key, order = key[:N], order[:N]
        p = pts[order]                                                  # (N, 4)
        ixy = ixy[order]
        ix, iy = ixy[:, 0], ixy[:, 1]
        xyz = p[:, :3]
        count = torch.bincount(key, minlength=cells).to(torch.float32)  # (cells,)
        total = torch.zeros(cells, 3, dtype=torch.float32, device=dev).index_add_(0, key, xyz)
        mean = total[key] / count[key, None]                            # (N, 3) pillar mean
        x_centre = iy.to(torch.float32) / self.ppm + self.min_x         # swapped, as the original
        y_centre = ix.to(torch.float32) / self.ppm + self.min_y
        feats = torch.cat([p, xyz - mean, p[:, 0:1] - x_centre[:, None],
                           p[:, 1:2] - y_centre[:, None]], dim=1)       # (N, 9)
        f = F.relu(self.lin2(F.relu(self.lin1(feats.to(dtype)))))       # (N, C), ≥ 0
        C = f.shape[1]
        # every value is ≥ 0 after the ReLU, so a zero-initialised amax equals the per-pillar
        # max where a pillar has points, and empty cells stay 0 as on the original's canvas
        grid = torch.zeros(cells, C, dtype=f.dtype, device=dev).scatter_reduce_(
            0, key[:, None].expand(-1, C), f, "amax").view(B, S, S, C)  # (B, G-ix, iy, C)
        occupied = (count > 0).view(B, S, S)
        # index G clamps onto index G-1 (canvas row 0 for ix, column G-1 for iy). The original
        # writes pillars in increasing (ix, iy) order, so at a shared cell the larger index
        # wins: first the iy = G column over iy = G-1, then the ix = G row over ix = G-1.
        last_col = occupied[:, :, G]                                    # (B, S)
        grid[:, :, G - 1] = torch.where(last_col[..., None], grid[:, :, G], grid[:, :, G - 1])
        top = occupied[:, 0, :G].clone()                                # (B, G) ix = G present
        top[:, G - 1] |= last_col[:, 0]
        grid[:, 1, :G] = torch.where(top[..., None], grid[:, 0, :G], grid[:, 1, :G])
        # (B, G, G, C) in memory = the canvas (B, C, G, G) in channels_last: no copy
        canvas = grid[:, 1:, :G].contiguous()
        return canvas.permute(0, 3, 1, 2)                               # (B, C, G, G)


class FastLidar(nn.Module):
    """`LidarModel` computing only the crop the BEV keeps (see the module docstring)."""

    def __init__(self, src: LidarModel):
        super().__init__()
        self.pillars = FastPillars(src.point_pillar_net)
        bb = src.backbone
        self.conv1, self.conv2, self.conv3 = (_packed_conv_relu_bn(c)
                                              for c in (bb.conv1, bb.conv2, bb.conv3))
        self.upconv1, self.upconv2, self.upconv3 = bb.upconv1, bb.upconv2, bb.upconv3
        out_conv = bb.output[0]
        # the output conv runs unpadded on a window that carries its own halo
        unpadded = nn.Conv2d(out_conv.in_channels, out_conv.out_channels, 3, padding=0,
                             bias=False, device=out_conv.weight.device,
                             dtype=out_conv.weight.dtype)
        with torch.no_grad():
            unpadded.weight.copy_(out_conv.weight)
        self.out_conv = PackedConv(unpadded, relu=True)
        self.out_bn = bb.output[2]
        self.reduce_size = PackedConv(src.reduce_size)
        self.crop = src.crop

    def forward(self, lidar: Tensor, num_points: Tensor, dtype: torch.dtype) -> Tensor:
        canvas = self.pillars(lidar, num_points, dtype)                 # (B, Cp, G, G)
        x1 = self.conv1(canvas)                                         # (B, c1, G/2, G/2)
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        H = x1.shape[-1]                                                # stride-2 size
        R = H // 2                                                      # reduce_size output
        c = self.crop
        # rows [c, R-c) of the BEV read rows [2c, 2(R-c)) of the output conv, which read
        # rows [2c-1, 2(R-c)+1) of its input; outside the map that is the conv's zero padding
        lo, hi = 2 * c - 1, 2 * (R - c) + 1
        a, b = max(lo, 0), min(hi, H)
        pad = (a - lo, hi - b, a - lo, hi - b)                          # (left, right, top, bottom)
        up = torch.cat([self.upconv1(x1[:, :, a:b, a:b]),
                        self.upconv2(x2)[:, :, a:b, a:b],
                        self.upconv3(x3)[:, :, a:b, a:b]], dim=1)       # (B, 3·up, w, w)
        if any(pad):
            up = F.pad(up, pad)
        feat = self.out_bn(self.out_conv(up))                           # (B, 192, 2(R-2c), ·)
        return self.reduce_size(feat)                                   # (B, C, R-2c, R-2c)


def _heads(x: Tensor, h: int) -> Tensor:
    B, L, C = x.shape
    return x.view(B, L, h, C // h).transpose(1, 2)                      # (B, h, L, d)


def _merge(x: Tensor) -> Tensor:
    B, h, L, d = x.shape
    return x.transpose(1, 2).reshape(B, L, h * d)                       # (B, L, C)


class FastDecoder(nn.Module):
    """The DETR decoder (`TransformerDecoder`, eval mode) batch-first, over the same weights.

    ``nn.MultiheadAttention`` works sequence-first and re-lays out q, k and v for every call;
    here the activations stay (B, L, C) throughout, the self-attention's q and k projections
    run as one GEMM and the memory's k and v as another, and attention is one SDPA call."""

    def __init__(self, src):
        super().__init__()
        self.layers = src.layers
        self.norm = src.norm

    def forward(self, tgt: Tensor, memory: Tensor, query_pos: Tensor) -> Tensor:
        # (Q, B, C), (L, B, C), (Q, B, C) → (Q, B, C), as the eager decoder
        x = tgt.transpose(0, 1)                                         # (B, Q, C)
        pos = query_pos.transpose(0, 1)
        mem = memory.transpose(0, 1)                                    # (B, L, C)
        C = x.shape[-1]
        for lyr in self.layers:
            sa, ca = lyr.self_attn, lyr.multihead_attn
            h = sa.num_heads
            w, b = sa.in_proj_weight, sa.in_proj_bias
            q, k = F.linear(x + pos, w[:2 * C], b[:2 * C]).split(C, dim=-1)
            v = F.linear(x, w[2 * C:], b[2 * C:])
            a = F.scaled_dot_product_attention(_heads(q, h), _heads(k, h), _heads(v, h))
            x = lyr.norm1(x + F.linear(_merge(a), sa.out_proj.weight, sa.out_proj.bias))
            w, b = ca.in_proj_weight, ca.in_proj_bias
            q = F.linear(x + pos, w[:C], b[:C])
            k, v = F.linear(mem, w[C:], b[C:]).split(C, dim=-1)
            a = F.scaled_dot_product_attention(_heads(q, h), _heads(k, h), _heads(v, h))
            x = lyr.norm2(x + F.linear(_merge(a), ca.out_proj.weight, ca.out_proj.bias))
            x = lyr.norm3(x + lyr.linear2(F.gelu(lyr.linear1(x))))
        return self.norm(x).transpose(0, 1)                             # (Q, B, C)


class FastEncoder(nn.Module):
    """``forward(x)`` = ``LMDriveEncoder.forward(x)`` (eval mode), faster."""

    def __init__(self, enc: LMDriveEncoder):
        super().__init__()
        if enc.training:
            raise ValueError("encoder: the fast path is for inference; call .eval() first")
        self.src = enc                        # shares the transformer and embedding weights
        self.backbone = FastResNet(enc.rgb_backbone)
        self.lidar = FastLidar(enc.lidar_backbone)
        self.decoder = FastDecoder(enc.decoder)

    def forward(self, x) -> Tensor:
        enc = self.src
        # the eager encoder's forward with the two backbones swapped for the fast ones
        return enc._forward(x, backbones=(self._camera, self.lidar, self.decoder))

    def _camera(self, imgs: Tensor) -> Tensor:
        return self.backbone(imgs)


def build_fast_encoder(enc: LMDriveEncoder) -> FastEncoder:
    # the folded layers are new nn.Conv2d / nn.Linear modules, whose constructors draw a random
    # init (then overwritten): building under a forked RNG keeps the global torch RNG where it
    # was, so a training run draws the same batches whether or not it built a fast encoder
    # (apps.data.features builds one only for frames not cached yet)
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        return FastEncoder(enc).eval()
