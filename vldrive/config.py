"""Model configuration: one dataclass per component, composed into `VLDriveConfig`.

Importable without torch (the server's CLI and the simulator read presets without it).
Every config validates itself and names the offending field, e.g.
``ConfigError("lm.n_heads: 30 does not divide lm.hidden 512")``.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field, fields
from typing import Any


class ConfigError(ValueError):
    """A config field is invalid; the message starts with the dotted field name."""


def _require(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {msg}")


def _positive_int(value: Any, name: str) -> None:
    _require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
             name, f"must be a positive integer, got {value!r}")


@dataclass
class EncoderConfig:
    """LMDrive's "memfuser" vision encoder (ResNet-d cameras + PointPillars LiDAR + transformer).

    The defaults are LMDrive's exact sizes (N = 106 tokens of C = 256).
    """
    front_size: int = 224            # front view crop (square), stride-32 → 7×7 tokens
    side_size: int = 128             # left / right / rear / center crops → 4×4 tokens each
    stem_width: int = 32             # ResNet-d deep stem width (3→w→w→2w)
    layers: tuple[int, ...] = (3, 4, 6, 3)   # Bottleneck blocks per stage (resnet50d)
    base_width: int = 64             # bottleneck width of stage 1; stage s uses base·2^s, out ×4
    d_model: int = 256               # C: transformer width and output token width
    n_heads: int = 8
    ffn_dim: int = 2048
    enc_layers: int = 1
    dec_layers: int = 3
    dropout: float = 0.1             # only active in training mode
    lidar_x_range: tuple[float, float] = (-25.0, 35.0)
    lidar_y_range: tuple[float, float] = (-30.0, 30.0)
    pixels_per_meter: float = 4.0    # pillar grid resolution (240×240 at the defaults)
    pillar_channels: int = 32        # PointNet 9→32→32
    lidar_channels: tuple[int, int, int] = (32, 64, 64)   # conv stages at strides 2/4/8
    bev_crop: int = 5                # crop [c:-c] of the stride-4 BEV map (60² → 50²)
    bev_pool: int = 10               # BEV output pooled to bev_pool² tokens
    num_waypoint_queries: int = 5
    max_points: int = 40000

    @property
    def grid_size(self) -> int:
        return int(round((self.lidar_x_range[1] - self.lidar_x_range[0]) * self.pixels_per_meter))

    @property
    def bev_size(self) -> int:
        return self.grid_size // 4 - 2 * self.bev_crop

    @property
    def n_tokens(self) -> int:
        # pooled BEV grid + 1 traffic-light query + waypoint queries
        return self.bev_pool ** 2 + 1 + self.num_waypoint_queries

    def validate(self, prefix: str = "encoder") -> None:
        for name in ("front_size", "side_size", "stem_width", "base_width", "d_model", "n_heads",
                     "ffn_dim", "enc_layers", "dec_layers", "pillar_channels", "bev_pool",
                     "num_waypoint_queries", "max_points"):
            _positive_int(getattr(self, name), f"{prefix}.{name}")
        _require(self.bev_crop >= 0, f"{prefix}.bev_crop", f"must be >= 0, got {self.bev_crop}")
        for name in ("front_size", "side_size"):
            _require(getattr(self, name) % 32 == 0, f"{prefix}.{name}",
                     f"must be a multiple of 32 (ResNet stride), got {getattr(self, name)}")
        _require(self.d_model % self.n_heads == 0, f"{prefix}.n_heads",
                 f"{self.n_heads} does not divide {prefix}.d_model {self.d_model}")
        _require(len(self.layers) == 4 and all(isinstance(x, int) and x > 0 for x in self.layers),
                 f"{prefix}.layers", f"must be 4 positive block counts, got {self.layers!r}")
        _require(len(self.lidar_channels) == 3, f"{prefix}.lidar_channels",
                 f"must have 3 entries, got {self.lidar_channels!r}")
        x0, x1 = self.lidar_x_range
        y0, y1 = self.lidar_y_range
        _require(x1 > x0, f"{prefix}.lidar_x_range", f"empty range {self.lidar_x_range}")
        _require(abs((x1 - x0) - (y1 - y0)) < 1e-9, f"{prefix}.lidar_y_range",
                 "must span the same length as lidar_x_range (square BEV grid)")
        _require(self.pixels_per_meter > 0, f"{prefix}.pixels_per_meter", "must be > 0")
        _require(self.grid_size % 8 == 0, f"{prefix}.pixels_per_meter",
                 f"grid size {self.grid_size} must be a multiple of 8 (conv strides 2/4/8)")
        _require(self.bev_size > 0 and self.bev_size % self.bev_pool == 0, f"{prefix}.bev_pool",
                 f"{self.bev_pool} must divide the cropped BEV size {self.bev_size}")


@dataclass
class PruningConfig:
    """CCDP: token sparsification (eqs. 1-4) and the training-only reconstruction branch."""
    # False: the ablation "w/o CCDP" (paper Table 3): every token kept, no scorer decision,
    # no L_prun / L_rec
    enabled: bool = True
    keep_ratio: float = 0.3          # R: target fraction of kept tokens (L_prun)
    min_keep: int = 8                # inference never keeps fewer tokens than this
    gumbel_tau: float = 1.0
    rec_layers: int = 4              # reconstruction transformer (training only)
    rec_heads: int = 8
    rec_ffn_dim: int = 1024

    def validate(self, prefix: str = "pruning") -> None:
        _require(0.0 < self.keep_ratio <= 1.0, f"{prefix}.keep_ratio",
                 f"must be in (0, 1], got {self.keep_ratio}")
        _positive_int(self.min_keep, f"{prefix}.min_keep")
        _require(self.gumbel_tau > 0, f"{prefix}.gumbel_tau", f"must be > 0, got {self.gumbel_tau}")
        for name in ("rec_layers", "rec_heads", "rec_ffn_dim"):
            _positive_int(getattr(self, name), f"{prefix}.{name}")


@dataclass
class MEFAConfig:
    """Memory bank + temporal encoding + BLIP-2-style Q-Former with kept tokens as queries."""
    # False: the ablation "w/o MEFA" (paper Table 3): no memory bank, no temporal encoding —
    # the kept-token queries cross-attend the current frame's features alone (a plain Q-Former)
    enabled: bool = True
    memory_frames: int = 10          # Z
    te_hidden: int = 512             # TE = MLP([F; B_avg]) hidden width
    qformer_hidden: int = 768
    qformer_layers: int = 12
    qformer_heads: int = 12
    qformer_ffn_dim: int = 3072
    cross_attention_freq: int = 2    # cross-attention in every 2nd layer, as BLIP-2
    norm_eps: float = 1e-12          # BERT LayerNorm eps

    def validate(self, prefix: str = "mefa") -> None:
        for name in ("memory_frames", "te_hidden", "qformer_hidden", "qformer_layers",
                     "qformer_heads", "qformer_ffn_dim", "cross_attention_freq"):
            _positive_int(getattr(self, name), f"{prefix}.{name}")
        _require(self.qformer_hidden % self.qformer_heads == 0, f"{prefix}.qformer_heads",
                 f"{self.qformer_heads} does not divide {prefix}.qformer_hidden {self.qformer_hidden}")


@dataclass
class LMConfig:
    """Lite LLaMA: RMSNorm, RoPE, GQA, SwiGLU; DDIA or plain causal attention."""
    vocab_size: int = 32000
    hidden: int = 2048
    n_layers: int = 22
    n_heads: int = 32
    n_kv_heads: int = 4
    ffn_dim: int = 5632
    rope_theta: float = 10000.0
    norm_eps: float = 1e-5
    attention: str = "ddia"          # "ddia" (the paper) or "causal" (a plain LLaMA)
    max_text_tokens: int = 256       # all text segments of one session together
    # the instruction starts with the tokenizer's BOS: pretrained LLaMA-family LMs were trained
    # on BOS-led sequences (the HF import sets it); our own LMs were trained without it
    prepend_bos: bool = False

    @property
    def head_dim(self) -> int:
        return self.hidden // self.n_heads

    def validate(self, prefix: str = "lm") -> None:
        for name in ("vocab_size", "hidden", "n_layers", "n_heads", "n_kv_heads", "ffn_dim",
                     "max_text_tokens"):
            _positive_int(getattr(self, name), f"{prefix}.{name}")
        _require(self.hidden % self.n_heads == 0, f"{prefix}.n_heads",
                 f"{self.n_heads} does not divide {prefix}.hidden {self.hidden}")
        _require(self.head_dim % 2 == 0, f"{prefix}.n_heads",
                 f"head dim {self.head_dim} must be even for RoPE")
        _require(self.n_heads % self.n_kv_heads == 0, f"{prefix}.n_kv_heads",
                 f"{self.n_kv_heads} does not divide {prefix}.n_heads {self.n_heads}")
        _require(self.attention in ("ddia", "causal"), f"{prefix}.attention",
                 f"must be 'ddia' or 'causal', got {self.attention!r}")
        _require(self.rope_theta > 0, f"{prefix}.rope_theta", "must be > 0")
        _require(self.norm_eps > 0, f"{prefix}.norm_eps", "must be > 0")


@dataclass
class HeadsConfig:
    num_waypoints: int = 5           # 5 × (x, y), 0.5 s apart
    end_classes: int = 2

    def validate(self, prefix: str = "heads") -> None:
        _positive_int(self.num_waypoints, f"{prefix}.num_waypoints")
        _require(self.end_classes == 2, f"{prefix}.end_classes", "must be 2")


@dataclass
class LossConfig:
    waypoint_weight: float = 1.0
    end_weight: float = 0.2          # LMDrive's 0.2 · CE(end flag)
    # weight of the positive class (the instruction is done) in CE(end): positives are ~1 % of
    # LM frames, so unweighted the flag learns "never"; 1.0 is LMDrive's plain CE
    end_pos_weight: float = 1.0
    prun_weight: float = 10.0        # λ1
    rec_weight: float = 1.0          # λ2

    def validate(self, prefix: str = "loss") -> None:
        for f in fields(self):
            _require(getattr(self, f.name) >= 0, f"{prefix}.{f.name}", "must be >= 0")


@dataclass
class SensorConfig:
    """What a client sends and how the server pre-processes it (LMDrive's agent pipeline).

    Front: native W×H → resize so the short side is `front_resize` → centre crop
    encoder.front_size. Left/right/rear: native → resize to `side_resize` → centre crop
    encoder.side_size. Centre view: a centre crop of encoder.side_size from the NATIVE front
    image (no resize). LiDAR: float32 (x, y, z, intensity) in the model's LiDAR frame; points
    within ±ego_box m of the ego removed; more than encoder.max_points subsampled.
    The defaults are LMDrive's (800×600 front, 400×300 sides).
    """
    front_width: int = 800
    front_height: int = 600
    front_resize: int = 256
    side_width: int = 400
    side_height: int = 300
    side_resize: int = 146
    ego_box: float = 1.2

    def validate(self, prefix: str = "sensors") -> None:
        for name in ("front_width", "front_height", "front_resize", "side_width",
                     "side_height", "side_resize"):
            _positive_int(getattr(self, name), f"{prefix}.{name}")
        _require(self.ego_box >= 0, f"{prefix}.ego_box", "must be >= 0")


@dataclass
class VLDriveConfig:
    name: str = "custom"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    pruning: PruningConfig = field(default_factory=PruningConfig)
    mefa: MEFAConfig = field(default_factory=MEFAConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    frame_window: int = 40           # LM frames visible to a visual query (incl. its own)
    lm_frame_stride: int = 2         # LM commits every 2nd frame (0.2 s at 10 Hz)
    end_threshold: float = 0.75      # P(end) above this clears the frame cache

    def validate(self) -> "VLDriveConfig":
        self.encoder.validate()
        self.pruning.validate()
        self.mefa.validate()
        self.lm.validate()
        self.heads.validate()
        self.loss.validate()
        self.sensors.validate()
        sn, e = self.sensors, self.encoder
        _require(min(sn.front_width, sn.front_height) >= sn.front_resize >= e.front_size,
                 "sensors.front_resize", f"{sn.front_resize} must lie between encoder.front_size "
                 f"{e.front_size} and the front image's short side")
        _require(min(sn.side_width, sn.side_height) >= sn.side_resize >= e.side_size,
                 "sensors.side_resize", f"{sn.side_resize} must lie between encoder.side_size "
                 f"{e.side_size} and the side images' short side")
        _positive_int(self.frame_window, "frame_window")
        _positive_int(self.lm_frame_stride, "lm_frame_stride")
        _require(0.0 < self.end_threshold < 1.0, "end_threshold",
                 f"must be in (0, 1), got {self.end_threshold}")
        _require(self.pruning.min_keep <= self.encoder.n_tokens, "pruning.min_keep",
                 f"{self.pruning.min_keep} exceeds the encoder's {self.encoder.n_tokens} tokens")
        _require(self.encoder.d_model % self.pruning.rec_heads == 0, "pruning.rec_heads",
                 f"{self.pruning.rec_heads} does not divide encoder.d_model {self.encoder.d_model}")
        _require(self.encoder.d_model % 2 == 0, "encoder.d_model", "must be even (C/2 scorer)")
        return self

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "VLDriveConfig":
        sub = {"encoder": EncoderConfig, "pruning": PruningConfig, "mefa": MEFAConfig,
               "lm": LMConfig, "heads": HeadsConfig, "loss": LossConfig,
               "sensors": SensorConfig}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown config field")
        kwargs: dict[str, Any] = {}
        for k, v in d.items():
            if k in sub:
                sub_known = {f.name for f in fields(sub[k])}
                bad = sorted(set(v) - sub_known)
                if bad:
                    raise ConfigError(f"{k}.{bad[0]}: unknown config field")
                vals = {kk: tuple(vv) if isinstance(vv, list) else vv for kk, vv in v.items()}
                kwargs[k] = sub[k](**vals)
            else:
                kwargs[k] = v
        return cls(**kwargs).validate()

    @classmethod
    def from_name(cls, name: str) -> "VLDriveConfig":
        if name not in PRESETS:
            raise ConfigError(f"preset: unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name]().validate()

    def replace(self, **kw) -> "VLDriveConfig":
        return dataclasses.replace(self, **kw).validate()


# --- presets ---------------------------------------------------------------------------------
# One base, the paper's model (every dataclass default: LMDrive's encoder, R = 0.3, Z = 10, a
# BERT-base Q-Former, TinyLLaMA), and each preset a delta of the base or of another preset: a
# preset names only what it changes, so what two presets share is written once.

_COMPONENTS = ("encoder", "pruning", "mefa", "lm", "heads", "loss", "sensors")


def derive(base: VLDriveConfig, name: str, **changes: Any) -> VLDriveConfig:
    """``base`` with ``changes`` applied: a component given as a dict replaces only the fields
    it names (``encoder={"d_model": 128}``); other keys replace top-level fields."""
    kwargs: dict[str, Any] = {"name": name}
    for key, value in changes.items():
        if key in _COMPONENTS and isinstance(value, dict):
            value = dataclasses.replace(getattr(base, key), **value)
        kwargs[key] = value
    return dataclasses.replace(base, **kwargs)


def _tinyllama() -> VLDriveConfig:
    return derive(VLDriveConfig(), "vldrive-tinyllama")


def _llama_star() -> VLDriveConfig:
    # the paper's LLaMA* (4 LLaMA-7B-wide layers, full multi-head K/V)
    return derive(_tinyllama(), "vldrive-llama-star",
                  lm={"hidden": 4096, "n_layers": 4, "n_kv_heads": 32, "ffn_dim": 11008,
                      "norm_eps": 1e-6})


def _small() -> VLDriveConfig:
    # The CPU serving size: LMDrive's token layout (106 × 256 → 128-wide here) from a reduced
    # encoder (smaller crops and LiDAR grid) feeding a 4-layer 512-wide LM; real time on 2 cores.
    return derive(
        VLDriveConfig(), "vldrive-small",
        encoder={"front_size": 128, "side_size": 64, "stem_width": 16, "layers": (1, 1, 1, 1),
                 "base_width": 16, "d_model": 128, "n_heads": 4, "ffn_dim": 256,
                 "dec_layers": 2, "pixels_per_meter": 2.0, "pillar_channels": 16,
                 "lidar_channels": (16, 32, 32)},
        pruning={"rec_heads": 4, "rec_ffn_dim": 256},
        mefa={"te_hidden": 128, "qformer_hidden": 256, "qformer_layers": 4, "qformer_heads": 4,
              "qformer_ffn_dim": 512},
        lm={"vocab_size": 512, "hidden": 512, "n_layers": 4, "n_heads": 8, "n_kv_heads": 2,
            "ffn_dim": 1376},
        sensors={"front_width": 400, "front_height": 300, "front_resize": 146,
                 "side_width": 200, "side_height": 150, "side_resize": 73})


def _mini() -> VLDriveConfig:
    # The shipped default (trained by `make model`): vldrive-small's sensors and encoder layout
    # with a 5×5 pooled BEV (31 tokens per frame, ~10 kept) and a 256-wide LM, so that a
    # 40-frame training clip is ~450 LM tokens and the whole model is < 25 MB in fp32.
    # Encoder dropout off: with attention dropout the attention cannot take the fused SDPA
    # kernel, and the training step was 1.75× slower (1.74 → 0.99 s per 32 frames).
    small = _small()
    return derive(
        small, "vldrive-mini",
        encoder={"dropout": 0.0, "bev_pool": 5},
        pruning={"min_keep": 6, "rec_layers": 2},
        mefa={"qformer_hidden": 192, "qformer_layers": 2, "qformer_ffn_dim": 384},
        lm={"hidden": 256, "ffn_dim": 688},
        # the end flag's positives (~1 % of LM frames) count 10× in its CE (recipe mini-lm)
        loss={"end_pos_weight": 10.0},
        # 20 LM frames of context at LM-frame stride 6 (12 s): what the default model is
        # trained on (make model's chain, issue 14): a roundabout's third exit needs the two
        # branches already passed in view, and an 8 s window held only one at branch 3
        frame_window=20, lm_frame_stride=6)


def _tiny() -> VLDriveConfig:
    # Same structure as the paper model, every width shrunk: a step takes milliseconds on CPU.
    return derive(
        VLDriveConfig(), "vldrive-tiny",
        encoder={"front_size": 64, "side_size": 32, "stem_width": 8, "layers": (1, 1, 1, 1),
                 "base_width": 8, "d_model": 32, "n_heads": 4, "ffn_dim": 64, "dec_layers": 1,
                 "pixels_per_meter": 2.0, "pillar_channels": 8, "lidar_channels": (8, 16, 16),
                 "bev_pool": 4},
        pruning={"min_keep": 3, "rec_heads": 4, "rec_ffn_dim": 64},
        mefa={"te_hidden": 32, "qformer_hidden": 48, "qformer_layers": 2, "qformer_heads": 4,
              "qformer_ffn_dim": 96},
        lm={"vocab_size": 512, "hidden": 64, "n_layers": 2, "n_heads": 4, "n_kv_heads": 2,
            "ffn_dim": 128, "max_text_tokens": 128},
        sensors={"front_width": 200, "front_height": 150, "front_resize": 73,
                 "side_width": 100, "side_height": 75, "side_resize": 37})


# The paper's Table 3 ablations: (component, field, value) each
ABLATIONS: dict[str, tuple[str, str, Any]] = {
    "ccdp": ("pruning", "enabled", False),        # w/o CCDP: all tokens kept
    "mefa": ("mefa", "enabled", False),           # w/o MEFA: no memory bank / TE
    "ddia": ("lm", "attention", "causal"),        # w/o DDIA: plain causal attention
}


def ablate(cfg: VLDriveConfig, *names: str) -> VLDriveConfig:
    """Apply the named ablations (keys of ``ABLATIONS``) to ``cfg`` IN PLACE — a model built
    from ``cfg`` shares its component objects, so it sees them — and validate. → ``cfg``."""
    for n in names:
        if n not in ABLATIONS:
            raise ConfigError(f"ablate: unknown ablation {n!r}; choose from {sorted(ABLATIONS)}")
    for n in names:
        comp, fld, value = ABLATIONS[n]
        setattr(getattr(cfg, comp), fld, value)
    return cfg.validate()


PRESETS = {
    "vldrive-tiny": _tiny,
    "vldrive-small": _small,
    "vldrive-mini": _mini,
    "vldrive-llama-star": _llama_star,
    "vldrive-tinyllama": _tinyllama,
}

# Sensor layout shared by the encoder, the server's codec and the simulator.
CAMERA_VIEWS = ("front", "left", "right", "rear")     # what a client sends
ENCODER_VIEWS = ("front", "left", "right", "center", "rear")  # what the encoder sees


def sensor_spec(cfg: VLDriveConfig) -> dict:
    """What a client must send for this model (the server publishes it at GET /v1/model)."""
    e, sn = cfg.encoder, cfg.sensors
    side = {"width": sn.side_width, "height": sn.side_height, "channels": 3,
            "resize_short_side": sn.side_resize, "crop": e.side_size}
    return {
        "cameras": {
            "front": {"width": sn.front_width, "height": sn.front_height, "channels": 3,
                      "resize_short_side": sn.front_resize, "crop": e.front_size},
            "left": dict(side), "right": dict(side), "rear": dict(side),
        },
        "center_crop": {"from": "front", "size": e.side_size, "resize": False},
        "image_formats": ["jpeg", "png", "raw_uint8_hwc"],
        "normalisation": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
        "lidar": {"format": "float32 little-endian, N x 4 (x, y, z, intensity)",
                  "frame": "LMDrive model LiDAR frame (after the agent's -90 degree rotation)",
                  "max_points": e.max_points, "ego_box_m": sn.ego_box, "max_abs_value": 1000.0,
                  "x_range": list(e.lidar_x_range), "y_range": list(e.lidar_y_range)},
        "speed": "m/s, finite, 0 <= speed <= 100",
        "tokens_per_frame": e.n_tokens,
        "token_dim": e.d_model,
    }


# Presets are validated at import so a bad edit fails loudly and early.
for _fn in PRESETS.values():
    _fn().validate()


# --- the shipped default model ---------------------------------------------------------------
# `make model` (vldrive collect + vldrive train) writes it here; `vldrive serve` and
# `vldrive eval` load it when no checkpoint is named. VLDRIVE_DEFAULT_CHECKPOINT overrides.
DEFAULT_CHECKPOINT_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                      "checkpoints", "vldrive-mini")


def default_checkpoint() -> str | None:
    """The default checkpoint directory if it exists (it holds config.json), else None."""
    d = os.environ.get("VLDRIVE_DEFAULT_CHECKPOINT") or DEFAULT_CHECKPOINT_DIR
    return d if os.path.isfile(os.path.join(d, "config.json")) else None
