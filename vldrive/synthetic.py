"""Synthetic sensor frames in the encoder's input layout (for smoke runs and benchmarks).

Images: smooth random fields normalised with ImageNet statistics (what real crops look like to
the network's first layers, more than white noise does). LiDAR: points uniformly inside the BEV
range, zero-padded to `num_points` rows.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import EncoderConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _image(B: int, size: int, g: torch.Generator) -> torch.Tensor:
    low = torch.rand(B, 3, max(size // 16, 1), max(size // 16, 1), generator=g)
    u = 0.7 * F.interpolate(low, size=(size, size), mode="bilinear", align_corners=False)
    u = u + 0.3 * torch.rand(B, 3, size, size, generator=g)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (u - mean) / std                                             # (B, 3, S, S)


def synthetic_sensors(cfg: EncoderConfig, batch: int = 1, *, generator: torch.Generator | None = None,
                      speed: float = 0.0, points: int = 20000) -> dict[str, torch.Tensor]:
    g = generator or torch.Generator().manual_seed(0)
    x0, x1 = cfg.lidar_x_range
    y0, y1 = cfg.lidar_y_range
    p = torch.rand(batch, points, 4, generator=g)
    lidar = torch.stack([x0 + (x1 - x0) * p[..., 0], y0 + (y1 - y0) * p[..., 1],
                         -2.5 + 3.5 * p[..., 2], p[..., 3]], dim=-1)    # (B, P, 4)
    return {
        "rgb_front": _image(batch, cfg.front_size, g),
        "rgb_left": _image(batch, cfg.side_size, g),
        "rgb_right": _image(batch, cfg.side_size, g),
        "rgb_rear": _image(batch, cfg.side_size, g),
        "rgb_center": _image(batch, cfg.side_size, g),
        "lidar": lidar,
        "num_points": torch.full((batch, 1), points, dtype=torch.int64),
        "velocity": torch.full((batch, 1), float(speed)),
    }
