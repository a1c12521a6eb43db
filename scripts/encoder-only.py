#!/usr/bin/env python3
"""Keep a checkpoint's encoder, initialise everything else afresh: the starting point of the
LM-stage candidates of issue 14 (`.cache/model/enc_old` in their reports).

    .venv/bin/python scripts/encoder-only.py SRC DEST [--seed 0]

Why: `scripts/make-model.sh`'s new encoder lost the right turns (candidate 2), so the LM-stage
candidates train on the shipped checkpoint's encoder (`encoder.*`) with the LM, MEFA, scorer and
heads drawn fresh from `torch.manual_seed(seed)`, as an encoder-stage run would hand them over.
The config is SRC's. The result is an ordinary checkpoint directory for `vldrive train --init`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vldrive.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from vldrive.model import VLDrive  # noqa: E402

KEEP = "encoder."


def encoder_only(src: str, dest: str, seed: int = 0) -> VLDrive:
    trained, tok = load_checkpoint(src)
    torch.manual_seed(seed)
    fresh = VLDrive(trained.cfg)
    sd = fresh.state_dict()
    kept = {k: v for k, v in trained.state_dict().items() if k.startswith(KEEP)}
    if not kept:
        raise ValueError(f"{src}: no {KEEP}* weights")
    sd.update(kept)
    fresh.load_state_dict(sd, strict=True)
    save_checkpoint(fresh, dest, tok, metadata={"encoder_from": str(src), "seed": seed})
    return fresh


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dest")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    encoder_only(a.src, a.dest, a.seed)
    print(f"{a.dest}: encoder of {a.src}, the rest initialised with seed {a.seed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
