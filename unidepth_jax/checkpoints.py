"""Checkpoint files: official folders, safetensors, torch pickles, the Hub, our Orbax folders.

Converted checkpoint layout (`save` writes it, `load` reads it; format version 1):

    OUT/unidepth.json   {"format": "unidepth-jax", "version": 1, "model": ModelConfig.to_dict(),
                         "source": "<what it was converted from>", "dtype": "<params dtype>"}
    OUT/params/         Orbax (StandardCheckpointHandler) checkpoint of the Flax params tree
                        {"pixel_encoder": ..., "pixel_decoder": ...}
    OUT/extras/official_unused.safetensors
                        optional: the official tensors V1 never reads (`UNUSED_OFFICIAL_KEYS`),
                        official names and layout, so exporting back to torch is complete.

`dtype` is the dtype of every params leaf ("mixed" if they differ). The folder is written as
`OUT.tmp-*` beside OUT and renamed at the end, so OUT exists only when complete; a folder
without `unidepth.json` is treated as incomplete. `save` is single-process (training
checkpoints with multi-host arrays go through an Orbax CheckpointManager instead).

safetensors are read and written here without torch and without mmap (each tensor is read
into its own buffer, so converting never maps the whole file into memory); `.bin`/`.pth`
need torch and are unpickled with `weights_only=True`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import sys
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
from flax import traverse_util

from unidepth_jax import convert
from unidepth_jax.config import ModelConfig

FORMAT = "unidepth-jax"
VERSION = 1
META_FILE = "unidepth.json"
PARAMS_DIR = "params"
EXTRAS_DIR = "extras"
EXTRAS_FILE = "official_unused.safetensors"
OFFICIAL_WEIGHTS = ("model.safetensors", "pytorch_model.bin")
TORCH_SUFFIXES = (".bin", ".pth", ".pt")

# A sharding spec: one Sharding for every leaf, a nested dict of Shardings shaped like the
# params, or a callable (flax path, shape) -> Sharding.
ShardingSpec = Any


class CheckpointError(ValueError):
    """A checkpoint path cannot be used: unknown layout, incomplete, or unparseable."""


class MissingDependencyError(ImportError):
    """An optional dependency (torch, huggingface_hub) is needed for this checkpoint."""


class HubDownloadError(RuntimeError):
    """An `hf://` checkpoint could not be downloaded (offline, unknown repo or file)."""


# --------------------------------------------------------------------------------------------
# safetensors, without torch

_ST_DTYPES = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype(np.int64),
    "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16),
    "I8": np.dtype(np.int8),
    "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
}
_ST_NAMES = {v: k for k, v in _ST_DTYPES.items()}


class SafetensorsTensor:
    """One tensor of a .safetensors file, read from disk only when indexed (`t[...]`)."""

    def __init__(self, path: Path, key: str, dtype: np.dtype, shape: tuple, start: int, end: int):
        self.path, self.key, self.dtype, self.shape = path, key, dtype, shape
        self._start, self._nbytes = start, end - start

    def __getitem__(self, index: Any) -> np.ndarray:
        count = math.prod(self.shape)  # Python ints: no int64 wrap-around
        if count * self.dtype.itemsize != self._nbytes:
            raise CheckpointError(
                f"{self.path}: tensor {self.key} has {self._nbytes} bytes, "
                f"expected {count * self.dtype.itemsize} for {self.dtype} {self.shape}"
            )
        with open(self.path, "rb") as f:
            f.seek(self._start)
            # fromfile reads into a fresh buffer: no mapping of the file stays resident.
            arr = np.fromfile(f, dtype=self.dtype, count=count)
        if arr.size != count:
            raise CheckpointError(f"{self.path} is truncated (tensor {self.key})")
        if sys.byteorder == "big":  # the format is little-endian
            arr = arr.byteswap()
        arr = arr.reshape(self.shape)
        return arr if index is Ellipsis else arr[index]

    def __repr__(self) -> str:
        return f"SafetensorsTensor({self.key!r}, {self.dtype}, {self.shape})"


def read_safetensors(path: str | Path) -> dict[str, SafetensorsTensor]:
    """Lazy {key: tensor} view of a .safetensors file (header only; tensors read on `[...]`)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise CheckpointError(f"{path} is not a safetensors file (too short)")
        (n,) = struct.unpack("<Q", head)
        if n > min(size - 8, 100 << 20):
            raise CheckpointError(f"{path} is not a safetensors file (bad header length)")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
            raise CheckpointError(f"{path} is not a safetensors file: {e}") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} is not a safetensors file (header is not a JSON object)")
    base = 8 + n
    out = {}
    for key, info in header.items():
        if key == "__metadata__":
            continue
        try:
            dtype, offsets, shape = info["dtype"], info["data_offsets"], info["shape"]
            if not isinstance(dtype, str) or dtype not in _ST_DTYPES:
                raise CheckpointError(f"{path}: tensor {key} has unsupported dtype {dtype!r}")
            start, end = (base + _index(o) for o in offsets)
            shape = tuple(_index(s) for s in shape)
        except (TypeError, KeyError, ValueError) as e:
            if isinstance(e, CheckpointError):
                raise
            raise CheckpointError(
                f"{path}: bad header entry for tensor {key}: {info!r} (need dtype, shape and "
                "data_offsets [start, end] of non-negative integers)"
            ) from None
        if end > size:
            raise CheckpointError(f"{path} is truncated (tensor {key})")
        if start > end:
            raise CheckpointError(f"{path}: tensor {key} has data_offsets {offsets} (end < start)")
        out[key] = SafetensorsTensor(path, key, _ST_DTYPES[dtype], shape, start, end)
    return out


def _index(v: Any) -> int:
    # bool is an int in Python, and float shapes truncate silently: both are malformed here.
    if type(v) is not int or v < 0:
        raise ValueError(f"not a non-negative integer: {v!r}")
    return v


def write_safetensors(
    path: str | Path, tensors: Mapping[str, Any], metadata: Mapping[str, str] | None = None
) -> None:
    """Write {key: array-like} as .safetensors, one tensor in memory at a time; atomic.

    Values are numpy arrays or lazy tensors with `.shape`, `.dtype` and `[...]`; the header
    is built from the declared shapes and dtypes, then each tensor is materialised, checked
    and written in turn.
    """
    path = Path(path)
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offset = 0
    for key, value in tensors.items():
        dtype = np.dtype(value.dtype)
        if dtype not in _ST_NAMES:
            raise ValueError(f"cannot write {key}: dtype {dtype} has no safetensors name")
        nbytes = int(np.prod(value.shape, dtype=np.int64)) * dtype.itemsize
        header[key] = {
            "dtype": _ST_NAMES[dtype],
            "shape": [int(s) for s in value.shape],
            "data_offsets": [offset, offset + nbytes],
        }
        offset += nbytes
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the reference writer pads the header to 8 bytes
    tmp = path.with_name(f"{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(blob)))
            f.write(blob)
            for key, value in tensors.items():
                arr = np.asarray(value if isinstance(value, np.ndarray) else value[...])
                info = header[key]
                if list(arr.shape) != info["shape"] or _ST_NAMES.get(arr.dtype) != info["dtype"]:
                    raise ValueError(
                        f"{key}: declared {info['dtype']} {info['shape']}, got "
                        f"{arr.dtype} {list(arr.shape)}"
                    )
                arr = np.ascontiguousarray(arr)
                (arr.byteswap() if sys.byteorder == "big" else arr).tofile(f)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# torch pickles (optional dependency)


class TorchTensor:
    """A tensor of a torch checkpoint, turned into numpy only when indexed (`t[...]`)."""

    def __init__(self, tensor: Any):
        self._t = tensor
        self.shape = tuple(tensor.shape)
        self.dtype = _torch_to_numpy_dtype(tensor.dtype)

    def __getitem__(self, index: Any) -> np.ndarray:
        import torch

        t = self._t.detach().cpu()
        if t.dtype == torch.bfloat16:
            # numpy has no bfloat16: reinterpret the bits as ml_dtypes.bfloat16 (exact).
            arr = t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
        else:
            arr = t.contiguous().numpy()
        # Own the memory: torch's storage may be a mapping of the file.
        arr = np.array(arr, copy=True)
        return arr if index is Ellipsis else arr[index]

    def __repr__(self) -> str:
        return f"TorchTensor({self.dtype}, {self.shape})"


def _torch_to_numpy_dtype(dt: Any) -> np.dtype:
    import torch

    table = {
        torch.float64: np.float64,
        torch.float32: np.float32,
        torch.float16: np.float16,
        torch.bfloat16: ml_dtypes.bfloat16,
        torch.int64: np.int64,
        torch.int32: np.int32,
        torch.int16: np.int16,
        torch.int8: np.int8,
        torch.uint8: np.uint8,
        torch.bool: np.bool_,
    }
    if dt not in table:
        raise CheckpointError(f"unsupported torch dtype {dt}")
    return np.dtype(table[dt])


def read_torch(path: str | Path) -> dict[str, TorchTensor]:
    """{key: lazy tensor} of a `.bin`/`.pth` state dict, unpickled with `weights_only=True`."""
    path = Path(path)
    try:
        import torch
    except ImportError:
        raise MissingDependencyError(
            f"{path.name} is a torch pickle and reading it needs torch: `pip install torch` "
            "(or `pip install 'unidepth-jax[torch]'`), or convert it to .safetensors first"
        ) from None

    def torch_load() -> Any:
        try:
            # mmap keeps the tensors out of anonymous memory; they are copied one by one.
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:
            if "mmap" not in str(e):  # legacy (non-zip) files cannot be mapped
                raise
        return torch.load(path, map_location="cpu", weights_only=True)

    try:
        sd = torch_load()
    except Exception as e:  # an UnpicklingError names the global it refused to run
        raise CheckpointError(f"cannot read {path} with torch (weights_only=True): {e}") from None
    sd = convert.unwrap_state_dict(sd)
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: entries that are not tensors: {sorted(bad)[:10]}")
    return {k: TorchTensor(v) for k, v in sd.items()}


def read_state_dict(path: str | Path) -> dict[str, Any]:
    """Lazy state dict of one weights file, by suffix: .safetensors, or .bin/.pth/.pt (torch)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint file {path} does not exist")
    if path.suffix == ".safetensors":
        return read_safetensors(path)
    if path.suffix in TORCH_SUFFIXES:
        return read_torch(path)
    raise CheckpointError(
        f"unknown checkpoint file type {path.name!r}: expected .safetensors, .bin, .pth or .pt"
    )


# --------------------------------------------------------------------------------------------
# Hugging Face Hub (optional dependency)


def is_hub_uri(path: Any) -> bool:
    """Whether `path` is an `hf://owner/name[@revision]` reference."""
    return isinstance(path, str) and path.startswith("hf://")


def resolve_hub(uri: str) -> Path:
    """Download config.json + weights of `hf://owner/name[@revision]`; return the local folder."""
    repo, _, revision = uri.removeprefix("hf://").strip("/").partition("@")
    if repo.count("/") != 1:
        raise CheckpointError(f"{uri!r}: expected hf://owner/name or hf://owner/name@revision")
    try:
        import huggingface_hub
        from huggingface_hub import errors as hub_errors
    except ImportError:
        raise MissingDependencyError(
            f"downloading {uri} needs huggingface_hub: `pip install huggingface_hub` (or "
            "`pip install 'unidepth-jax[hub]'`), or download the repository elsewhere and pass "
            "its folder"
        ) from None
    offline = (
        f"cannot download {uri}: the Hugging Face Hub is unreachable (offline?) and the files "
        "are not in the local cache. On a machine with internet run `huggingface-cli download "
        f"{repo} --local-dir DIR` and pass DIR instead"
    )

    def get(name: str) -> Path:
        return Path(huggingface_hub.hf_hub_download(repo, name, revision=revision or None))

    try:
        cfg = get("config.json")
        for name in OFFICIAL_WEIGHTS:
            try:
                get(name)
                break
            except hub_errors.LocalEntryNotFoundError:
                raise
            except hub_errors.EntryNotFoundError:
                continue
        else:
            raise HubDownloadError(f"{uri} has none of {', '.join(OFFICIAL_WEIGHTS)}")
    except hub_errors.LocalEntryNotFoundError as e:
        raise HubDownloadError(f"{offline} ({type(e).__name__})") from None
    except hub_errors.RepositoryNotFoundError:
        raise HubDownloadError(f"{uri}: no such repository on the Hub (or it is private)") from None
    except hub_errors.RevisionNotFoundError:
        raise HubDownloadError(f"{uri}: no such revision {revision!r}") from None
    except hub_errors.EntryNotFoundError:
        raise HubDownloadError(f"{uri} has no config.json: not a UniDepth repository") from None
    except OSError as e:  # connection failures that the hub client did not translate
        raise HubDownloadError(f"{offline} ({e})") from None
    return cfg.parent


# --------------------------------------------------------------------------------------------
# Official folders


def official_weights(folder: Path) -> Path:
    """The weights file of an official folder: model.safetensors, else pytorch_model.bin."""
    for name in OFFICIAL_WEIGHTS:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p.name for p in folder.iterdir())[:20]
    raise CheckpointError(
        f"{folder} has no weights: expected {' or '.join(OFFICIAL_WEIGHTS)} next to config.json "
        f"(found: {found})"
    )


def load_official(
    path: str | Path, dtype: Any = np.float32, progress: bool = False
) -> tuple[ModelConfig, dict, dict]:
    """Official folder (config.json + model.safetensors | pytorch_model.bin) -> (cfg, params,
    unused tensors), all numpy on the host."""
    path = Path(path)
    cfg = convert.load_config(path / "config.json")
    sd = read_state_dict(official_weights(path))
    return (cfg, *convert.state_dict_to_params(sd, cfg, dtype=dtype, progress=progress))


# --------------------------------------------------------------------------------------------
# Our converted (Orbax) folders


def dtype_name(params: Any) -> str:
    """The dtype name of every params leaf, or "mixed"."""
    names = {np.dtype(x.dtype).name for x in jax.tree_util.tree_leaves(params)}
    return names.pop() if len(names) == 1 else "mixed"


def save(
    path: str | Path,
    cfg: ModelConfig,
    params: Any,
    extras: Mapping[str, Any] | None = None,
    source: str = "",
    overwrite: bool = False,
) -> Path:
    """Write a converted checkpoint folder (layout in the module docstring), atomically."""
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"{path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise CheckpointError(f"{path} already exists and is not empty (pass overwrite=True)")
    check_params(cfg, params)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        tmp.mkdir()
        # At most 1 GB in flight: the default (96 GB) stages every array before writing.
        ckptr = ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=1))
        ckptr.save(tmp / PARAMS_DIR, args=ocp.args.StandardSave(params))
        ckptr.close()
        if extras:
            (tmp / EXTRAS_DIR).mkdir()
            write_safetensors(tmp / EXTRAS_DIR / EXTRAS_FILE, dict(extras))
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "model": cfg.to_dict(),
            "source": str(source),
            "dtype": dtype_name(params),
        }
        # Written last: its presence marks the folder complete.
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
        old = None
        if path.exists():
            old = path.with_name(f"{path.name}.old-{uuid.uuid4().hex[:8]}")
            path.rename(old)
        try:
            tmp.rename(path)
        except OSError:
            if old is not None:
                old.rename(path)  # put the previous checkpoint back
            raise
        if old is not None:
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def check_params(cfg: ModelConfig, params: Any) -> None:
    """Raise CheckpointMismatchError unless `params` has exactly the paths/shapes of `cfg`."""
    shapes = convert.param_shapes(cfg)
    got = {p: tuple(v.shape) for p, v in traverse_util.flatten_dict(dict(params)).items()}
    missing = [f"{'/'.join(p)} {s}" for p, s in shapes.items() if p not in got]
    wrong = [
        f"{'/'.join(p)}: checkpoint {got[p]} vs model {s}"
        for p, s in shapes.items()
        if p in got and got[p] != s
    ]
    unknown = [f"{'/'.join(p)} {s}" for p, s in got.items() if p not in shapes]
    if missing or wrong or unknown:
        raise convert.CheckpointMismatchError(
            convert.mismatch_message(missing, wrong, unknown, cfg, sep="/")
        )


def read_meta(path: str | Path) -> dict[str, Any]:
    """The parsed `unidepth.json` of a converted folder (format and version checked)."""
    path = Path(path)
    f = path / META_FILE
    if not f.is_file():
        raise CheckpointError(
            f"{path} has no {META_FILE}: not a converted checkpoint, or incomplete"
        )
    try:
        meta = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"cannot parse {f}: {e}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{f}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{f}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise CheckpointError(
            f"{f}: format version {meta.get('version')!r}; this unidepth_jax reads version "
            f"{VERSION} (upgrade unidepth_jax)"
        )
    return meta


def _sharding_fn(sharding: ShardingSpec) -> Callable[[tuple, tuple], Any]:
    """Normalise a sharding spec to a (flax path, shape) -> Sharding | None function."""
    if sharding is None:
        return lambda path, shape: None
    if isinstance(sharding, jax.sharding.Sharding):
        return lambda path, shape: sharding
    if callable(sharding):
        return sharding
    if isinstance(sharding, Mapping):
        flat = traverse_util.flatten_dict(dict(sharding))

        def lookup(path: tuple, shape: tuple) -> Any:
            if path not in flat:
                raise CheckpointError(f"sharding tree has no entry for param {'/'.join(path)}")
            return flat[path]

        return lookup
    raise TypeError(
        "sharding must be None, a jax Sharding, a dict of Shardings shaped like the params, or "
        f"a callable (path, shape) -> Sharding; got {type(sharding).__name__}"
    )


def _place(path: tuple, value: np.ndarray, sharding_fn: Callable) -> jax.Array:
    s = sharding_fn(path, tuple(value.shape))
    # Without a sharding: uncommitted on the default device, like jnp.asarray (jit then
    # shares executables with host-array params instead of compiling a committed variant).
    return jax.device_put(value) if s is None else jax.device_put(value, s)


def load_converted(
    path: str | Path,
    sharding: ShardingSpec = None,
    dtype: Any = None,
    to_host: bool = False,
) -> tuple[ModelConfig, dict, dict[str, np.ndarray]]:
    """A converted folder -> (cfg, params, unused official tensors).

    Params are restored straight onto `sharding` (see `ShardingSpec`); with None they are
    uncommitted arrays on the default device, with `to_host` numpy arrays. `dtype` casts
    floating params and extras on restore (None keeps the stored dtype).
    """
    import orbax.checkpoint as ocp

    path = Path(path)
    meta = read_meta(path)
    try:
        cfg = ModelConfig.from_dict(meta["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path / META_FILE}: unparseable model config: {e}") from None
    pdir = path.absolute() / PARAMS_DIR  # Orbax resolves relative paths inconsistently
    if not pdir.is_dir():
        raise CheckpointError(f"{path} has {META_FILE} but no {PARAMS_DIR}/ (incomplete copy?)")
    target = convert.resolve_dtype(dtype)
    try:
        with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as reader:
            item_meta = reader.metadata(pdir).item_metadata
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{pdir} is not a readable Orbax checkpoint: {_first_line(e)}") from e
    if item_meta is None:
        raise CheckpointError(f"{pdir} is not a readable Orbax checkpoint (no metadata)")
    # PyTreeRestore takes per-leaf RestoreArgs: numpy targets without allocating them first.
    ckptr = ocp.Checkpointer(ocp.PyTreeCheckpointHandler(restore_concurrent_gb=1))
    try:
        flat_meta = traverse_util.flatten_dict(item_meta.tree)
        try:
            check_params(cfg, traverse_util.unflatten_dict(flat_meta))
        except convert.CheckpointMismatchError as e:  # name the folder: its two halves disagree
            raise convert.CheckpointMismatchError(f"{path}: params/ vs {META_FILE}: {e}") from None

        def want(m: Any) -> np.dtype:
            return convert.cast_dtype(np.dtype(m.dtype), target)

        fn = _sharding_fn(sharding)
        if sharding is None:
            args = {
                p: ocp.RestoreArgs(restore_type=np.ndarray, dtype=want(m))
                for p, m in flat_meta.items()
            }
        else:
            args = {
                p: ocp.ArrayRestoreArgs(sharding=fn(p, tuple(m.shape)), dtype=want(m))
                for p, m in flat_meta.items()
            }
        try:
            restored = ckptr.restore(
                pdir, args=ocp.args.PyTreeRestore(restore_args=traverse_util.unflatten_dict(args))
            )
        except (OSError, ValueError) as e:  # tensorstore reports damaged files as ValueError
            if isinstance(e, CheckpointError):
                raise
            raise CheckpointError(
                f"{pdir}: damaged Orbax checkpoint (a file is missing, truncated or corrupted): "
                f"{_first_line(e)}; convert the checkpoint again or restore a complete copy"
            ) from e
    finally:
        ckptr.close()
    if sharding is None and not to_host:
        flat = traverse_util.flatten_dict(restored)
        del restored
        for p in list(flat):  # one leaf at a time: at most one leaf is held twice
            flat[p] = _place(p, flat.pop(p), fn)
        restored = traverse_util.unflatten_dict(flat)
    extras = {}
    ef = path / EXTRAS_DIR / EXTRAS_FILE
    if ef.is_file():
        extras = {k: convert.cast(v[...], target) for k, v in read_safetensors(ef).items()}
    return cfg, restored, extras


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:500]


def checkpoint_kind(path: str | Path) -> str:
    """'converted' (unidepth.json), 'workdir' (training run), 'official' or 'unknown'."""
    path = Path(path)
    if (path / META_FILE).is_file():
        return "converted"
    if (path / "config.json").is_file() and (path / "checkpoints").is_dir():
        return "workdir"
    if (path / "config.json").is_file() and any((path / n).is_file() for n in OFFICIAL_WEIGHTS):
        return "official"
    return "unknown"


def load(
    path: str | Path, sharding: ShardingSpec = None, dtype: Any = None, ema: bool = True
) -> tuple[ModelConfig, Any]:
    """(config, params) from any supported checkpoint: converted folder, official folder, hf://,
    or a training workdir (its latest checkpoint; EMA params unless `ema=False`).

    `sharding` places params as they are read (see `ShardingSpec`; None: uncommitted on the
    default device). `dtype` casts floating params; None keeps a converted checkpoint's dtype
    and converts official weights to float32.
    """
    if is_hub_uri(path):
        path = resolve_hub(path)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint path {path} does not exist")
    kind = checkpoint_kind(path) if path.is_dir() else "file"
    if kind == "unknown" and (path / PARAMS_DIR).is_dir():
        raise CheckpointError(f"{path} has {PARAMS_DIR}/ but no {META_FILE}: incomplete checkpoint")
    if kind == "converted":
        cfg, params, _ = load_converted(path, sharding=sharding, dtype=dtype)
        return cfg, params
    if kind == "official":
        cfg = convert.load_config(path / "config.json")
        sd = read_state_dict(official_weights(path))
        fn = _sharding_fn(sharding)
        params, _ = convert.state_dict_to_params(
            sd,
            cfg,
            dtype=np.float32 if dtype is None else dtype,
            place=lambda p, v: _place(p, v, fn),
        )
        return cfg, params
    if kind == "workdir":
        from unidepth_jax.train import checkpoint as train_ckpt

        try:
            experiment, params = train_ckpt.load_params(path, ema=ema)
            cfg = ModelConfig.from_dict(experiment["model"])
        except FileNotFoundError as e:
            raise CheckpointError(
                f"{path} is a training workdir without a complete checkpoint yet ({e}); wait "
                "for the first save (config.checkpoint_every steps) or pass another checkpoint"
            ) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            if isinstance(e, CheckpointError):
                raise
            raise CheckpointError(
                f"{path}: cannot read the training workdir's latest checkpoint or its "
                f"config.json: {type(e).__name__}: {_first_line(e)}"
            ) from e
        target = convert.resolve_dtype(dtype)
        fn = _sharding_fn(sharding)
        flat = traverse_util.flatten_dict(params)
        for p in list(flat):
            flat[p] = _place(p, convert.cast(np.asarray(flat.pop(p)), target), fn)
        params = traverse_util.unflatten_dict(flat)
        check_params(cfg, params)
        return cfg, params
    if path.is_dir() and (path / "config.json").is_file():
        official_weights(path)  # raises the "no weights" error
    raise CheckpointError(
        f"{path} is not a checkpoint folder: expected a converted checkpoint ({META_FILE} + "
        f"{PARAMS_DIR}/) or the official layout (config.json + model.safetensors or "
        "pytorch_model.bin); convert single weight files with `unidepth-jax convert`"
    )


def load_for_training(
    path: str | Path, cfg: ModelConfig, rng: jax.Array
) -> tuple[ModelConfig, Any]:
    """Initial params for training `cfg` from `path` (train.py's `--config.init`).

    Accepts any checkpoint `load` reads (its architecture must equal `cfg`'s), a single
    official weight file, or a DINOv2 backbone checkpoint (`dinov2_vit*14_pretrain.pth` /
    .safetensors): then the encoder comes from the file and the decoder is freshly
    initialised (docs/official_behaviour.md §6.5).
    """
    path = Path(path)
    if path.is_dir() or is_hub_uri(path):
        loaded_cfg, params = load(path)
    else:
        sd = read_state_dict(path)
        if convert.is_backbone_only(sd):
            params, _ = convert.dinov2_to_params(sd, cfg, rng)
            return cfg, params
        loaded_cfg = cfg
        params, _ = convert.state_dict_to_params(sd, cfg)
    arch = lambda c: (c.encoder, c.decoder)  # noqa: E731
    if arch(loaded_cfg) != arch(cfg):
        raise CheckpointError(
            f"--config.init={path} holds a different architecture than the experiment config:\n"
            f"  checkpoint: {loaded_cfg.encoder}, {loaded_cfg.decoder}\n"
            f"  config:     {cfg.encoder}, {cfg.decoder}\n"
            "Use the matching configs/*.py, or a DINOv2 backbone file for a fresh decoder."
        )
    return cfg, params
