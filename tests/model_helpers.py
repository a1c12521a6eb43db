"""A tiny-preset model whose token scorer is decisive, so kept counts vary clearly from frame
to frame (ragged batches), for the tests of the cached serving path."""
from __future__ import annotations

import torch

from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive


def decisive_model(preset: str = "vldrive-tiny") -> VLDrive:
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name(preset)
    m = VLDrive(cfg).eval()
    with torch.no_grad():
        for lin in [*m.scorer.local_mlp, *m.scorer.score_mlp]:
            if isinstance(lin, torch.nn.Linear):
                lin.weight.normal_(0.0, 2.0 / lin.in_features ** 0.5)
                lin.bias.zero_()
        # centre the keep/drop margin so about 30% of random tokens are kept
        e = cfg.encoder
        lp = m.scorer(torch.randn(64, e.n_tokens, e.d_model,
                                  generator=torch.Generator().manual_seed(0)))
        m.scorer.score_mlp[-1].bias[1] -= (lp[..., 1] - lp[..., 0]).quantile(0.7)
    return m


def clip_feats(model: VLDrive, T: int, seed: int) -> torch.Tensor:
    """(1, T, N, C) random encoder features."""
    e = model.cfg.encoder
    return torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(seed))


def snapshot(x, path: str = "session"):
    """Everything ``x`` holds, walked recursively through its attributes: tensors as their raw
    bytes (bit-exact, NaN-safe, the unused rows of a cache buffer included), containers by
    element, other values as they are. Two snapshots are equal iff every field is."""
    if isinstance(x, torch.Tensor):
        t = x.detach().contiguous().reshape(-1)
        return ("tensor", str(x.dtype), tuple(x.shape), str(x.device),
                bytes(t.view(torch.uint8).cpu().numpy()) if t.numel() else b"")
    if isinstance(x, (list, tuple)) or type(x).__name__ == "deque":
        return (type(x).__name__, [snapshot(v, f"{path}[{i}]") for i, v in enumerate(x)])
    if isinstance(x, dict):
        return {k: snapshot(v, f"{path}.{k}") for k, v in x.items()}
    if isinstance(x, torch.nn.Module):
        raise AssertionError(f"{path}: an nn.Module inside per-session state")
    if hasattr(x, "__dict__"):
        return (type(x).__name__, {k: snapshot(v, f"{path}.{k}") for k, v in vars(x).items()})
    return x


def assert_same(a, b, path: str = "session") -> None:
    """Compare two snapshots, naming the first field that differs."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), f"{path}: fields {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b) and a and \
            a[0] in ("list", "tuple", "deque"):
        assert len(a[1]) == len(b[1]), f"{path}: {len(a[1])} items != {len(b[1])}"
        for i, (x, y) in enumerate(zip(a[1], b[1])):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, tuple) and len(a) == 2 and isinstance(a[1], dict):
        assert isinstance(b, tuple) and a[0] == b[0], f"{path}: {a[0]} != {b[0]}"
        assert_same(a[1], b[1], path)
    else:
        assert a == b, f"{path} differs"
