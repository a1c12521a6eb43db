"""scripts/encoder-only.py: the candidates' starting point keeps a trained checkpoint's encoder
bit for bit and draws every other weight as a fresh model of the same seed would."""
import importlib.util
from pathlib import Path

import pytest
import torch

from vldrive.checkpoint import load_checkpoint, save_checkpoint
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "encoder-only.py"


def _script():
    spec = importlib.util.spec_from_file_location("encoder_only", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_keeps_the_encoder_and_reinitialises_the_rest(tmp_path):
    torch.manual_seed(123)
    trained = VLDrive(VLDriveConfig.from_name("vldrive-tiny"))
    save_checkpoint(trained, tmp_path / "src", default_tokenizer())
    assert _script().main([str(tmp_path / "src"), str(tmp_path / "dst"), "--seed", "7"]) == 0

    got, _ = load_checkpoint(tmp_path / "dst")
    torch.manual_seed(7)
    fresh = VLDrive(VLDriveConfig.from_name("vldrive-tiny"))
    src, ref, out = trained.state_dict(), fresh.state_dict(), got.state_dict()
    assert out.keys() == src.keys()
    n_enc = 0
    for k, v in out.items():
        if k.startswith("encoder."):
            n_enc += 1
            assert torch.equal(v, src[k]), k
        else:
            assert torch.equal(v, ref[k]), k
    assert 0 < n_enc < len(out)
    # the non-encoder weights really changed: the two seeds draw different LMs
    assert any(not torch.equal(out[k], src[k]) for k in out if k.startswith("lm."))
    assert got.cfg == trained.cfg


def test_refuses_a_checkpoint_directory_that_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        _script().main([str(tmp_path / "nope"), str(tmp_path / "dst")])
