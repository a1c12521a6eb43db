"""`vldrive average`: one checkpoint whose weights are the (weighted) mean of several — a
"model soup" of training runs that started from the same checkpoint.

    vldrive average --out DIR CKPT CKPT [CKPT ...] [--weights W,W,...]

Why: the LM stage's closed-loop driving varies more between training seeds than between the
recipes it is asked to rank (candidate 28's recipe at seeds 0, 1, 2: short-split DS 82.9, 80.2,
58.8; `bench/results/candidates/`). Runs fine-tuned from one initial checkpoint for a few
hundred steps stay in one basin of the loss, where the mean of their weights is itself a good
model and usually better than the runs it averages (Wortsman et al. 2022, "Model soups") — at
the cost of one model, not an ensemble's N.

What is checked, before any weight is read: the checkpoints share one model config (the first
field that differs is named) and one tokenizer. Then every tensor: the same keys and shapes in
every file, float tensors averaged in float64 and written in their stored dtype; integer
tensors (BatchNorm's ``num_batches_tracked``) must be equal in every file, since a mean of
counters means nothing. Averaging runs from *different* initial checkpoints is not refused —
it cannot be seen from the files — but it gives no useful model: the sources' metadata (their
``init``) is printed for that reason.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from contextlib import ExitStack
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from vldrive.checkpoint import CONFIG_FILE, FORMAT, TOKENIZER_FILE, VERSION, WEIGHTS_FILE

__all__ = ["average_checkpoints", "add_arguments", "run"]


def _first_difference(a, b, path: str = "") -> str | None:
    """The dotted path of the first field where two JSON values differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}{k}"
            d = _first_difference(a[k], b[k], f"{path}{k}.")
            if d is not None:
                return d
        return None
    return None if a == b else path.rstrip(".") or "(root)"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _mean_tensors(src: list[Path], files, w: list[float]) -> dict[str, torch.Tensor]:
    """The weighted mean of every tensor of the open safetensors ``files`` (one per source)."""
    keys = sorted(files[0].keys())
    for d, f in zip(src[1:], files[1:]):
        other = set(f.keys())
        if other != set(keys):
            k = sorted(other.symmetric_difference(keys))[0]
            raise ValueError(f"weights: key {k!r} is in one of {src[0]}, {d} only")
    avg: dict[str, torch.Tensor] = {}
    for k in keys:
        ts = [f.get_tensor(k) for f in files]
        for d, t in zip(src[1:], ts[1:]):
            if t.shape != ts[0].shape or t.dtype != ts[0].dtype:
                raise ValueError(f"weights: {k!r} is {tuple(t.shape)} {t.dtype} in "
                                 f"{d}, {tuple(ts[0].shape)} {ts[0].dtype} in {src[0]}")
        if ts[0].is_floating_point():
            acc = torch.zeros(ts[0].shape, dtype=torch.float64)
            for wi, t in zip(w, ts):
                acc += wi * t.to(torch.float64)
            avg[k] = acc.to(ts[0].dtype).contiguous()
        else:
            for d, t in zip(src[1:], ts[1:]):
                if not torch.equal(t, ts[0]):
                    raise ValueError(f"weights: integer tensor {k!r} differs between "
                                     f"{src[0]} and {d}; it cannot be averaged")
            avg[k] = ts[0].contiguous()
    return avg


def average_checkpoints(sources: list[str | Path], out: str | Path,
                        weights: list[float] | None = None) -> Path:
    """Write the weighted mean of ``sources`` (checkpoint directories) to ``out`` → out.
    ``weights``: one non-negative number per source, not all zero (normalised to sum 1);
    default uniform."""
    src = [Path(s) for s in sources]
    if len(src) < 2:
        raise ValueError(f"checkpoints: need at least 2 to average, got {len(src)}")
    if weights is None:
        weights = [1.0] * len(src)
    if len(weights) != len(src):
        raise ValueError(f"weights: {len(weights)} given for {len(src)} checkpoints")
    if any(not w >= 0 for w in weights) or sum(weights) <= 0:      # `not >=` catches NaN
        raise ValueError(f"weights: must be >= 0 and not all zero, got {weights}")
    total = float(sum(weights))
    w = [float(x) / total for x in weights]

    # cheap checks first: configs and tokenizers, before any tensor is read
    metas = []
    for d in src:
        for fn in (CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE):
            if not (d / fn).is_file():
                raise FileNotFoundError(f"checkpoint: {d / fn} not found")
        meta = json.loads((d / CONFIG_FILE).read_text())
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise ValueError(f"checkpoint: {d} is not a {FORMAT} v{VERSION} checkpoint")
        metas.append(meta)
    for d, meta in zip(src[1:], metas[1:]):
        diff = _first_difference(metas[0]["config"], meta["config"])
        if diff is not None:
            raise ValueError(f"config: {d} differs from {src[0]} at {diff!r}; "
                             "only checkpoints of one model config can be averaged")
        if (d / TOKENIZER_FILE).read_bytes() != (src[0] / TOKENIZER_FILE).read_bytes():
            raise ValueError(f"tokenizer: {d} has another tokenizer than {src[0]}")

    with ExitStack() as stack:
        files = [stack.enter_context(safe_open(str(d / WEIGHTS_FILE), framework="pt"))
                 for d in src]
        avg = _mean_tensors(src, files, w)

    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    save_file(avg, str(o / WEIGHTS_FILE), metadata={"format": FORMAT, "version": str(VERSION)})
    meta = dict(metas[0])
    meta["metadata"] = {"average_of": [
        {"checkpoint": str(d), "weight": wi, "sha256": _sha256(d / WEIGHTS_FILE),
         "metadata": m.get("metadata")} for d, wi, m in zip(src, w, metas)]}
    (o / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
    (o / TOKENIZER_FILE).write_bytes((src[0] / TOKENIZER_FILE).read_bytes())
    return o


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoints", nargs="+", help="checkpoint directories (at least 2)")
    p.add_argument("--out", required=True, help="directory to write the averaged checkpoint")
    p.add_argument("--weights", default=None,
                   help="comma-separated weight per checkpoint (default: uniform)")


def run(args) -> int:
    weights = None
    if args.weights is not None:
        try:
            weights = [float(x) for x in args.weights.split(",")]
        except ValueError:
            raise ValueError(f"weights: must be comma-separated numbers, got {args.weights!r}")
    out = average_checkpoints(args.checkpoints, args.out, weights)
    meta = json.loads((out / CONFIG_FILE).read_text())["metadata"]["average_of"]
    for m in meta:
        md = m["metadata"] if isinstance(m["metadata"], dict) else {}
        init = (md.get("train") or {}).get("init", "?")
        print(f"[average] {m['weight']:.3f} × {m['checkpoint']} (init {init})")
    print(f"[average] {len(meta)} checkpoints -> {out}")
    return 0
