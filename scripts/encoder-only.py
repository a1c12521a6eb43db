#!/usr/bin/env python3
"""Keep a trained encoder, initialise everything else afresh: the starting point of the LM
stage of `make model` and of issue 14's candidates.

    .venv/bin/python scripts/encoder-only.py SRC DEST [--seed 0]
    .venv/bin/python scripts/encoder-only.py SRC DEST --encoder   (DEST: the frozen encoder alone)

SRC is a checkpoint directory or a frozen-encoder directory (config.json + encoder.safetensors,
`vldrive.checkpoint.save_encoder`; `checkpoints/vldrive-mini-encoder` is the one `make model`
starts from). The default writes an ordinary checkpoint directory for `vldrive train --init`:
SRC's encoder (`encoder.*`, bit for bit) with the LM, MEFA, scorer and heads drawn fresh from
`torch.manual_seed(seed)`, as an encoder-stage run would hand them over; the config is SRC's.
`--encoder` writes DEST as a frozen-encoder directory instead (SRC's encoder weights alone).

Why: the LM stage trains on a fixed encoder (the paper keeps LMDrive's pre-trained encoder
fixed), and `scripts/make-model.sh`'s own encoder stage lost the right turns (candidate 2).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from vldrive.checkpoint import (TOKENIZER_FILE, load_encoder_state, read_config,  # noqa: E402
                                save_checkpoint, save_encoder)
from vldrive.model import VLDrive  # noqa: E402
from vldrive.tokenizer import InstructionTokenizer  # noqa: E402


def encoder_only(src: str, dest: str, seed: int = 0, encoder_dir: bool = False) -> VLDrive:
    cfg = read_config(src)
    tok = InstructionTokenizer.load(Path(src) / TOKENIZER_FILE)
    torch.manual_seed(seed)
    fresh = VLDrive(cfg)
    sd = fresh.state_dict()
    sd.update(load_encoder_state(src, fresh))
    fresh.load_state_dict(sd, strict=True)
    meta = {"encoder_from": str(src)}
    if encoder_dir:
        save_encoder(fresh, dest, tok, metadata=meta)
    else:
        save_checkpoint(fresh, dest, tok, metadata={**meta, "seed": seed})
    return fresh


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dest")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoder", action="store_true",
                   help="write DEST as a frozen-encoder directory (the encoder's weights alone)")
    a = p.parse_args(argv)
    encoder_only(a.src, a.dest, a.seed, a.encoder)
    what = "frozen encoder" if a.encoder else f"the rest initialised with seed {a.seed}"
    print(f"{a.dest}: encoder of {a.src}, {what}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
