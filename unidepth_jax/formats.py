"""Weight files, without model knowledge: safetensors, torch pickles, the Hugging Face Hub.

safetensors are read with the `safetensors` library, one tensor at a time: each read opens
the file, copies that tensor into its own buffer and closes the file again. The library maps
the whole file, and a mapping kept open across tensors leaves every page read so far resident
(reading a 1.7 GB file through one open handle peaked at 1.7 GB RSS, through one handle per
tensor at the size of one tensor), so none is kept open. bfloat16 comes back as
`ml_dtypes.bfloat16` only because ml_dtypes is imported (numpy resolves the name "bfloat16"
through it). Writing is done here, one tensor in memory at a time: the library's `save_file`
takes every array at once. `.bin`/`.pth` need torch and are unpickled with `weights_only=True`.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
import safetensors

OFFICIAL_WEIGHTS = ("model.safetensors", "pytorch_model.bin")
TORCH_SUFFIXES = (".bin", ".pth", ".pt")


class CheckpointError(ValueError):
    """A checkpoint path cannot be used: unknown layout, incomplete, or unparseable."""


class MissingDependencyError(ImportError):
    """An optional dependency (torch, huggingface_hub) is needed for this checkpoint."""


class HubDownloadError(RuntimeError):
    """An `hf://` checkpoint could not be downloaded (offline, unknown repo or file)."""


# --------------------------------------------------------------------------------------------
# safetensors

# The dtypes read and written. float8 is left out: the library's numpy reader cannot make it
# (it looks for numpy.float8_e4m3fn), and no UniDepth or DINOv2 checkpoint holds it.
_ST_DTYPES = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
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

    def __init__(self, path: Path, key: str, dtype: np.dtype, shape: tuple):
        self.path, self.key, self.dtype, self.shape = path, key, dtype, shape

    def __getitem__(self, index: Any) -> np.ndarray:
        with _safe_open(self.path) as f:  # closed at once: no mapping of the file stays
            arr = f.get_tensor(self.key)
        if arr.dtype != self.dtype or arr.shape != self.shape:  # the file changed under us
            raise CheckpointError(
                f"{self.path}: tensor {self.key} is {arr.dtype} {arr.shape}, its header said "
                f"{self.dtype} {self.shape}"
            )
        return arr if index is Ellipsis else arr[index]

    def __repr__(self) -> str:
        return f"SafetensorsTensor({self.key!r}, {self.dtype}, {self.shape})"


def _safe_open(path: Path) -> Any:
    """`safetensors.safe_open` that reports a damaged file as CheckpointError naming it."""
    try:
        return safetensors.safe_open(path, framework="numpy")
    except safetensors.SafetensorError as e:
        why = str(e).removeprefix("Error while deserializing header: ")
        if "incomplete metadata" in why:  # the tensors' data_offsets and the file size differ
            raise CheckpointError(
                f"{path} is truncated (or has bytes after the last tensor): {why}"
            ) from None
        raise CheckpointError(f"{path} is not a safetensors file: {why}") from None


def read_safetensors(path: str | Path) -> dict[str, SafetensorsTensor]:
    """Lazy {key: tensor} view of a .safetensors file (header only; tensors read on `[...]`)."""
    path = Path(path)
    out = {}
    with _safe_open(path) as f:
        for key in f.keys():
            info = f.get_slice(key)
            name = info.get_dtype()
            if name not in _ST_DTYPES:
                raise CheckpointError(f"{path}: tensor {key} has unsupported dtype {name!r}")
            shape = tuple(int(s) for s in info.get_shape())
            out[key] = SafetensorsTensor(path, key, _ST_DTYPES[name], shape)
    return out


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
    sd = unwrap_state_dict(sd)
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


def unwrap_state_dict(sd: Mapping[str, Any]) -> Mapping[str, Any]:
    """Strip a top-level "model"/"state_dict" wrapper and DDP's `module.` prefixes."""
    for wrapper in ("model", "state_dict"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
            break
    if any(k.startswith("module.") for k in sd):
        sd = {k.removeprefix("module."): v for k, v in sd.items()}
    return sd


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
