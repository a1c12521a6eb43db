"""Checkpoints: a directory of config.json + model.safetensors + tokenizer.json; a frozen
encoder: config.json + encoder.safetensors (the encoder's weights alone) + tokenizer.json.

Loading never unpickles: weights come from safetensors (or, for foreign `.pt` files,
`torch.load(weights_only=True)` in checkpoint_lmdrive). Also imports HF LLaMA-family language
models (config.json + model.safetensors[.index.json] with HF key names) and LMDrive encoders.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .checkpoint_lmdrive import import_lmdrive_encoder, load_lmdrive_checkpoint  # noqa: F401
from .config import ConfigError, LMConfig, VLDriveConfig
from .model import VLDrive
from .tokenizer import InstructionTokenizer

FORMAT = "vldrive-checkpoint"
VERSION = 1
CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE = "config.json", "model.safetensors", "tokenizer.json"
ENCODER_FILE, ENCODER_PREFIX = "encoder.safetensors", "encoder."
TRAINING_ONLY_PREFIXES = ("reconstructor.",)

DTYPES = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16,
          "bfloat16": torch.bfloat16}


def parse_dtype(name: str | torch.dtype) -> torch.dtype:
    if isinstance(name, torch.dtype):
        return name
    if name not in DTYPES:
        raise ValueError(f"dtype: must be one of fp32, bf16; got {name!r}")
    return DTYPES[name]


def save_checkpoint(model: VLDrive, directory: str | Path, tokenizer: InstructionTokenizer,
                    include_training: bool = False, metadata: dict | None = None) -> Path:
    """Write the three files. The reconstruction branch is saved only if include_training."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if tokenizer.vocab_size > model.cfg.lm.vocab_size:
        raise ValueError(f"tokenizer: vocab {tokenizer.vocab_size} exceeds lm.vocab_size "
                         f"{model.cfg.lm.vocab_size}")
    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()
          if include_training or not k.startswith(TRAINING_ONLY_PREFIXES)}
    save_file(sd, str(d / WEIGHTS_FILE), metadata={"format": FORMAT, "version": str(VERSION)})
    meta = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
            "has_training_branch": include_training and model.reconstructor is not None}
    if metadata:
        meta["metadata"] = metadata
    (d / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
    tokenizer.save(d / TOKENIZER_FILE)
    return d


def read_config(directory: str | Path) -> VLDriveConfig:
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: {path} not found")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT:
        raise ConfigError(f"format: {path} is not a {FORMAT} config")
    if meta.get("version") != VERSION:
        raise ConfigError(f"version: unsupported checkpoint version {meta.get('version')!r}")
    return VLDriveConfig.from_dict(meta["config"])


def load_checkpoint(directory: str | Path, dtype: str | torch.dtype = "fp32",
                    with_reconstruction: bool = False,
                    ) -> tuple[VLDrive, InstructionTokenizer]:
    """→ (model in eval mode, tokenizer). Strict: every serving key must be present, no
    unknown key is accepted; training-only keys are skipped unless with_reconstruction."""
    d = Path(directory)
    cfg = read_config(d)
    model = VLDrive(cfg, with_reconstruction=with_reconstruction)
    # never materialise the training branch for serving
    skip = (lambda k: k.startswith(TRAINING_ONLY_PREFIXES)) if not with_reconstruction else None
    got = _read_strict(d / WEIGHTS_FILE, model.state_dict(), "weights", skip)
    model.load_state_dict(got, strict=True)
    model = model.to(parse_dtype(dtype)).eval()
    tok = InstructionTokenizer.load(d / TOKENIZER_FILE)
    if tok.vocab_size > cfg.lm.vocab_size:
        raise ValueError(f"tokenizer: vocab {tok.vocab_size} exceeds lm.vocab_size "
                         f"{cfg.lm.vocab_size}")
    return model, tok


# ---------------------------------------------------------------- frozen encoder

def save_encoder(model: VLDrive, directory: str | Path, tokenizer: InstructionTokenizer,
                 metadata: dict | None = None) -> Path:
    """Write a frozen-encoder directory: the model's config (the encoder and sensor sections
    are what a user is checked against), its `encoder.*` weights alone, and the tokenizer.
    Why its own format: the LM stage trains on top of a fixed encoder (the paper keeps
    LMDrive's pre-trained encoder fixed, §4), so `make model` takes one as an input instead of
    retraining it, and the file must exist where the full checkpoint does not."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()
          if k.startswith(ENCODER_PREFIX)}
    save_file(sd, str(d / ENCODER_FILE), metadata={"format": FORMAT, "version": str(VERSION),
                                                    "contents": "encoder"})
    meta = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
            "contents": "encoder"}
    if metadata:
        meta["metadata"] = metadata
    (d / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
    tokenizer.save(d / TOKENIZER_FILE)
    return d


def load_encoder_state(directory: str | Path, model: VLDrive) -> dict[str, torch.Tensor]:
    """The `encoder.*` weights of a frozen-encoder directory or of a full checkpoint, for
    model (not changed). Strict: the directory's encoder and sensor configs must equal its
    (the same weights on other crops or another BEV grid would encode other features), and
    every encoder key of the model must be there with its shape, and no other."""
    d, cfg = Path(directory), model.cfg
    src = read_config(d)
    for part in ("encoder", "sensors"):
        if getattr(src, part) != getattr(cfg, part):
            raise ConfigError(f"{part}: {d / CONFIG_FILE}'s {part} config differs from the "
                              f"model's (preset {src.name!r} against {cfg.name!r})")
    path = d / ENCODER_FILE if (d / ENCODER_FILE).is_file() else d / WEIGHTS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"encoder: neither {d / ENCODER_FILE} nor {d / WEIGHTS_FILE} "
                                f"found")
    want = {k: v for k, v in model.state_dict().items() if k.startswith(ENCODER_PREFIX)}
    # a full checkpoint's other weights are not ours; in an encoder file they are an error
    skip = (lambda k: not k.startswith(ENCODER_PREFIX)) if path.name == WEIGHTS_FILE else None
    return _read_strict(path, want, "encoder weights", skip, f" in {path}")


def _read_strict(path: Path, want: dict[str, torch.Tensor], label: str,
                 skip=None, where: str = "") -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file for the keys of want, each with want's shape: a key
    want lacks (unless skip(key)), a shape that differs or a key of want the file lacks is a
    ValueError naming the key."""
    got: dict[str, torch.Tensor] = {}
    with safe_open(str(path), framework="pt") as f:
        for k in f.keys():
            if skip is not None and skip(k):
                continue
            if k not in want:
                raise ValueError(f"{label}: unexpected key {k!r}{where}")
            t = f.get_tensor(k)
            if tuple(t.shape) != tuple(want[k].shape):
                raise ValueError(f"{label}: {k!r} has shape {tuple(t.shape)}, "
                                 f"expected {tuple(want[k].shape)}{where}")
            got[k] = t
    missing = [k for k in want if k not in got]
    if missing:
        raise ValueError(f"{label}: missing key {missing[0]!r} ({len(missing)} missing){where}")
    return got


# ---------------------------------------------------------------- HF LLaMA-family import

def _hf_rope_theta(hf: dict) -> float:
    """RoPE base from an HF config of either generation, refusing scaled RoPE.

    transformers ≥ 5 writes ``rope_parameters: {"rope_type", "rope_theta", ...}`` and no
    top-level ``rope_theta``; older versions write ``rope_theta`` and ``rope_scaling``. Reading
    only the old key silently turned a non-default theta (Llama-3's 500000) into 10000, and
    scaled RoPE (linear, dynamic, yarn, llama3, ...) changes every frequency: this LM implements
    plain RoPE only, so anything but the default type is refused, not approximated.
    """
    params = hf.get("rope_parameters") or {}
    scaling = hf.get("rope_scaling") or {}
    for key, spec in (("rope_parameters", params), ("rope_scaling", scaling)):
        if not isinstance(spec, dict):
            raise ConfigError(f"{key}: expected an object, got {spec!r}")
        kind = spec.get("rope_type", spec.get("type", "default"))
        if kind != "default":
            raise ConfigError(f"{key}: rope_type {kind!r} is not supported (plain RoPE only), "
                              f"got {spec!r}")
        extra = sorted(set(spec) - {"rope_type", "type", "rope_theta"})
        if extra:
            raise ConfigError(f"{key}: {extra[0]!r} is not supported (plain RoPE only)")
    thetas = {float(v) for v in (params.get("rope_theta"), hf.get("rope_theta"),
                                 scaling.get("rope_theta")) if v is not None}
    if len(thetas) > 1:
        raise ConfigError(f"rope_theta: the config gives several values {sorted(thetas)}")
    return thetas.pop() if thetas else 10000.0


def hf_llama_config(hf: dict) -> LMConfig:
    """HF LlamaConfig dict → LMConfig; refuses what this LM does not implement."""
    act = hf.get("hidden_act", "silu")
    if act != "silu":
        raise ConfigError(f"hidden_act: only silu (SwiGLU) is supported, got {act!r}")
    theta = _hf_rope_theta(hf)
    if hf.get("attention_bias") or hf.get("mlp_bias"):
        raise ConfigError("attention_bias: biased projections are not supported")
    heads = hf["num_attention_heads"]
    if hf.get("head_dim") not in (None, hf["hidden_size"] // heads):
        raise ConfigError(f"head_dim: {hf['head_dim']} != hidden_size / num_attention_heads")
    return LMConfig(vocab_size=hf["vocab_size"], hidden=hf["hidden_size"],
                    n_layers=hf["num_hidden_layers"], n_heads=heads,
                    n_kv_heads=hf.get("num_key_value_heads") or heads,
                    ffn_dim=hf["intermediate_size"],
                    rope_theta=theta,
                    # LLaMA tokenizers put BOS first (add_bos_token, default true)
                    prepend_bos=bool(hf.get("add_bos_token", True)),
                    norm_eps=float(hf.get("rms_norm_eps", 1e-6)))


def _hf_weight_files(d: Path) -> list[Path]:
    single = d / "model.safetensors"
    if single.is_file():
        return [single]
    index = d / "model.safetensors.index.json"
    if index.is_file():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [d / s for s in shards]
    raise FileNotFoundError(f"checkpoint: no model.safetensors(.index.json) in {d} "
                            "(pickled .bin weights are refused)")


def import_hf_llama(directory: str | Path) -> tuple[LMConfig, dict[str, torch.Tensor]]:
    """HF LLaMA-family directory → (LMConfig, LiteLM state dict).

    Keys `model.X` map to `X`; `lm_head.weight` (the unused output head: VLDrive reads hidden
    states, not logits) and rotary buffers are dropped. Anything else unknown is an error.
    """
    d = Path(directory)
    cfg = hf_llama_config(json.loads((d / "config.json").read_text()))
    tok_cfg = d / "tokenizer_config.json"           # where HF tokenizers record add_bos_token
    if tok_cfg.is_file():
        cfg.prepend_bos = bool(json.loads(tok_cfg.read_text()).get("add_bos_token", True))
    cfg.validate()
    sd: dict[str, torch.Tensor] = {}
    for path in _hf_weight_files(d):
        with safe_open(str(path), framework="pt") as f:
            for k in f.keys():
                if k == "lm_head.weight" or k.endswith("rotary_emb.inv_freq"):
                    continue
                if not k.startswith("model."):
                    raise ValueError(f"weights: unexpected key {k!r} in {path.name}")
                sd[k[len("model."):]] = f.get_tensor(k)
    return cfg, sd


def vldrive_with_hf_llama(base: VLDriveConfig, directory: str | Path) -> VLDrive:
    """A VLDrive whose LM is the HF model in `directory` (other parts freshly initialised)."""
    lm_cfg, sd = import_hf_llama(directory)
    lm_cfg.attention = base.lm.attention
    lm_cfg.max_text_tokens = base.lm.max_text_tokens
    model = VLDrive(base.replace(lm=lm_cfg))
    missing, unexpected = model.lm.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ValueError(f"weights: missing {missing[:3]} unexpected {unexpected[:3]}")
    return model
