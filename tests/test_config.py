"""Configs: presets, validation naming the bad field, JSON round trip, parameter counts."""
import dataclasses
import json
import subprocess
import sys

import pytest

from vldrive.config import PRESETS, ConfigError, LMConfig, VLDriveConfig


def test_presets_validate_and_round_trip():
    assert {"vldrive-tiny", "vldrive-small", "vldrive-llama-star", "vldrive-tinyllama"} <= set(PRESETS)
    for name in PRESETS:
        cfg = VLDriveConfig.from_name(name)
        assert cfg.name == name
        assert VLDriveConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_paper_presets_have_paper_hyperparameters():
    for name in ("vldrive-llama-star", "vldrive-tinyllama"):
        c = VLDriveConfig.from_name(name)
        assert (c.encoder.n_tokens, c.encoder.d_model) == (106, 256)
        assert (c.pruning.keep_ratio, c.mefa.memory_frames) == (0.3, 10)
        assert (c.loss.prun_weight, c.loss.rec_weight, c.loss.end_weight) == (10.0, 1.0, 0.2)
        assert (c.mefa.qformer_hidden, c.mefa.qformer_layers, c.mefa.cross_attention_freq) == (768, 12, 2)
    s = VLDriveConfig.from_name("vldrive-llama-star").lm
    assert (s.n_layers, s.hidden, s.n_heads, s.ffn_dim, s.vocab_size) == (4, 4096, 32, 11008, 32000)
    t = VLDriveConfig.from_name("vldrive-tinyllama").lm
    assert (t.n_layers, t.hidden, t.n_heads, t.n_kv_heads, t.ffn_dim, t.vocab_size,
            t.rope_theta, t.norm_eps) == (22, 2048, 32, 4, 5632, 32000, 10000.0, 1e-5)


@pytest.mark.parametrize("path,value,message", [
    (("lm", "n_heads"), 7, r"^lm.n_heads: 7 does not divide lm.hidden 64$"),
    (("lm", "n_kv_heads"), 3, r"^lm.n_kv_heads: 3 does not divide lm.n_heads 4$"),
    (("lm", "attention"), "sparse", r"^lm.attention: must be 'ddia' or 'causal'"),
    (("pruning", "keep_ratio"), 0.0, r"^pruning.keep_ratio: must be in \(0, 1\]"),
    (("encoder", "front_size"), 100, r"^encoder.front_size: must be a multiple of 32"),
    (("encoder", "bev_pool"), 3, r"^encoder.bev_pool: 3 must divide the cropped BEV size 20$"),
    (("mefa", "memory_frames"), 0, r"^mefa.memory_frames: must be a positive integer, got 0$"),
    (("frame_window",), -1, r"^frame_window: must be a positive integer, got -1$"),
    (("pruning", "min_keep"), 50, r"^pruning.min_keep: 50 exceeds the encoder's 22 tokens$"),
])
def test_validation_names_the_field(path, value, message):
    d = VLDriveConfig.from_name("vldrive-tiny").to_dict()
    target = d
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value
    with pytest.raises(ConfigError, match=message):
        VLDriveConfig.from_dict(d)


def test_unknown_fields_and_presets_rejected():
    d = VLDriveConfig.from_name("vldrive-tiny").to_dict()
    d["lm"]["hiddden"] = 3
    with pytest.raises(ConfigError, match=r"^lm.hiddden: unknown config field$"):
        VLDriveConfig.from_dict(d)
    with pytest.raises(ConfigError, match=r"^preset: unknown preset 'nope'"):
        VLDriveConfig.from_name("nope")
    with pytest.raises(ConfigError, match=r"^lm.head_dim|^lm.n_heads"):
        LMConfig(hidden=30, n_heads=10, n_kv_heads=2).validate()


def _info(preset):
    out = subprocess.run([sys.executable, "-m", "apps.cli", "info", "--preset", preset, "--json"],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.parametrize("preset", ["vldrive-llama-star", "vldrive-tinyllama"])
def test_paper_presets_serving_total_near_paper(preset):
    rep = _info(preset)
    total = rep["serving_total"]
    assert 1.05e9 <= total <= 1.45e9, total
    assert total == sum(rep["components"].values())
    # LMDrive's encoder: 31,236,672 parameters used by its forward
    assert rep["components"]["encoder"] == 31_236_672
    # the unused output head + LMDrive's Q-Former word table close most of the gap to 1.3 B
    gap = sum(rep["not_built"].values())
    assert abs(total + gap - 1.3e9) < 0.1e9


def test_info_counts_match_allocated_model():
    import torch
    from vldrive.model import VLDrive
    rep = _info("vldrive-tiny")
    m = VLDrive(VLDriveConfig.from_name("vldrive-tiny"))
    assert rep["serving_total"] == sum(p.numel() for p in m.parameters())
    assert rep["components"]["lm_layers"] == sum(p.numel() for p in m.lm.layers.parameters()) + \
        m.lm.norm.weight.numel()
    text = subprocess.run([sys.executable, "-m", "apps.cli", "info", "--preset", "vldrive-tiny"],
                          capture_output=True, text=True, check=True).stdout
    assert "serving total" in text and "encoder" in text


# --- presets as deltas of one base -----------------------------------------------------------

def test_shipped_checkpoint_config_is_the_mini_preset():
    # the delta form must rebuild exactly the config the shipped model was trained with
    import json
    from pathlib import Path
    ck = Path(__file__).resolve().parents[1] / "checkpoints" / "vldrive-mini" / "config.json"
    shipped = json.loads(ck.read_text())["config"]
    preset = json.loads(json.dumps(VLDriveConfig.from_name("vldrive-mini").to_dict()))
    # every field the checkpoint records equals the preset's; fields added since (their
    # defaults reproduce the old behaviour, e.g. loss.end_pos_weight = 1) load as defaults
    for comp, value in shipped.items():
        if isinstance(value, dict):
            for k, v in value.items():
                assert preset[comp][k] == v, f"{comp}.{k}"
        else:
            assert preset[comp] == value, comp
    assert VLDriveConfig.from_dict(shipped).to_dict() == VLDriveConfig.from_name(
        "vldrive-mini").to_dict()


def test_derive_changes_only_the_named_fields():
    from vldrive.config import derive
    base = VLDriveConfig.from_name("vldrive-small")
    d = derive(base, "x", encoder={"bev_pool": 5}, frame_window=7)
    assert d.name == "x" and d.frame_window == 7 and d.encoder.bev_pool == 5
    assert base.encoder.bev_pool == 10                     # the base is not modified
    for comp in ("pruning", "mefa", "lm", "heads", "loss", "sensors"):
        assert getattr(d, comp) == getattr(base, comp)
    assert dataclasses.replace(d.encoder, bev_pool=10) == base.encoder
    with pytest.raises(TypeError):
        derive(base, "y", lm={"no_such_field": 1})


def test_paper_presets_are_the_base():
    # every dataclass default is the paper's model: TinyLLaMA, R = 0.3, Z = 10, BERT Q-Former
    t = VLDriveConfig.from_name("vldrive-tinyllama")
    assert dataclasses.replace(t, name="custom") == VLDriveConfig()
    s = VLDriveConfig.from_name("vldrive-llama-star")
    assert (s.lm.hidden, s.lm.n_layers, s.lm.n_kv_heads, s.lm.ffn_dim) == (4096, 4, 32, 11008)
    assert (s.pruning, s.mefa, s.encoder) == (t.pruning, t.mefa, t.encoder)
