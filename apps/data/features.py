"""Feature cache: a frozen encoder's output for every frame of a frame store, fp16 on disk.

With the encoder frozen (the paper's setting: LMDrive's encoder, pre-trained, is never updated
while the connector and the LM train), each frame's features are a constant, so training the
rest reads them instead of re-running the encoder every epoch: per route
``<cache>/<route_key>/features.npy`` (n, N, C) float16 next to a ``meta.json``, keyed by the
frame store's key, a hash of the encoder's weights and the compute dtype — another encoder, the
same one after more training, or another dtype gets a cache of its own.

The frames are encoded by the encoder's inference fast path (`vldrive.fast_encoder`, what the
server runs) by default: the same function up to float rounding, and ×1.3–2.0 faster in bf16 at a
batch of 64 (bench/train_encoder_cost.py), the largest single step of an LM stage's set-up. Its
caches are keyed apart from the eager encoder's (``fast=False``), whose bf16 rounding differs.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np
import torch

from vldrive.fast_encoder import build_fast_encoder

from .frames import FrameStore, _route_key, to_encoder_inputs

__all__ = ["FeatureCache", "build_feature_cache", "encoder_hash"]


def encoder_hash(encoder: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(encoder.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


@torch.no_grad()
def build_feature_cache(store: FrameStore, encoder: torch.nn.Module, lut: np.ndarray,
                        out: str | None = None, batch: int = 64, dtype: torch.dtype = torch.float32,
                        progress: bool = True, fast: bool = True) -> "FeatureCache":
    """Encode every frame of ``store`` once with ``encoder`` (eval mode; through its fast path
    unless ``fast=False``); reuse routes already cached under the same key."""
    # the compute dtype and the path are part of the key: bf16 and fp32 features differ
    # (~1e-2), so do the eager and the fast path's bf16 roundings, and a run must never read
    # another's (the eager bf16 cache keeps the key it always had; the hash stays last, where
    # bench/instruction_probe.py looks for it)
    key = (f"{store.key}-" + ("fast-" if fast else "") + encoder_hash(encoder)
           + ("" if dtype == torch.bfloat16 else f"-{str(dtype).removeprefix('torch.')}"))
    out = out or os.path.join(os.path.dirname(store.path), f"features-{key}")
    os.makedirs(out, exist_ok=True)
    was_training = encoder.training
    encoder.eval()
    todo = []
    for r in store.routes:
        meta = os.path.join(out, _route_key(r.name), "meta.json")
        if os.path.isfile(meta):
            with open(meta) as f:
                if json.load(f).get("key") == key:
                    continue
        todo.append(r)
    bar = None
    if todo and progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=sum(r.n for r in todo), desc="feature cache", unit="frame")
        except ImportError:
            pass
    try:
        # derived weights of the eval-mode encoder, built once (cheap) and only when needed
        net = build_fast_encoder(encoder) if (todo and fast) else encoder
        for r in todo:
            i = store.route_no[r.name]
            feats = np.empty((r.n, encoder.cfg.n_tokens, encoder.cfg.d_model), np.float16)
            for s in range(0, r.n, batch):
                items = [(i, f) for f in range(s, min(r.n, s + batch))]
                x = to_encoder_inputs(store.batch(items), lut)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
                    y = net(x)                                          # (b, N, C)
                feats[s:s + len(items)] = y.float().numpy().astype(np.float16)
                if bar is not None:
                    bar.update(len(items))
            # written beside, then swapped in: a route directory shared by hard links with
            # another dataset (apps.data.merge) is replaced, never written through
            d = os.path.join(out, _route_key(r.name))
            tmp = d + ".tmp"
            os.makedirs(tmp, exist_ok=True)
            np.save(os.path.join(tmp, "features.npy"), feats)
            with open(os.path.join(tmp, "meta.json"), "w") as f:
                json.dump({"key": key, "route": r.name, "n_frames": r.n}, f)
            if os.path.isdir(d):
                shutil.rmtree(d)
            os.replace(tmp, d)
    finally:
        if bar is not None:
            bar.close()
        encoder.train(was_training)
    with open(os.path.join(out, "cache.json"), "w") as f:
        json.dump({"key": key, "routes": [r.name for r in store.routes]}, f, indent=1)
    return FeatureCache(out)


class FeatureCache:
    """``features[i]``: (n_i, N, C) float16 memory map of route i (the store's route order)."""

    def __init__(self, path: str):
        with open(os.path.join(path, "cache.json")) as f:
            meta = json.load(f)
        self.path, self.key = path, meta["key"]
        self.features = [np.load(os.path.join(path, _route_key(r), "features.npy"),
                                 mmap_mode="r") for r in meta["routes"]]

    def clip(self, route_no: int, frames: np.ndarray) -> torch.Tensor:
        """(T,) frame numbers of one route → (T, N, C) float32."""
        return torch.from_numpy(np.asarray(self.features[route_no][frames], np.float32))
