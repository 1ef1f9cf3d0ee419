"""Official PyTorch state dicts <-> Flax params: key mapping, layouts, dtypes, strict checks.

Official behaviour: docs/official_behaviour.md §8.

The Flax tree mirrors the official module tree, so the key mapping is mechanical:
`a.b.3.c.weight` <-> ('a', 'b_3', 'c', 'kernel' | 'scale'). Layouts: Linear weights are
transposed, conv weights go OIHW -> HWIO, LayerNorm weights become `scale`, everything else is
copied. Every official key must be consumed or be on `UNUSED_OFFICIAL_KEYS`; every Flax param
must be filled; every shape is checked. Tensors are read and converted one at a time. Files
are read by `unidepth_jax.formats`, whole checkpoints by `unidepth_jax.checkpoints`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
from flax import traverse_util

from unidepth_jax.config import ModelConfig
from unidepth_jax.formats import unwrap_state_dict

# Official tensors V1 never reads (docs/official_behaviour.md §8.3): kept aside as "extras" so an
# export back to torch is complete, never turned into params.
UNUSED_OFFICIAL_KEYS = (
    "pixel_encoder.mask_token",
    "pixel_encoder.register_tokens",
    "pixel_encoder.norm.weight",
    "pixel_encoder.norm.bias",
)
# Official module names that themselves end in `_<digits>` (not list indices).
_PROTECTED = {"layers_16", "layers_8", "layers_4", "aggregate_16"}
_DTYPES = {
    "float32": np.dtype(np.float32),
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    "float16": np.dtype(np.float16),
}


class CheckpointMismatchError(ValueError):
    """A state dict does not match the model config; lists the offending keys."""


# --------------------------------------------------------------------------------------------
# Key mapping and layouts


def _official_component(m: str) -> str:
    # Peel trailing `_<digits>` list indices: 'input_adapters_0_1' -> 'input_adapters.0.1'.
    idx = []
    while m not in _PROTECTED:
        base, sep, last = m.rpartition("_")
        if not sep or not base or not last.isdigit():
            break
        idx.insert(0, last)
        m = base
    return ".".join([m, *idx])


def flax_path_to_official(path: Iterable[str]) -> str:
    """Flax param path -> official key: (blocks_3, mlp, fc1, kernel) -> blocks.3.mlp.fc1.weight."""
    *mods, leaf = tuple(path)
    parts = [_official_component(m) for m in mods]
    parts.append("weight" if leaf in ("kernel", "scale") else leaf)
    return ".".join(parts)


def official_to_flax_leaf(value: np.ndarray, leaf: str) -> np.ndarray:
    """Official tensor -> Flax layout for a Flax leaf named `leaf` (a view, not a copy)."""
    if leaf == "kernel":
        if value.ndim == 2:
            return value.T
        if value.ndim == 4:
            return value.transpose(2, 3, 1, 0)
        raise ValueError(f"unexpected kernel rank {value.ndim}")
    return value


def flax_to_official_leaf(value: np.ndarray, leaf: str) -> np.ndarray:
    """Flax leaf -> official PyTorch layout (inverse of `official_to_flax_leaf`)."""
    if leaf == "kernel":
        if value.ndim == 2:
            return value.T
        if value.ndim == 4:
            return value.transpose(3, 2, 0, 1)
        raise ValueError(f"unexpected kernel rank {value.ndim}")
    return value


def official_shape(shape: tuple[int, ...], leaf: str) -> tuple[int, ...]:
    """Official tensor shape of a Flax leaf of shape `shape` named `leaf`."""
    shape = tuple(shape)
    if leaf == "kernel" and len(shape) == 2:
        return shape[::-1]
    if leaf == "kernel" and len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    return shape


def _shapes_file(cfg: ModelConfig) -> Path | None:
    """Where the param shapes of `cfg` are kept beside the compilation cache (None: off)."""
    root = jax.config.jax_compilation_cache_dir
    if not root or "://" in str(root):
        return None
    # Keyed by the config and the model code, so an edited module never reads stale shapes.
    h = hashlib.sha256(repr(cfg).encode())
    for f in sorted((Path(__file__).parent / "models").glob("*.py")):
        h.update(f.read_bytes())
    return Path(root) / "param_shapes" / f"{h.hexdigest()[:40]}.json"


@functools.lru_cache(maxsize=8)
def _param_shapes(cfg: ModelConfig) -> tuple[tuple[tuple[str, ...], tuple[int, ...]], ...]:
    # Tracing the model's init takes ~1 s on CPU, most of loading a checkpoint in a fresh
    # process (`unidepth-jax predict`); the shapes are kept on disk with the compile cache.
    from unidepth_jax.models.unidepth import init_params

    path = _shapes_file(cfg)
    if path is not None and path.is_file():
        try:
            return tuple((tuple(k), tuple(v)) for k, v in json.loads(path.read_text()))
        except (OSError, ValueError, TypeError):
            pass  # unreadable: trace again and rewrite it
    tree = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    shapes = tuple((k, tuple(v.shape)) for k, v in traverse_util.flatten_dict(tree).items())
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps([[list(k), list(v)] for k, v in shapes]))
            os.replace(tmp, path)  # atomic: a concurrent reader sees all of it or nothing
        except OSError:
            pass
    return shapes


def param_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Flat {path: shape} of the Flax params for `cfg`, without allocating them."""
    return dict(_param_shapes(cfg))


def unused_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Shapes of the official never-read tensors for `cfg` (docs/official_behaviour.md §8.3)."""
    e = cfg.encoder
    if e.kind == "vit":
        d = e.embed_dim
        return {
            "pixel_encoder.mask_token": (1, d),
            "pixel_encoder.register_tokens": (1, 1, d),
            "pixel_encoder.norm.weight": (d,),
            "pixel_encoder.norm.bias": (d,),
        }
    return {"pixel_encoder.mask_token": (1, e.dims[0], 1, 1)}


# --------------------------------------------------------------------------------------------
# dtypes


def resolve_dtype(dtype: Any) -> np.dtype | None:
    """'float32' | 'bfloat16' | 'float16' | a numpy dtype -> np.dtype; None or 'keep' -> None."""
    if dtype is None or (isinstance(dtype, str) and dtype == "keep"):
        return None
    if isinstance(dtype, str):
        if dtype not in _DTYPES:
            raise ValueError(f"unknown dtype {dtype!r}: use one of {[*_DTYPES, 'keep']}")
        return _DTYPES[dtype]
    return np.dtype(dtype)


def cast_dtype(src: np.dtype, target: np.dtype | None) -> np.dtype:
    """The dtype a tensor of dtype `src` gets: floating tensors take `target` (None keeps)."""
    src = np.dtype(src)
    floating = np.issubdtype(src, np.floating) or src == ml_dtypes.bfloat16
    return src if target is None or not floating else np.dtype(target)


def cast(value: np.ndarray, target: Any) -> np.ndarray:
    """Cast a floating array to `target` (a dtype, a name or None = keep); no copy if equal."""
    value = np.asarray(value)
    return value.astype(cast_dtype(value.dtype, resolve_dtype(target)), copy=False)


def is_float_dtype(dtype: Any) -> bool:
    """Whether params of this dtype are weights (float16/32/64, bfloat16, float8)."""
    dtype = np.dtype(dtype)
    return np.issubdtype(dtype, np.floating) or dtype in (
        np.dtype(ml_dtypes.bfloat16),
        np.dtype(ml_dtypes.float8_e4m3fn),
        np.dtype(ml_dtypes.float8_e5m2),
    )


def _src_dtype(value: Any) -> np.dtype:
    return np.dtype(value.dtype) if hasattr(value, "dtype") else np.dtype(np.float32)


# --------------------------------------------------------------------------------------------
# State-dict normalisation

_CHUNKED = re.compile(r"^((?:pixel_encoder\.)?blocks)\.(\d+)\.(\d+)\.(.*)$")


def normalize_state_dict(sd: Mapping[str, Any]) -> Mapping[str, Any]:
    """`unwrap_state_dict`, then DINOv2 `block_chunks` keys `blocks.<c>.<i>.*` -> `blocks.<i>.*`."""
    sd = unwrap_state_dict(sd)
    if not any(_CHUNKED.match(k) for k in sd):
        return sd
    out: dict[str, Any] = {}
    for k, v in sd.items():
        m = _CHUNKED.match(k)
        # The chunk index is redundant: chunked models keep the global block index.
        nk = f"{m[1]}.{m[3]}.{m[4]}" if m else k
        if nk in out:
            raise CheckpointMismatchError(f"block-chunked keys collide after unchunking: {nk}")
        out[nk] = v
    return out


def is_backbone_only(sd: Mapping[str, Any]) -> bool:
    """Whether `sd` is a DINOv2 backbone checkpoint (no decoder keys, DINOv2 ViT names)."""
    sd = normalize_state_dict(sd)
    if any(k.startswith("pixel_decoder.") for k in sd):
        return False
    return any(
        k in sd for k in ("patch_embed.proj.weight", "pixel_encoder.patch_embed.proj.weight")
    )


# --------------------------------------------------------------------------------------------
# Official -> Flax


def mismatch_message(
    missing: list[str], wrong: list[str], unknown: list[str], cfg: ModelConfig, sep: str = "."
) -> str:
    """The grouped, named report of a checkpoint / config mismatch."""
    e = cfg.encoder
    arch = (
        f"ViT embed_dim={e.embed_dim} depth={e.depth}"
        if e.kind == "vit"
        else f"ConvNeXt depths={e.stage_depths} dims={e.dims}"
    )
    parts = [
        f"checkpoint does not match the model config ({arch}, decoder hidden_dim="
        f"{cfg.decoder.hidden_dim}, depths={cfg.decoder.depths}):"
    ]
    if missing:
        parts.append(
            f"- {len(missing)} key(s) the model needs are missing:\n{_group(missing, sep)}"
        )
    if wrong:
        parts.append(
            f"- {len(wrong)} key(s) have the wrong shape (or dtype):\n{_group(wrong, sep)}"
        )
    if unknown:
        parts.append(f"- {len(unknown)} unknown key(s) in the checkpoint:\n{_group(unknown, sep)}")
    parts.append(
        "Fix: pass the config that matches this checkpoint (e.g. the official "
        "config.json beside it), or check the checkpoint is a UniDepth V1 state dict."
    )
    return "\n".join(parts)


def _group(keys: list[str], sep: str = ".") -> str:
    # Group by module, folding the first list index: "[pixel_encoder.blocks.*] (* = 12-23)".
    groups: dict[str, tuple[list[str], set[int]]] = {}
    for k in keys:
        parts, idx = k.split(" ")[0].rstrip(":").split(sep)[:3], None
        for j, comp in enumerate(parts):
            if idx is not None:
                break
            if sep == "." and comp.isdigit():
                parts[j], idx = "*", int(comp)
            elif sep != "." and "." in (oc := _official_component(comp)):
                base, first = oc.split(".")[:2]  # Flax names: blocks_3 -> blocks_*
                parts[j], idx = f"{base}_*", int(first)
        ks, ids = groups.setdefault(sep.join(parts), ([], set()))
        ks.append(k)
        if idx is not None:
            ids.add(idx)
    lines = []
    for prefix, (ks, ids) in sorted(groups.items()):
        where = f" (* = {_ranges(sorted(ids))})" if ids else ""
        lines.append(f"  [{prefix}]{where} {len(ks)} key(s):")
        lines.extend(f"    {k}" for k in ks[:8])
        if len(ks) > 8:
            lines.append(f"    ... and {len(ks) - 8} more")
    return "\n".join(lines)


def _ranges(xs: list[int]) -> str:
    runs: list[list[int]] = []
    for x in xs:
        if runs and x == runs[-1][1] + 1:
            runs[-1][1] = x
        else:
            runs.append([x, x])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def _plan(
    sd: Mapping[str, Any],
    shapes: Mapping[tuple[str, ...], tuple[int, ...]],
    extra_shapes: Mapping[str, tuple[int, ...]],
    cfg: ModelConfig,
) -> tuple[list[tuple[str, tuple[str, ...]]], list[str]]:
    """Check keys and shapes (no tensor is read); return [(key, path)] and the extras present."""
    missing, wrong, unknown = [], [], []
    wanted = {flax_path_to_official(p): p for p in shapes}
    for key, path in wanted.items():
        exp = official_shape(shapes[path], path[-1])
        if key not in sd:
            missing.append(f"{key} (expected {exp})")
        elif tuple(sd[key].shape) != exp:
            wrong.append(f"{key}: checkpoint {tuple(sd[key].shape)} vs model {exp}")
        elif not is_float_dtype(_src_dtype(sd[key])):  # an int weight would not be cast
            wrong.append(f"{key}: checkpoint dtype {_src_dtype(sd[key])} vs model floating")
    extras = []
    for key in sd:
        if key in wanted:
            continue
        if key in extra_shapes:
            if tuple(sd[key].shape) != extra_shapes[key]:
                wrong.append(
                    f"{key}: checkpoint {tuple(sd[key].shape)} vs model {extra_shapes[key]}"
                )
            extras.append(key)
        else:
            unknown.append(f"{key} {tuple(sd[key].shape)}")
    if missing or wrong or unknown:
        raise CheckpointMismatchError(mismatch_message(missing, wrong, unknown, cfg))
    return list(wanted.items()), extras


def contiguous(x: np.ndarray, block: int = 128) -> np.ndarray:
    """`np.ascontiguousarray(x)`, with transposed 2-D views copied a band of rows at a time.

    numpy copies a transposed matrix element by element across the source's rows; copying
    `block` source rows at a time keeps both sides in cache: a 1024x4096 float32 kernel
    54 -> 22 ms on a 2-core CPU (ViT-L's conversion copies 1.2 GB of such kernels).
    """
    if x.ndim != 2 or x.flags.c_contiguous or not x.flags.f_contiguous:
        return np.ascontiguousarray(x)
    src = x.T
    out = np.empty(x.shape, x.dtype)
    for i in range(0, src.shape[0], block):
        out[:, i : i + block] = src[i : i + block].T
    return out


def _convert_one(value: Any, leaf: str, target: np.dtype | None) -> np.ndarray:
    arr = cast(np.asarray(value[...]), target)
    return contiguous(official_to_flax_leaf(arr, leaf))


def _stream(
    sd: Mapping[str, Any],
    plan: list[tuple[str, tuple[str, ...]]],
    target: np.dtype | None,
    progress: bool,
    desc: str,
) -> Iterator[tuple[tuple[str, ...], np.ndarray]]:
    from tqdm.auto import tqdm

    for key, path in tqdm(plan, desc=desc, unit="tensor", disable=not progress, leave=False):
        yield path, _convert_one(sd[key], path[-1], target)


def _prepare(
    state_dict: Mapping[str, Any], cfg: ModelConfig, backbone_only: bool | None
) -> tuple[Mapping[str, Any], list[tuple[str, tuple[str, ...]]], list[str], bool]:
    sd = normalize_state_dict(state_dict)
    if backbone_only is None:
        backbone_only = is_backbone_only(sd)
    shapes = param_shapes(cfg)
    if backbone_only:
        if cfg.encoder.kind != "vit":
            raise CheckpointMismatchError(
                "a DINOv2 backbone checkpoint needs a ViT model config (encoder.kind='vit'), "
                f"got encoder.kind={cfg.encoder.kind!r}"
            )
        if any(k.startswith("pixel_decoder.") for k in sd):
            raise CheckpointMismatchError(
                "not a backbone-only checkpoint: it has pixel_decoder keys"
            )
        sd = {
            k if k.startswith("pixel_encoder.") else f"pixel_encoder.{k}": v for k, v in sd.items()
        }
        shapes = {p: s for p, s in shapes.items() if p[0] == "pixel_encoder"}
    plan, extras = _plan(sd, shapes, unused_shapes(cfg), cfg)
    return sd, plan, extras, backbone_only


def check_state_dict(
    state_dict: Mapping[str, Any], cfg: ModelConfig, backbone_only: bool | None = None
) -> list[str]:
    """Check keys and shapes against `cfg` without reading tensors; return the unused keys.

    Raises CheckpointMismatchError listing missing, wrong-shape and unknown keys.
    `backbone_only` (None: detect) checks a DINOv2 backbone against the encoder only.
    """
    return _prepare(state_dict, cfg, backbone_only)[2]


def iter_params(
    state_dict: Mapping[str, Any],
    cfg: ModelConfig,
    dtype: Any = np.float32,
    progress: bool = False,
    backbone_only: bool | None = None,
) -> Iterator[tuple[tuple[str, ...], np.ndarray]]:
    """Validate `state_dict` against `cfg` now, then yield (Flax path, array) one at a time.

    Values are numpy arrays or lazy tensors with `.shape` that return an array on `[...]`;
    at most one source tensor and its converted copy are alive per step. `dtype`: floating
    tensors are cast to it (None or "keep": keep the checkpoint's dtype). For a DINOv2
    backbone (`backbone_only`, None: detect) only the encoder params are yielded.
    """
    sd, plan, _, _ = _prepare(state_dict, cfg, backbone_only)
    return _stream(sd, plan, resolve_dtype(dtype), progress, "converting")


def state_dict_to_params(
    state_dict: Mapping[str, Any],
    cfg: ModelConfig,
    dtype: Any = np.float32,
    progress: bool = False,
    place: Callable[[tuple[str, ...], np.ndarray], Any] | None = None,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Convert an official state dict to (Flax params, unused official tensors); strict.

    See `iter_params` for the value protocol and `dtype`; unused tensors (mask_token etc.)
    are returned in the official layout, cast like the params. `place(path, array)` maps
    each converted leaf as it is made (e.g. onto a device), so its host copy is freed at once.
    """
    try:
        sd, plan, extra_keys, _ = _prepare(state_dict, cfg, backbone_only=False)
    except CheckpointMismatchError as e:
        if is_backbone_only(state_dict):
            raise CheckpointMismatchError(
                f"{e}\nThis looks like a DINOv2 backbone checkpoint (no pixel_decoder keys): "
                "use keymap.dinov2_to_params (the CLI does this by itself)."
            ) from None
        raise
    target = resolve_dtype(dtype)
    place = place or (lambda path, x: x)
    flat = {p: place(p, x) for p, x in _stream(sd, plan, target, progress, "converting")}
    extras = {k: cast(np.asarray(sd[k][...]), target) for k in extra_keys}
    return traverse_util.unflatten_dict(flat), extras


# --------------------------------------------------------------------------------------------
# DINOv2 backbone checkpoints -> training initialisation


def init_decoder(cfg: ModelConfig, rng: jax.Array) -> dict:
    """Fresh decoder params: `init_params(cfg, rng)["pixel_decoder"]`.

    Official behaviour: docs/official_behaviour.md §6.5.

    Jitted so XLA drops the encoder's init and the forward pass that Flax's init runs:
    only the decoder's random draws are computed. Flax derives each param's key from the
    root key and its path, so the values are bitwise those of `jax.jit(init_params)`; an
    eager (unjitted) `init_params` draws the same bits but rounds the normal transform
    differently in the last place (~1e-7 relative).
    """
    return jax.tree_util.tree_map(np.asarray, _decoder_init_fn(cfg)(rng))


@functools.lru_cache(maxsize=4)
def _decoder_init_fn(cfg: ModelConfig) -> Any:
    from unidepth_jax.models.unidepth import init_params

    return jax.jit(lambda r: init_params(cfg, r)["pixel_decoder"])


def dinov2_to_params(
    state_dict: Mapping[str, Any],
    cfg: ModelConfig,
    rng: jax.Array,
    dtype: Any = np.float32,
    progress: bool = False,
    place: Callable[[tuple[str, ...], np.ndarray], Any] | None = None,
) -> tuple[dict, dict[str, np.ndarray]]:
    """DINOv2 backbone state dict -> (full Flax params, unused tensors), the training init.

    The encoder comes from the checkpoint (keys with or without `pixel_encoder.`, chunked
    `blocks.<c>.<i>` accepted), strictly checked; the decoder is freshly initialised from
    `rng`. `register_tokens`, which DINOv2 checkpoints lack, is kept aside as zeros (what the
    official loader leaves it at); mask_token and the final norm are kept aside as read.
    `place` as in `state_dict_to_params`.
    """
    sd, plan, extra_keys, _ = _prepare(state_dict, cfg, backbone_only=True)
    target = resolve_dtype(dtype)
    place = place or (lambda path, x: x)
    # The decoder first: its init compile is the memory peak, before the encoder is loaded.
    flat = {
        ("pixel_decoder", *p): place(("pixel_decoder", *p), cast(x, target))
        for p, x in traverse_util.flatten_dict(init_decoder(cfg, rng)).items()
    }
    _return_freed_memory()
    flat.update((p, place(p, x)) for p, x in _stream(sd, plan, target, progress, "encoder"))
    extras = {k: cast(np.asarray(sd[k][...]), target) for k in extra_keys}
    reg = "pixel_encoder.register_tokens"
    if reg not in extras:
        ref_dtype = cast_dtype(_src_dtype(sd["pixel_encoder.cls_token"]), target)
        extras[reg] = np.zeros(unused_shapes(cfg)[reg], ref_dtype)
    return traverse_util.unflatten_dict(flat), extras


def _return_freed_memory() -> None:
    # XLA's compile leaves ~0.3 GB of freed heap that glibc keeps in RSS; give it back before
    # the encoder is loaded (a no-op where malloc_trim does not exist).
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


# --------------------------------------------------------------------------------------------
# Flax -> official


class _OfficialView:
    """A Flax leaf seen as its official tensor: layout transform and cast on `[...]`."""

    def __init__(self, value: Any, leaf: str, target: np.dtype | None):
        self._value, self._leaf, self._target = value, leaf, target
        self.shape = official_shape(tuple(value.shape), leaf)
        self.dtype = cast_dtype(np.dtype(value.dtype), target)

    def __getitem__(self, index: Any) -> np.ndarray:
        arr = cast(np.asarray(self._value), self._target)
        arr = contiguous(flax_to_official_leaf(arr, self._leaf))
        return arr if index is Ellipsis else arr[index]


def official_view(
    params: Mapping, extras: Mapping[str, Any] | None = None, dtype: Any = None
) -> dict[str, Any]:
    """{official key: lazy tensor} of Flax params (+ unused tensors); nothing is copied yet.

    `dtype` casts floating tensors (None keeps each leaf's dtype).
    """
    target = resolve_dtype(dtype)
    out: dict[str, Any] = {}
    for path, value in traverse_util.flatten_dict(dict(params)).items():
        out[flax_path_to_official(path)] = _OfficialView(value, path[-1], target)
    for key, value in (extras or {}).items():
        out[key] = _OfficialView(value, key.rpartition(".")[2], target)
    return out


def params_to_state_dict(
    params: Mapping, extras: Mapping[str, np.ndarray] | None = None, dtype: Any = None
) -> dict[str, np.ndarray]:
    """Flax params (+ kept-aside unused tensors) -> official state dict of numpy arrays."""
    return {k: v[...] for k, v in official_view(params, extras, dtype).items()}


def check_params(cfg: ModelConfig, params: Any) -> None:
    """Raise CheckpointMismatchError unless `params` has exactly the paths/shapes of `cfg`."""
    shapes = param_shapes(cfg)
    got = {p: tuple(v.shape) for p, v in traverse_util.flatten_dict(dict(params)).items()}
    missing = [f"{'/'.join(p)} {s}" for p, s in shapes.items() if p not in got]
    wrong = [
        f"{'/'.join(p)}: checkpoint {got[p]} vs model {s}"
        for p, s in shapes.items()
        if p in got and got[p] != s
    ]
    unknown = [f"{'/'.join(p)} {s}" for p, s in got.items() if p not in shapes]
    if missing or wrong or unknown:
        raise CheckpointMismatchError(mismatch_message(missing, wrong, unknown, cfg, sep="/"))
