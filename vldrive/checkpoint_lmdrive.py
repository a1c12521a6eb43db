"""Import LMDrive's vision-encoder weights into :class:`vldrive.encoder.LMDriveEncoder`.

The original's ``state_dict()`` (888 entries at LMDrive's sizes) has, besides the modules this
re-implementation keeps, two kinds of extra keys, both required so that a real checkpoint is
accepted *exactly* (LMDrive itself loads it with ``strict=True``):

* ``rgb_patch_embed.backbone.*``: the same ResNet object as ``rgb_backbone.*``, so every entry
  appears twice. Each copy must equal its ``rgb_backbone.*`` twin; only one is kept.
* heads unused by the ``return_feature`` model (``waypoints_generator.*``,
  ``traffic_light_pred_head.*``, ``stop_sign_head.*``, ``traffic_pred_head.*``): checked for
  presence and shape, then dropped.

Every problem raises ``ValueError`` naming the key: missing, unexpected, wrong shape (with the
expected and the found shape), non-tensor, or a tied copy that differs.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor

from .config import EncoderConfig
from .encoder import LMDriveEncoder

__all__ = ["import_lmdrive_encoder", "load_lmdrive_checkpoint", "lmdrive_key_list",
           "read_checkpoint_state_dict", "TIED_PREFIX", "CANONICAL_PREFIX", "UNUSED_PREFIXES"]

TIED_PREFIX = "rgb_patch_embed.backbone."     # duplicate of ...
CANONICAL_PREFIX = "rgb_backbone."            # ... this one (same module object in LMDrive)
UNUSED_PREFIXES = ("waypoints_generator.", "traffic_light_pred_head.", "stop_sign_head.",
                   "traffic_pred_head.")
_ENCODER_PREFIX = "visual_encoder."           # where LMDrive's full model nests the encoder


def _unused_shapes(cfg: EncoderConfig) -> dict[str, tuple[int, ...]]:
    """The unused heads of the original, with LMDrive's shapes (d = d_model = 256 there)."""
    d = cfg.d_model
    return {
        "waypoints_generator.gru.weight_ih_l0": (192, d),
        "waypoints_generator.gru.weight_hh_l0": (192, 64),
        "waypoints_generator.gru.bias_ih_l0": (192,),
        "waypoints_generator.gru.bias_hh_l0": (192,),
        "waypoints_generator.encoder.weight": (64, 2),
        "waypoints_generator.encoder.bias": (64,),
        "waypoints_generator.decoder.weight": (2, 64),
        "waypoints_generator.decoder.bias": (2,),
        "traffic_light_pred_head.weight": (2, d),
        "traffic_light_pred_head.bias": (2,),
        "stop_sign_head.weight": (2, d),
        "stop_sign_head.bias": (2,),
        "traffic_pred_head.0.weight": (64, d + 32),
        "traffic_pred_head.0.bias": (64,),
        "traffic_pred_head.2.weight": (8, 64),
        "traffic_pred_head.2.bias": (8,),
    }


def _model_shapes(cfg: EncoderConfig) -> dict[str, tuple[int, ...]]:
    # Built on the meta device: shapes only, no memory, no init cost.
    with torch.device("meta"):
        model = LMDriveEncoder(cfg)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def lmdrive_key_list(cfg: EncoderConfig | None = None) -> list[tuple[str, tuple[int, ...]]]:
    """``(name, shape)`` of every entry of the original's state dict for ``cfg``.

    At LMDrive's sizes these are the 888 entries of the reference ``keys.json`` (same set;
    the order here is: kept modules, then the tied copies, then the unused heads).
    """
    cfg = cfg if cfg is not None else EncoderConfig()
    own = _model_shapes(cfg)
    out = list(own.items())
    out += [(TIED_PREFIX + k[len(CANONICAL_PREFIX):], s) for k, s in own.items()
            if k.startswith(CANONICAL_PREFIX)]
    out += list(_unused_shapes(cfg).items())
    return out


def _shape_error(key: str, expected: tuple, got: tuple) -> ValueError:
    return ValueError(f"{key}: shape mismatch, expected {tuple(expected)} but got {tuple(got)}")


def import_lmdrive_encoder(state_dict: Mapping[str, Tensor], cfg: EncoderConfig | None = None,
                           *, allow_untied: bool = False) -> LMDriveEncoder:
    """Build an ``LMDriveEncoder`` (eval mode, float32) from the original's state dict.

    ``state_dict`` must hold exactly the original's keys (see :func:`lmdrive_key_list`).
    ``allow_untied=True`` also accepts a dict that holds only *one* of the two copies of the
    shared ResNet (either name), as written by tools that deduplicate shared tensors (e.g.
    safetensors' ``save_model``); both copies present must still be equal.
    """
    cfg = cfg if cfg is not None else EncoderConfig()
    cfg.validate()
    own = _model_shapes(cfg)          # name → shape; all checks run before any allocation
    unused = _unused_shapes(cfg)
    sd = dict(state_dict)

    for k, v in sd.items():
        if not isinstance(v, Tensor):
            raise ValueError(f"{k}: expected a tensor, got {type(v).__name__}")

    # 1. missing keys (kept modules, their tied copies, the unused heads)
    kept: dict[str, Tensor] = {}
    for k in own:
        twin = TIED_PREFIX + k[len(CANONICAL_PREFIX):] if k.startswith(CANONICAL_PREFIX) else None
        have, have_twin = k in sd, twin is not None and twin in sd
        if twin is not None and allow_untied and (have or have_twin):
            kept[k] = sd[k] if have else sd[twin]
            continue
        if not have:
            raise ValueError(f"missing key {k!r} in the LMDrive encoder state dict")
        if twin is not None and not have_twin:
            raise ValueError(f"missing key {twin!r} (the tied copy of {k!r}) in the LMDrive "
                             "encoder state dict")
        kept[k] = sd[k]
    for k in unused:
        if k not in sd:
            raise ValueError(f"missing key {k!r} (an unused LMDrive head, expected in the "
                             "original state dict) in the LMDrive encoder state dict")

    # 2. unexpected keys
    expected = set(own) | set(unused)
    expected |= {TIED_PREFIX + k[len(CANONICAL_PREFIX):] for k in own
                 if k.startswith(CANONICAL_PREFIX)}
    extra = [k for k in sd if k not in expected]
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        raise ValueError(f"unexpected key {extra[0]!r}{more} in the LMDrive encoder state dict")

    # 3. shapes (kept, tied copies, unused) and tied equality
    for k, s in own.items():
        if tuple(kept[k].shape) != s:
            name = k if k in sd else TIED_PREFIX + k[len(CANONICAL_PREFIX):]
            raise _shape_error(name, s, tuple(kept[k].shape))
    for k, s in unused.items():
        if tuple(sd[k].shape) != s:
            raise _shape_error(k, s, tuple(sd[k].shape))
    for k in own:
        if not k.startswith(CANONICAL_PREFIX):
            continue
        twin = TIED_PREFIX + k[len(CANONICAL_PREFIX):]
        if k in sd and twin in sd:
            a, b = sd[k], sd[twin]
            if tuple(a.shape) != tuple(b.shape):
                raise _shape_error(twin, tuple(a.shape), tuple(b.shape))
            if a is not b and not torch.equal(a, b.to(a.dtype)):
                raise ValueError(f"{twin}: tied copy differs from {k} (in LMDrive both names "
                                 "are the same tensor)")

    # Build on the meta device and allocate uninitialised storage: every parameter and buffer
    # is then overwritten by the strict load (which copies, casting to float32), so the
    # random init of 31 M parameters is skipped.
    with torch.device("meta"):
        model = LMDriveEncoder(cfg)
    model = model.to_empty(device="cpu")
    model.load_state_dict(kept, strict=True)
    return model.eval()


def _strip_prefix(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Find the encoder inside a bigger dict: keys at top level, under ``visual_encoder.``,
    or under any other single prefix (e.g. ``module.visual_encoder.``)."""
    anchors = [k[:-len("global_embed")] for k in sd
               if k == "global_embed" or k.endswith(".global_embed")]
    if "" in anchors:
        return dict(sd)
    if len(anchors) == 1:
        prefix = anchors[0]
    elif _ENCODER_PREFIX in anchors:
        prefix = _ENCODER_PREFIX
    elif not anchors:
        raise ValueError("no LMDrive encoder in the checkpoint (no 'global_embed' key, also not "
                         f"under a prefix such as {_ENCODER_PREFIX!r})")
    else:
        raise ValueError(f"ambiguous checkpoint: encoder keys under several prefixes {anchors}")
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


def read_checkpoint_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    """Read a checkpoint file and return the encoder's (un-prefixed) state dict.

    ``.safetensors`` via safetensors; ``.pth``/``.pt``/``.ckpt``/``.bin`` via
    ``torch.load(..., map_location="cpu", weights_only=True)`` (no arbitrary unpickling).
    A top-level ``"state_dict"`` / ``"model"`` wrapper is unwrapped (repeatedly), then the
    encoder's keys are taken from the top level or from under a prefix such as
    ``visual_encoder.``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.torch import load_file
        obj: object = load_file(str(path), device="cpu")
    elif suffix in (".pth", ".pt", ".ckpt", ".bin"):
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:   # e.g. a pickled object that weights_only refuses
            raise ValueError(f"{path}: cannot be read with torch.load(weights_only=True): "
                             f"{e}") from e
    else:
        raise ValueError(f"{path}: unsupported checkpoint extension {suffix!r} "
                         "(use .safetensors, .pth, .pt, .ckpt or .bin)")
    while isinstance(obj, Mapping):
        inner = next((obj[w] for w in ("state_dict", "model") if isinstance(obj.get(w), Mapping)),
                     None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return _strip_prefix(obj)


def load_lmdrive_checkpoint(path: str | os.PathLike,
                            cfg: EncoderConfig | None = None) -> LMDriveEncoder:
    """Read an LMDrive checkpoint file and import its vision encoder (eval mode, float32).

    Safetensors files cannot store one tensor under two names, so for them a missing
    duplicate copy of the shared ResNet is accepted (``allow_untied``).
    """
    sd = read_checkpoint_state_dict(path)
    return import_lmdrive_encoder(sd, cfg,
                                  allow_untied=Path(path).suffix.lower() == ".safetensors")
