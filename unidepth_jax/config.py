"""ModelConfig: the network's architecture as frozen dataclasses (ours or official JSON).

Its namesakes hold other things: `data/config.py` the data pipeline's knobs (`config.data`),
`train/recipe.py` the official training recipe every experiment starts from, and `configs/*.py`
the experiment files themselves (whose `model` field becomes a ModelConfig here).

The Flax modules take these (hashable) dataclasses as attributes. Experiment files in
`configs/` are ml_collections `get_config()` files whose `model` field converts here with
`ModelConfig.from_dict`; an official `config.json` (next to a released checkpoint, or in a
fixture folder) converts with `ModelConfig.from_official`.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import ml_collections

# DINOv2 variants the official code ships factories for (docs/official_behaviour.md §1.1).
_DINOV2 = {
    "dinov2_vits14": dict(embed_dim=384, depth=12, num_heads=6, output_idx=(3, 6, 9, 12)),
    "dinov2_vitb14": dict(embed_dim=768, depth=12, num_heads=12, output_idx=(3, 6, 9, 12)),
    "dinov2_vitl14": dict(embed_dim=1024, depth=24, num_heads=16, output_idx=(5, 12, 18, 24)),
}
_CONVNEXT = {
    "convnext_large": dict(stage_depths=(3, 3, 27, 3), dims=(192, 384, 768, 1536)),
}


class ConfigError(ValueError):
    """A config file cannot be found, loaded or parsed."""


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Backbone: a DINOv2 ViT (`kind="vit"`) or a timm-style ConvNeXt (`kind="convnext"`)."""

    kind: str = "vit"
    # ViT fields.
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    img_size: int = 518
    interpolate_offset: float = 0.1
    # ConvNeXt fields.
    stage_depths: tuple[int, ...] = ()
    dims: tuple[int, ...] = ()
    # Both: cumulative block counts that close each of the 4 decoder levels.
    output_idx: tuple[int, ...] = (5, 12, 18, 24)
    # Official training runs the patch embedding under no_grad (docs/official_behaviour.md §1.3).
    freeze_patch_embed: bool = True

    @property
    def num_blocks(self) -> int:
        """Number of block outputs the encoder returns."""
        return self.depth if self.kind == "vit" else sum(self.stage_depths)

    @property
    def is_dino(self) -> bool:
        """Whether class tokens are added to the patch tokens (official: DINO encoders only)."""
        return self.kind == "vit"


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """The V1 decoder (camera head + depth head)."""

    hidden_dim: int = 512
    depths: tuple[int, int, int] = (3, 2, 1)
    num_heads: int = 8
    expansion: int = 4
    # LayerNorm epsilon inside the upsamplers' ConvNeXt blocks: 1e-5 at the official tip,
    # 1e-6 in the very first release (docs/official_behaviour.md §10).
    upsampler_ln_eps: float = 1e-5
    # Scale of the sine position + level embeddings that the camera head adds to the level
    # features. 1 is the official model. A network trained from scratch has features that
    # vary little across images next to these unit-scale embeddings, and its camera head
    # then learns one camera for every image (docs/camera_learning.md);
    # 0 feeds the head the features alone. The depth head's embeddings are unaffected.
    camera_pos_scale: float = 1.0
    # "attention" is the official camera head (class-token prompts pool the level tokens).
    # "grid" (a from-scratch option, no official weights) reads the level tokens resized to
    # `camera_grid` position by position with an MLP, so where a cue sits in the image is
    # kept; docs/camera_learning.md section 13 measures why.
    camera_head: str = "attention"
    camera_grid: tuple[int, int] = (4, 4)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that defines the network and its inference behaviour."""

    encoder: EncoderConfig = EncoderConfig()
    decoder: DecoderConfig = DecoderConfig()
    # Network input (H, W) that `infer` resizes and pads to; multiples of the patch size.
    image_shape: tuple[int, int] = (462, 616)
    # Matmul/conv operand precision: "float32" (parity) or "bfloat16" (bf16 operands, float32
    # accumulation and activations: ~5x faster matmuls on AMX CPUs, the norm on GPU/TPU).
    matmul_dtype: str = "float32"
    # Which kernels compute each op: "auto" picks by the JAX backend at trace time ("cpu",
    # "gpu" or "tpu"); naming a family forces it (all compute the same function; the table is
    # unidepth_jax/models/layers.py KERNEL_FAMILIES).
    kernels: str = "auto"
    # Rematerialisation in the backward pass (training memory): "none", "attention",
    # "blocks_save_dots" or "blocks" (see layers.REMAT_CHOICES). Inference is unaffected.
    remat: str = "none"
    # Run the ViT encoder's identical blocks as one lax.scan: XLA compiles one block body
    # instead of `depth` copies (ViT-L's cold compile), same parameters (blocks_i), same
    # function. A ConvNeXt encoder ignores it.
    scan_blocks: bool = False
    # Official detaches on the camera path: class tokens into the camera head and rays into
    # the depth head (docs/official_behaviour.md §1.3). False = the "no stop-gradient" ablation.
    camera_stop_gradient: bool = True
    # Official bugs, reproducible for parity checks; both off means "fixed" (README).
    # The decoder sorts each level's (h, w): wrong for portrait network shapes.
    quirk_sorted_token_grid: bool = False
    # With a given K, the official `infer` back-projects with the network-frame K'.
    quirk_points_network_k: bool = False

    @staticmethod
    def from_dict(fields: Mapping[str, Any]) -> ModelConfig:
        """Build from a (possibly ml_collections) nested mapping with our field names."""
        fields = _to_plain(fields)
        if not isinstance(fields, Mapping) or not all(
            isinstance(fields.get(k, {}), Mapping) for k in ("encoder", "decoder")
        ):
            raise ValueError(
                f"a model config is a mapping with mappings encoder, decoder; got {fields!r}"
            )
        enc = dict(fields.get("encoder", {}))
        dec = dict(fields.get("decoder", {}))
        for k in ("output_idx", "stage_depths", "dims"):
            if k in enc:
                enc[k] = _int_tuple(enc[k], f"encoder.{k}")
        for k in ("depths", "camera_grid"):
            if k in dec:
                dec[k] = _int_tuple(dec[k], f"decoder.{k}")
        rest = {k: v for k, v in fields.items() if k not in ("encoder", "decoder")}
        if "image_shape" in rest:
            rest["image_shape"] = _int_tuple(rest["image_shape"], "image_shape")
        cfg = ModelConfig(
            encoder=_make(EncoderConfig, enc),
            decoder=_make(DecoderConfig, dec),
            **_known(ModelConfig, rest),
        )
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable) with our field names."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_official(cfg: Mapping[str, Any] | str | Path) -> ModelConfig:
        """Build from an official UniDepth V1 config (dict or path to `config.json`)."""
        if not isinstance(cfg, Mapping):
            cfg = json.loads(Path(cfg).read_text())
        cfg = dict(cfg)
        # huggingface_hub may store the constructor arguments under "config".
        if "model" not in cfg and isinstance(cfg.get("config"), Mapping):
            cfg = dict(cfg["config"])
        if "model" not in cfg:
            raise ValueError(
                "official config has no 'model' section; expected the layout of "
                "configs/config_v1_*.json (keys 'generic', 'data', 'model')"
            )
        m = cfg["model"]
        parts = ("pixel_encoder", "pixel_decoder")
        if not isinstance(m, Mapping) or not all(isinstance(m.get(k, {}), Mapping) for k in parts):
            raise ValueError(
                "official config: model, model.pixel_encoder and model.pixel_decoder must be "
                "JSON objects"
            )
        if m.get("name", "UniDepthV1") != "UniDepthV1":
            raise ValueError(f"only UniDepthV1 configs are supported, got model.name={m['name']!r}")
        pe = m["pixel_encoder"]
        name = pe["name"]
        if not isinstance(name, str):
            raise ValueError(f"official pixel_encoder.name must be a string, got {name!r}")
        if name in _DINOV2:
            enc = EncoderConfig(kind="vit", **_DINOV2[name])
        elif name == "dinov2_custom" or name.startswith("dinov2"):
            _check_official_vit(pe)
            enc = EncoderConfig(
                kind="vit",
                embed_dim=int(pe["embed_dim"]),
                depth=int(pe["depth"]),
                num_heads=int(pe["num_heads"]),
                mlp_ratio=float(pe.get("mlp_ratio", 4.0)),
                patch_size=int(pe.get("patch_size", 14)),
                img_size=int(pe.get("img_size", 518)),
                interpolate_offset=float(pe.get("interpolate_offset", 0.1)),
                output_idx=tuple(int(v) for v in pe["output_idx"]),
            )
        elif name in _CONVNEXT:
            spec = _CONVNEXT[name]
            enc = EncoderConfig(kind="convnext", output_idx=_cumsum(spec["stage_depths"]), **spec)
        elif name == "convnext_custom" or name.startswith("convnext"):
            depths = tuple(int(v) for v in pe["stage_depths"])
            enc = EncoderConfig(
                kind="convnext",
                stage_depths=depths,
                dims=tuple(int(v) for v in pe["dims"]),
                output_idx=tuple(int(v) for v in pe.get("output_idx", _cumsum(depths))),
            )
        else:
            raise ValueError(f"unknown official pixel_encoder.name {name!r}")
        pd = m["pixel_decoder"]
        dec = DecoderConfig(
            hidden_dim=int(pd["hidden_dim"]),
            depths=tuple(int(v) for v in pd["depths"]),
            num_heads=int(m["num_heads"]),
            expansion=int(m["expansion"]),
        )
        shape = tuple(int(v) for v in cfg.get("data", {}).get("image_shape", (462, 616)))
        out = ModelConfig(encoder=enc, decoder=dec, image_shape=shape)
        out.validate()
        return out

    def to_official(self) -> dict[str, Any]:
        """An official-layout config dict (for exporting a checkpoint to the PyTorch code)."""
        e = self.encoder
        if e.kind == "vit":
            pe = dict(
                name="dinov2_custom",
                pretrained=None,
                embed_dim=e.embed_dim,
                depth=e.depth,
                num_heads=e.num_heads,
                mlp_ratio=e.mlp_ratio,
                patch_size=e.patch_size,
                img_size=e.img_size,
                interpolate_offset=e.interpolate_offset,
                interpolate_antialias=False,
                output_idx=list(e.output_idx),
                num_register_tokens=0,
                use_norm=False,
            )
            for name, spec in _DINOV2.items():
                if all(
                    getattr(e, k) == (tuple(v) if isinstance(v, tuple) else v)
                    for k, v in spec.items()
                ):
                    pe = dict(name=name, pretrained=None)
        else:
            pe = dict(
                name="convnext_custom",
                pretrained=None,
                stage_depths=list(e.stage_depths),
                dims=list(e.dims),
                output_idx=list(e.output_idx),
                drop_path=0.0,
            )
            if e.stage_depths == (3, 3, 27, 3) and e.dims == (192, 384, 768, 1536):
                pe = dict(name="convnext_large", pretrained=None)
        d = self.decoder
        return {
            "generic": {"seed": 13},
            "training": {},
            "data": {"image_shape": list(self.image_shape)},
            "model": {
                "name": "UniDepthV1",
                "num_heads": d.num_heads,
                "expansion": d.expansion,
                "pixel_decoder": {
                    "hidden_dim": d.hidden_dim,
                    "depths": list(d.depths),
                    "dropout": 0.0,
                },
                "pixel_encoder": pe,
            },
        }

    @property
    def feature_stride(self) -> int:
        """Image pixels per depth-feature cell (ViT: the patch size; ConvNeXt: 16)."""
        return self.encoder.patch_size if self.encoder.kind == "vit" else 16

    def validate(self) -> None:
        """Raise ValueError on inconsistent settings (before anything is traced)."""
        e, d = self.encoder, self.decoder
        _check_field_types(self)
        if e.kind not in ("vit", "convnext"):
            raise ValueError(f"encoder.kind must be 'vit' or 'convnext', got {e.kind!r}")
        if len(e.output_idx) != 4:
            raise ValueError(f"encoder.output_idx needs 4 entries, got {e.output_idx}")
        # Each decoder level averages the blocks between consecutive indices: a repeated
        # index would give it no block at all (an IndexError deep inside the trace).
        steps = zip((0, *e.output_idx[:-1]), e.output_idx)
        if any(b <= a for a, b in steps) or e.output_idx[-1] != e.num_blocks:
            raise ValueError(
                f"encoder.output_idx {e.output_idx} must strictly increase and end at "
                f"the number of encoder blocks ({e.num_blocks})"
            )
        if e.kind == "vit" and e.embed_dim % e.num_heads:
            raise ValueError("encoder.embed_dim must be divisible by encoder.num_heads")
        if e.kind == "convnext" and len(e.stage_depths) != len(e.dims):
            raise ValueError("encoder.stage_depths and encoder.dims need the same length")
        if len(d.depths) != 3:
            raise ValueError(f"decoder.depths needs 3 entries, got {d.depths}")
        if d.hidden_dim % 8 or d.num_heads % 4 or d.hidden_dim % d.num_heads:
            raise ValueError(
                "decoder.hidden_dim must be a multiple of 8 and of num_heads, and num_heads a "
                f"multiple of 4 (got hidden_dim={d.hidden_dim}, num_heads={d.num_heads})"
            )
        if self.matmul_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"matmul_dtype must be 'float32' or 'bfloat16', got {self.matmul_dtype!r}"
            )
        if self.kernels not in ("auto", "cpu", "gpu", "tpu"):
            raise ValueError(f"kernels must be 'auto', 'cpu', 'gpu' or 'tpu', got {self.kernels!r}")
        remats = ("none", "attention", "blocks_save_dots", "blocks")
        if self.remat not in remats:
            raise ValueError(f"remat must be one of {remats}, got {self.remat!r}")
        if d.camera_head not in ("attention", "grid"):
            raise ValueError(
                f"decoder.camera_head must be 'attention' (official) or 'grid', got "
                f"{d.camera_head!r}"
            )
        if len(d.camera_grid) != 2:
            raise ValueError(f"decoder.camera_grid must be (h, w), got {d.camera_grid!r}")
        h, w = self.image_shape
        if e.kind == "vit" and (h % e.patch_size or w % e.patch_size):
            raise ValueError(
                f"image_shape {self.image_shape} must be multiples of encoder.patch_size="
                f"{e.patch_size}"
            )
        # ConvNeXt uses VALID (floor) convolutions; the official 462x616 is not a multiple of 32.
        if min(h, w) < 32:
            raise ValueError(f"image_shape {self.image_shape} is too small (min side 32)")


# Sizes that must be integers >= the given minimum; tuples are checked per entry.
_INT_FIELDS = {
    "encoder": dict(
        embed_dim=1, depth=1, num_heads=1, patch_size=1, img_size=1, stage_depths=1, dims=1,
        output_idx=1,
    ),
    "decoder": dict(hidden_dim=8, depths=0, num_heads=1, expansion=1, camera_grid=1),
    "": dict(image_shape=1),
}  # fmt: skip


def _check_field_types(cfg: ModelConfig) -> None:
    """Types and signs first: later checks do arithmetic that garbage would crash."""
    for part, fields in _INT_FIELDS.items():
        obj = getattr(cfg, part) if part else cfg
        for name, low in fields.items():
            v = getattr(obj, name)
            want_tuple = isinstance(getattr(type(obj)(), name), tuple)
            items = v if isinstance(v, tuple) else (v,)
            ok = all(
                isinstance(x, numbers.Integral) and not isinstance(x, bool) and x >= low
                for x in items
            )
            if want_tuple != isinstance(v, tuple) or not ok:
                kind = "a tuple of integers" if want_tuple else "an integer"
                where = f"{part}.{name}" if part else name
                raise ValueError(f"{where} must be {kind} >= {low}, got {v!r}")
    e = cfg.encoder
    for where, v in (
        ("encoder.mlp_ratio", e.mlp_ratio),
        ("encoder.interpolate_offset", e.interpolate_offset),
        ("decoder.camera_pos_scale", cfg.decoder.camera_pos_scale),
    ):
        if isinstance(v, bool) or not isinstance(v, int | float) or not (0 <= v < float("inf")):
            raise ValueError(f"{where} must be a finite number >= 0, got {v!r}")
    if e.kind == "vit" and (e.mlp_ratio <= 0 or e.img_size < e.patch_size):
        raise ValueError(
            f"encoder.mlp_ratio must be > 0 and img_size >= patch_size, got mlp_ratio="
            f"{e.mlp_ratio!r}, img_size={e.img_size}, patch_size={e.patch_size}"
        )
    if len(cfg.image_shape) != 2:
        raise ValueError(f"image_shape must be (H, W), got {cfg.image_shape!r}")
    for name in ("camera_stop_gradient", "quirk_sorted_token_grid", "quirk_points_network_k"):
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"{name} must be True or False, got {getattr(cfg, name)!r}")
    if not isinstance(e.freeze_patch_embed, bool):
        raise ValueError(
            f"encoder.freeze_patch_embed must be True or False, got {e.freeze_patch_embed!r}"
        )


def _cumsum(xs: tuple[int, ...]) -> tuple[int, ...]:
    out, acc = [], 0
    for x in xs:
        acc += x
        out.append(acc)
    return tuple(out)


def _check_official_vit(pe: Mapping[str, Any]) -> None:
    # These official options change the architecture; we implement the V1 values only.
    fixed = dict(
        num_register_tokens=0,
        use_norm=False,
        ffn_layer="mlp",
        block_chunks=0,
        interpolate_antialias=False,
    )
    for k, v in fixed.items():
        if k in pe and pe[k] != v:
            raise ValueError(f"official pixel_encoder.{k}={pe[k]!r} is not supported (need {v!r})")


def _to_plain(d: Any) -> Any:
    if hasattr(d, "to_dict"):
        d = d.to_dict()
    if isinstance(d, Mapping):
        return {k: _to_plain(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_to_plain(v) for v in d]
    return d


def _int_tuple(v: Any, where: str) -> tuple[int, ...]:
    """A list of integers (integral floats of JSON too) as a tuple, else a named ValueError."""
    try:
        items = tuple(v)
    except TypeError:
        items = None
    ok = items is not None and not isinstance(v, str | Mapping)
    ok = ok and all(
        not isinstance(x, bool)
        and (isinstance(x, numbers.Integral) or (isinstance(x, float) and x.is_integer()))
        for x in items
    )
    if not ok:
        raise ValueError(f"{where} must be a list of integers, got {v!r}")
    return tuple(int(x) for x in items)


def _known(cls: type, d: Mapping[str, Any]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names - {"encoder", "decoder"}
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} fields: {sorted(unknown)}; known: {sorted(names)}"
        )
    return dict(d)


def _make(cls: type, d: Mapping[str, Any]) -> Any:
    return cls(**_known(cls, d))


def load_experiment(path: str | Path) -> ml_collections.ConfigDict:
    """`get_config()` of an experiment file (`configs/vit_l.py`) or a `configs/` name (`vit_l`)."""
    # The one place a config .py is imported (convert, finetune, tests, benchmarks); train.py
    # and evaluate.py go through absl's config_flags, which also parses `file.py:args`.
    import importlib.util

    p = Path(path)
    if not p.suffix:  # a bare name: the repository's configs/ folder
        p = Path(__file__).resolve().parents[1] / "configs" / f"{p.name}.py"
    if not p.is_file():
        raise ConfigError(f"config {path} does not exist (expected a .py file with get_config())")
    spec = importlib.util.spec_from_file_location(f"_unidepth_experiment_{p.stem}", p)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # a syntax error or a failing import in the user's file
        raise ConfigError(f"cannot load config {p}: {type(e).__name__}: {e}") from e
    if not callable(getattr(module, "get_config", None)):
        raise ConfigError(f"config {p} defines no get_config()")
    try:
        return module.get_config()
    except Exception as e:
        raise ConfigError(
            f"cannot load config {p}: get_config() raised {type(e).__name__}: {e}"
        ) from e


def load_config(spec: Any) -> ModelConfig:
    """ModelConfig from one of our `configs/*.py`, an official or our JSON, a folder, or a dict."""
    if isinstance(spec, ModelConfig):
        return spec
    if isinstance(spec, Mapping):
        return _config_from_mapping(dict(spec), "<dict>")
    path = Path(spec)
    if path.is_dir():
        for name in ("unidepth.json", "config.json"):
            if (path / name).is_file():
                return load_config(path / name)
        raise ConfigError(f"{path} has no unidepth.json or config.json")
    if not path.is_file():
        raise ConfigError(f"config {path} does not exist")
    if path.suffix == ".py":
        experiment = load_experiment(path)
        try:
            return ModelConfig.from_dict(experiment.model)
        except (AttributeError, KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"config {path}: bad model section: {e}") from None
    try:
        d = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"cannot parse config {path}: {e}") from None
    if not isinstance(d, dict):
        raise ConfigError(f"cannot parse config {path}: expected a JSON object")
    return _config_from_mapping(d, str(path))


def _config_from_mapping(d: dict, where: str) -> ModelConfig:
    try:
        if d.get("format") == "unidepth-jax":
            return ModelConfig.from_dict(d["model"])
        if "model" in d or "config" in d:
            return ModelConfig.from_official(d)
        if "encoder" in d or "decoder" in d:
            return ModelConfig.from_dict(d)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ConfigError(f"config {where}: {type(e).__name__}: {e}") from None
    raise ConfigError(
        f"config {where} is neither an official UniDepth config (a 'model' section), a "
        "unidepth.json, nor a ModelConfig dict ('encoder'/'decoder')"
    )


# --------------------------------------------------------------------------------------------
# Experiment configs (train.py)


def validate_experiment(config: Any) -> ModelConfig:
    """Check an experiment config before training builds anything; returns its ModelConfig.

    Raises ValueError naming the first field that cannot work (a negative size, a zero
    period, a probability outside [0, 1], an unknown dataset kind...).
    """
    from unidepth_jax.data.config import check_number, validate_data_config

    for key, low in dict(
        total_steps=1, grad_accum_steps=1, log_every=1, eval_every=0, eval_images=1,
        eval_batch_size=1, checkpoint_every=1, keep_checkpoints=1, max_nonfinite_streak=1,
    ).items():  # fmt: skip
        if key in config:
            check_number(config, key, "config", low, integer=True)
    o = config["optimizer"]
    for key in ("lr", "lr_encoder", "lr_final", "weight_decay", "eps", "clip_norm"):
        if key in o:
            check_number(o, key, "config.optimizer", 0.0, integer=False)
    for key in ("b1", "b2", "warmup_fraction"):
        if key in o:
            check_number(o, key, "config.optimizer", 0.0, integer=False, high=1.0)
    for key, v in dict(config["loss"]).items():
        # Switches (loss.official) are bools, which are ints to isinstance: not weights.
        if isinstance(v, int | float) and not isinstance(v, bool):
            check_number(config["loss"], key, "config.loss", 0.0, integer=False)
    e = config["ema"]
    check_number(e, "every", "config.ema", 1, integer=True)
    for key in ("warmup_updates", "tau_updates"):
        check_number(e, key, "config.ema", 0, integer=True)
    check_number(e, "decay", "config.ema", 0.0, integer=False, high=1.0)
    if "memory_budget_gb" in config:  # 0 = the device's own memory
        check_number(config, "memory_budget_gb", "config", 0.0, integer=False)
    validate_data_config(config["data"])
    try:
        return ModelConfig.from_dict(config["model"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"config.model: {err}") from None
