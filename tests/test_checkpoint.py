"""Checkpoint round trip (bit-exact), strict loading, HF LLaMA import, no unpickling."""
import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from vldrive.checkpoint import (import_hf_llama, load_checkpoint, save_checkpoint,
                                vldrive_with_hf_llama)
from vldrive.config import ConfigError, VLDriveConfig
from vldrive.lm import LiteLM, TokenLayout
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return VLDrive(VLDriveConfig.from_name("vldrive-tiny"), with_reconstruction=True).eval()


def test_round_trip_bit_exact(tiny, tmp_path):
    tok = default_tokenizer()
    save_checkpoint(tiny, tmp_path / "ck", tok)
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == [
        "config.json", "model.safetensors", "tokenizer.json"]
    model, tok2 = load_checkpoint(tmp_path / "ck")
    assert model.cfg == tiny.cfg
    ref = {k: v for k, v in tiny.state_dict().items() if not k.startswith("reconstructor.")}
    got = model.state_dict()
    assert ref.keys() == got.keys()
    for k in ref:
        assert torch.equal(ref[k], got[k]), k
    assert model.reconstructor is None          # the training branch is not built for serving
    text = "Turn left at the next intersection."
    assert tok2.encode(text) == tok.encode(text)
    # the same step gives the same bits
    e = tiny.cfg.encoder
    feats = torch.randn(1, e.n_tokens, e.d_model)
    outs = []
    for m in (tiny, model):
        s = m.new_state()
        m.set_instruction(s, tok.encode(text))
        outs.append(m.step([s], feats, clear_on_end=False)[0].waypoints)
    assert torch.equal(outs[0], outs[1])


def test_serving_checkpoint_excludes_training_branch(tiny, tmp_path):
    save_checkpoint(tiny, tmp_path / "a", default_tokenizer())
    assert not any(k.startswith("reconstructor.") for k in load_file(tmp_path / "a/model.safetensors"))
    save_checkpoint(tiny, tmp_path / "b", default_tokenizer(), include_training=True)
    keys = load_file(tmp_path / "b/model.safetensors").keys()
    assert any(k.startswith("reconstructor.") for k in keys)
    served, _ = load_checkpoint(tmp_path / "b")                 # skipped for serving
    assert served.reconstructor is None
    trained, _ = load_checkpoint(tmp_path / "b", with_reconstruction=True)
    assert torch.equal(trained.reconstructor.mask_embed, tiny.reconstructor.mask_embed)


def test_strict_loading_names_the_key(tiny, tmp_path):
    d = save_checkpoint(tiny, tmp_path / "ck", default_tokenizer())
    sd = load_file(d / "model.safetensors")
    k = "heads.end.2.bias"
    bad = dict(sd)
    del bad[k]
    save_file(bad, d / "model.safetensors")
    with pytest.raises(ValueError, match=r"weights: missing key 'heads.end.2.bias'"):
        load_checkpoint(d)
    bad = dict(sd)
    bad["heads.extra"] = torch.zeros(1)
    save_file(bad, d / "model.safetensors")
    with pytest.raises(ValueError, match=r"weights: unexpected key 'heads.extra'"):
        load_checkpoint(d)
    bad = dict(sd)
    bad[k] = torch.zeros(3)
    save_file(bad, d / "model.safetensors")
    with pytest.raises(ValueError, match=r"weights: 'heads.end.2.bias' has shape \(3,\), "
                                         r"expected \(2,\)"):
        load_checkpoint(d)
    meta = json.loads((d / "config.json").read_text())
    meta["config"]["lm"]["n_heads"] = 5
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match=r"^lm.n_heads: 5 does not divide lm.hidden 64"):
        load_checkpoint(d)


def test_pickle_files_are_never_loaded(tmp_path):
    """An HF directory with only a pickled pytorch_model.bin is refused, not unpickled."""
    d = tmp_path / "hf"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(dict(vocab_size=11, hidden_size=8,
        num_hidden_layers=1, num_attention_heads=2, intermediate_size=16)))
    (d / "pytorch_model.bin").write_bytes(b"\x80\x04not-a-safe-file")
    with pytest.raises(FileNotFoundError, match="pickled .bin weights are refused"):
        import_hf_llama(d)


def _hf_llama(tmp_path, shard=False, rope_theta=10000.0, vocab_size=320):
    hc = transformers.LlamaConfig(vocab_size=vocab_size, hidden_size=64, intermediate_size=160,
                                  num_hidden_layers=2, num_attention_heads=4,
                                  num_key_value_heads=2, rope_theta=rope_theta,
                                  rms_norm_eps=1e-5, max_position_embeddings=256)
    torch.manual_seed(1)
    m = transformers.LlamaForCausalLM(hc).eval()
    d = tmp_path / ("hf_sharded" if shard else "hf")
    kw = {"max_shard_size": "100KB"} if shard else {}
    m.save_pretrained(d, safe_serialization=True, **kw)
    return m, d


def _causal_vs_transformers(ref, cfg, sd, n):
    """(ours, transformers') last hidden states of one random n-token text, causal mode."""
    lm = LiteLM(cfg).eval()
    lm.load_state_dict(sd, strict=True)
    ids = torch.randint(0, 320, (1, n), generator=torch.Generator().manual_seed(n))
    z = torch.zeros(1, n, dtype=torch.long)
    lay = TokenLayout(torch.ones(1, n, dtype=torch.bool), torch.arange(n)[None], z, z, z - 1,
                      torch.ones(1, n, dtype=torch.bool))
    with torch.no_grad():
        return (lm.forward_full(lm.embed_tokens(ids), lay, attention="causal"),
                ref.model(input_ids=ids).last_hidden_state)


@pytest.mark.parametrize("shard", [False, True])
def test_import_hf_llama_matches_transformers(tmp_path, shard):
    ref, d = _hf_llama(tmp_path, shard)
    if shard:
        assert (d / "model.safetensors.index.json").is_file()
    cfg, sd = import_hf_llama(d)
    assert (cfg.hidden, cfg.n_layers, cfg.n_heads, cfg.n_kv_heads, cfg.ffn_dim) == (64, 2, 4, 2, 160)
    got, want = _causal_vs_transformers(ref, cfg, sd, 17)
    assert (got - want).abs().max() <= 1e-5


def test_vldrive_with_hf_llama_runs(tmp_path):
    ref, d = _hf_llama(tmp_path)
    model = vldrive_with_hf_llama(VLDriveConfig.from_name("vldrive-tiny"), d).eval()
    assert model.cfg.lm.hidden == 64 and model.cfg.lm.attention == "ddia"
    assert torch.equal(model.lm.embed_tokens.weight, ref.model.embed_tokens.weight)
    e = model.cfg.encoder
    s = model.new_state()
    model.set_instruction(s, [1, 2, 3])
    r = model.step([s], torch.randn(1, e.n_tokens, e.d_model))[0]
    assert r.waypoints.shape == (5, 2) and torch.isfinite(r.waypoints).all()


def test_hf_config_refusals(tmp_path):
    d = tmp_path / "hf"
    d.mkdir()
    base = dict(vocab_size=11, hidden_size=8, num_hidden_layers=1, num_attention_heads=2,
                intermediate_size=16)
    (d / "config.json").write_text(json.dumps({**base, "hidden_act": "gelu"}))
    with pytest.raises(ConfigError, match="^hidden_act: only silu"):
        import_hf_llama(d)
    (d / "config.json").write_text(json.dumps({**base, "rope_scaling": {"type": "linear"}}))
    with pytest.raises(ConfigError, match="^rope_scaling: rope_type .linear. is not supported"):
        import_hf_llama(d)


def test_import_hf_llama_reads_rope_parameters_of_transformers_5(tmp_path):
    # Llama-3's theta with GQA, from the config transformers 5 writes (rope_parameters, no
    # top-level rope_theta): reading only the old key would give 10000 and differ at once
    ref, d = _hf_llama(tmp_path, rope_theta=500000.0)
    written = json.loads((d / "config.json").read_text())
    assert "rope_theta" not in written and written["rope_parameters"]["rope_theta"] == 500000.0
    cfg, sd = import_hf_llama(d)
    assert cfg.rope_theta == 500000.0 and (cfg.n_heads, cfg.n_kv_heads) == (4, 2)
    got, want = _causal_vs_transformers(ref, cfg, sd, 40)
    off, _ = _causal_vs_transformers(ref, dataclasses.replace(cfg, rope_theta=10000.0), sd, 40)
    assert (got - want).abs().max() <= 1e-5
    assert (off - want).abs().max() > 1e-3          # the test can tell a wrong theta


@pytest.mark.parametrize("extra, message", [
    ({"rope_parameters": {"rope_type": "llama3", "factor": 8.0, "rope_theta": 500000.0}},
     "^rope_parameters: rope_type 'llama3' is not supported"),
    ({"rope_parameters": {"rope_type": "default", "rope_theta": 1e4, "factor": 2.0}},
     "^rope_parameters: 'factor' is not supported"),
    ({"rope_scaling": {"type": "linear", "factor": 2.0}},
     "^rope_scaling: rope_type 'linear' is not supported"),
    ({"rope_theta": 10000.0, "rope_parameters": {"rope_type": "default", "rope_theta": 5e5}},
     "^rope_theta: the config gives several values"),
])
def test_hf_rope_refusals(tmp_path, extra, message):
    d = tmp_path / "hf"
    d.mkdir()
    base = dict(vocab_size=11, hidden_size=8, num_hidden_layers=1, num_attention_heads=2,
                intermediate_size=16)
    (d / "config.json").write_text(json.dumps({**base, **extra}))
    with pytest.raises(ConfigError, match=message):
        import_hf_llama(d)


def test_hf_rope_theta_old_and_new_keys():
    from vldrive.checkpoint import hf_llama_config
    base = dict(vocab_size=11, hidden_size=8, num_hidden_layers=1, num_attention_heads=2,
                intermediate_size=16)
    assert hf_llama_config({**base, "rope_theta": 250000.0}).rope_theta == 250000.0
    assert hf_llama_config({**base, "rope_parameters": {"rope_type": "default",
                                                         "rope_theta": 5e5}}).rope_theta == 5e5
    assert hf_llama_config(base).rope_theta == 10000.0


def test_hf_llama_instructions_start_with_bos(tmp_path):
    # a pretrained LLaMA saw BOS-led sequences: the import turns prepend_bos on (off when the
    # tokenizer says add_bos_token false), serving puts BOS before the instruction only, and
    # the training path encodes it the same way
    from vldrive.tokenizer import default_tokenizer
    ref, d = _hf_llama(tmp_path, vocab_size=512)            # the default tokenizer's vocab
    cfg, _ = import_hf_llama(d)
    assert cfg.prepend_bos
    (d / "tokenizer_config.json").write_text(json.dumps({"add_bos_token": False}))
    assert not import_hf_llama(d)[0].prepend_bos
    (d / "tokenizer_config.json").unlink()
    model = vldrive_with_hf_llama(VLDriveConfig.from_name("vldrive-tiny"), d)
    tok = default_tokenizer()
    text = "Turn left at the next intersection."
    ins = model.check_text(text, "instruction", tok)
    assert ins.ids == tuple(tok.encode(text, add_bos=True)) and ins.ids[0] == tok.bos_id
    assert model.check_text(text, "notice", tok, base=len(ins.ids)).ids == tuple(tok.encode(text))
    # our own LM was trained without it: unchanged
    own = VLDrive(VLDriveConfig.from_name("vldrive-tiny"))
    assert own.check_text(text, "instruction", tok).ids == tuple(tok.encode(text))
    # and the BOS counts against the text budget
    from vldrive.session import check_text
    n = len(tok.encode(text))
    assert len(check_text(text, "instruction", max_tokens=n + 1, vocab_size=512, tokenizer=tok,
                          bos_id=tok.bos_id).ids) == n + 1
    with pytest.raises(ValueError, match=f"instruction: {n + 1} text tokens exceed the limit"):
        check_text(text, "instruction", max_tokens=n, vocab_size=512, tokenizer=tok,
                   bos_id=tok.bos_id)
