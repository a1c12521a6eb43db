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


def test_frozen_encoder_directory_round_trip(tmp_path):
    """--encoder writes the encoder alone; building from it gives the same starting point, bit
    for bit, as building from the full checkpoint; it is not a servable checkpoint."""
    from safetensors.torch import load_file

    from vldrive.checkpoint import ENCODER_FILE, WEIGHTS_FILE
    torch.manual_seed(123)
    trained = VLDrive(VLDriveConfig.from_name("vldrive-tiny"))
    save_checkpoint(trained, tmp_path / "src", default_tokenizer())
    mod = _script()
    assert mod.main([str(tmp_path / "src"), str(tmp_path / "enc"), "--encoder"]) == 0
    weights = load_file(str(tmp_path / "enc" / ENCODER_FILE))
    enc_keys = {k for k in trained.state_dict() if k.startswith("encoder.")}
    assert set(weights) == enc_keys
    assert not (tmp_path / "enc" / WEIGHTS_FILE).exists()
    with pytest.raises(Exception):
        load_checkpoint(tmp_path / "enc")

    assert mod.main([str(tmp_path / "src"), str(tmp_path / "a"), "--seed", "3"]) == 0
    assert mod.main([str(tmp_path / "enc"), str(tmp_path / "b"), "--seed", "3"]) == 0
    a, _ = load_checkpoint(tmp_path / "a")
    b, _ = load_checkpoint(tmp_path / "b")
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert all(torch.equal(sb[k], trained.state_dict()[k]) for k in enc_keys)


def _encoder_dir(tmp_path, cfg=None):
    from vldrive.checkpoint import save_encoder
    torch.manual_seed(5)
    m = VLDrive(cfg or VLDriveConfig.from_name("vldrive-tiny"))
    return save_encoder(m, tmp_path / "enc", default_tokenizer()), m


def test_load_encoder_state_refuses_another_encoder_config(tmp_path):
    from vldrive.checkpoint import load_encoder_state
    from vldrive.config import ConfigError
    enc, _ = _encoder_dir(tmp_path)
    other = VLDrive(VLDriveConfig.from_name("vldrive-mini"))
    with pytest.raises(ConfigError, match=r"^encoder: .*config\.json's encoder config differs"):
        load_encoder_state(enc, other)


def test_load_encoder_state_refuses_unexpected_missing_and_misshapen_keys(tmp_path):
    from safetensors.torch import load_file, save_file

    from vldrive.checkpoint import ENCODER_FILE, load_encoder_state
    enc, m = _encoder_dir(tmp_path)
    path = enc / ENCODER_FILE
    good = load_file(str(path))
    assert set(load_encoder_state(enc, m)) == set(good)

    save_file({**good, "lm.extra": torch.zeros(1)}, str(path))
    with pytest.raises(ValueError, match=r"unexpected key 'lm\.extra'"):
        load_encoder_state(enc, m)
    first = sorted(good)[0]
    save_file({k: v for k, v in good.items() if k != first}, str(path))
    with pytest.raises(ValueError, match=rf"missing key '{first}' \(1 missing\)"):
        load_encoder_state(enc, m)
    big = next(k for k, v in sorted(good.items()) if v.dim() >= 1)
    save_file({**good, big: torch.zeros(good[big].shape[0] + 1, *good[big].shape[1:])},
              str(path))
    with pytest.raises(ValueError, match=rf"'{big}' has shape"):
        load_encoder_state(enc, m)
