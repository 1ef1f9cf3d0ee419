"""Run an exported UniDepth V1 artifact with only its `requirements.txt` (no unidepth_jax, no flax).

`unidepth-jax export` copies this file next to every artifact as `run_exported.py`, so a
deployment needs nothing of this project:

    pip install -r ARTIFACT/requirements.txt     # jax, jaxlib, numpy, flatbuffers (pinned)
    python run_exported.py ARTIFACT --rgb images.npy [--intrinsics K.npy] --out outputs.npz

    import run_exported
    model = run_exported.load("ARTIFACT")
    out = model(rgb_uint8_BHW3)          # or model(rgb, K_B33) for a --with-intrinsics export
    out["depth"], out["points"], out["intrinsics"], out["intrinsics_pred"], out["rays"]

An artifact folder holds `exported.bin` (a serialised `jax.export.Exported`: StableHLO of
`(params, rgb[, K]) -> outputs`), `params.npz` (the flattened params `p0000`, `p0001`... in the
order the function takes them; swap weights by writing another file with the same names,
shapes and dtypes), `manifest.json` (inputs, outputs, shapes, dtypes, units, platforms and the
runtime requirements with the versions it was exported with) and `requirements.txt` (the same
requirements for pip).

Only the standard library is imported at module level: the runtime requirements are checked
before jax is imported, so a missing one is reported as the `pip install` line that adds it.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

FORMAT = "unidepth-jax-export/1"
# Distribution names the loader needs (each is also its import name). jax imports flatbuffers
# only to deserialise, so `pip install jax numpy` alone is not enough.
RUNTIME_PACKAGES = ("jax", "jaxlib", "numpy", "flatbuffers")
# `jax.export` platform names (what `--platforms` takes and `jax.export` records).
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


class ArtifactError(ValueError):
    """The artifact cannot run here or was called wrongly; the message says how to fix it."""


class MissingRequirements(ImportError):
    """A runtime requirement of the artifact is not installed; the message has the pip line."""


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The artifact's manifest.json, with its format checked."""
    path = Path(path)
    file = path / "manifest.json"
    if not file.is_file():
        raise ArtifactError(f"{path}: no manifest.json (not an artifact of unidepth-jax export)")
    manifest = json.loads(file.read_text())
    if manifest.get("format") != FORMAT:
        raise ArtifactError(f"{path}: manifest format {manifest.get('format')!r}, need {FORMAT!r}")
    return manifest


def requirements(manifest: dict[str, Any]) -> dict[str, str | None]:
    """Package -> version the artifact was exported with (None where the manifest has none)."""
    return manifest.get("requirements") or {name: None for name in RUNTIME_PACKAGES}


def installed_version(name: str) -> str | None:
    """Version of an importable installed distribution, or None if it is missing."""
    try:
        version = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None
    return version if importlib.util.find_spec(name) is not None else None


def pip_line(reqs: dict[str, str | None]) -> str:
    """`pip install a==1 b==2` for the given requirements."""
    return "pip install " + " ".join(n if v is None else f"{n}=={v}" for n, v in reqs.items())


def check_requirements(manifest: dict[str, Any]) -> None:
    """Raise MissingRequirements naming the pip line for what is missing; warn on other versions."""
    reqs = requirements(manifest)
    have = {name: installed_version(name) for name in reqs}
    missing = {n: v for n, v in reqs.items() if have[n] is None}
    if missing:
        raise MissingRequirements(
            f"this artifact needs {', '.join(missing)}, not installed in this Python "
            f"({sys.executable}). Install with:\n  {pip_line(missing)}"
        )
    other = {n: v for n, v in reqs.items() if v is not None and have[n] != v}
    if other:
        # jax.export reads artifacts of older jax releases (within its compatibility window),
        # so another version is usually fine; say which pins reproduce the export exactly.
        got = ", ".join(f"{n} {have[n]}" for n in other)
        warnings.warn(
            f"artifact exported with other versions than installed here ({got}); if it fails "
            f"to load or differs, {pip_line(other)}",
            stacklevel=3,
        )


def check_platform(platforms: Sequence[str], jax_module: Any) -> None:
    """Raise ArtifactError unless jax's default backend is one the artifact was exported for."""
    here = jax_module.export.default_export_platform()
    platforms = list(platforms)
    if here in platforms:
        return
    fixes = [f"re-export with --platforms {','.join([*platforms, here])}"]
    if "cpu" in platforms:
        fixes.insert(0, "run it on the CPU with JAX_PLATFORMS=cpu")
    if "cuda" in platforms and here == "cpu":
        fixes.insert(
            0,
            "run it on an NVIDIA GPU with jax's CUDA build "
            f"(pip install 'jax[cuda12]=={jax_module.__version__}', or cuda13)",
        )
    raise ArtifactError(
        f"this artifact was exported for platforms {platforms}, but jax here runs on {here!r}: "
        + "; or ".join(fixes)
    )


class ExportedModel:
    """A deserialised artifact: call it with numpy arrays, get a dict of numpy arrays."""

    def __init__(self, path: str | Path, params_file: str | Path | None = None):
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        check_requirements(self.manifest)
        import jax
        import jax.numpy as jnp
        import numpy as np

        blob = (self.path / self.manifest["exported"]).read_bytes()
        self.exported = jax.export.deserialize(bytearray(blob))
        check_platform(self.exported.platforms, jax)
        specs = self.manifest["params"]
        with np.load(params_file or self.path / self.manifest["params_file"]) as z:
            arrays = []
            for i, spec in enumerate(specs):
                a = z[f"p{i:04d}"]
                if spec["dtype"] == "bfloat16" and a.dtype == np.uint16:
                    a = a.view(jnp.bfloat16)  # stored as its bits (see export.export_model)
                if list(a.shape) != spec["shape"] or str(a.dtype) != spec["dtype"]:
                    raise ArtifactError(
                        f"param p{i:04d} ({spec['name']}): file has {a.shape} {a.dtype}, the "
                        f"function takes {tuple(spec['shape'])} {spec['dtype']}"
                    )
                arrays.append(jnp.asarray(a))
        self.params = arrays
        # jit caches the compiled executable across calls.
        self._call = jax.jit(self.exported.call)

    @property
    def inputs(self) -> list[dict[str, Any]]:
        """Name, shape and dtype of each non-param input."""
        return self.manifest["inputs"]

    def __call__(self, rgb: Any, intrinsics: Any | None = None) -> dict[str, Any]:
        """Run the exported function on rgb (B, H, W, 3) [and K (B, 3, 3)]; numpy outputs."""
        import jax.numpy as jnp
        import numpy as np

        given = [("rgb", rgb)] + ([("intrinsics", intrinsics)] if intrinsics is not None else [])
        if len(given) != len(self.inputs):
            names = [i["name"] for i in self.inputs]
            raise ArtifactError(f"this artifact takes inputs {names}, got {[n for n, _ in given]}")
        args = []
        for (name, value), spec in zip(given, self.inputs):
            arr = np.asarray(value)
            if arr.dtype != np.dtype(spec["dtype"]):
                if spec["dtype"] == "uint8" or not np.issubdtype(arr.dtype, np.number):
                    raise ArtifactError(f"{name} must be {spec['dtype']}, got {arr.dtype}")
                arr = arr.astype(spec["dtype"])
            if list(arr.shape) != spec["shape"]:
                raise ArtifactError(
                    f"{name} must have shape {tuple(spec['shape'])} (fixed at export), "
                    f"got {arr.shape}"
                )
            args.append(jnp.asarray(arr))
        out = self._call(self.params, *args)
        return {k: np.asarray(v) for k, v in out.items()}


def load(path: str | Path, params_file: str | Path | None = None) -> ExportedModel:
    """Load an artifact folder (optionally with other weights of the same layout)."""
    return ExportedModel(path, params_file)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run an artifact on .npy inputs and save the outputs as .npz."""
    p = argparse.ArgumentParser(
        description="Run an exported UniDepth V1 artifact "
        "(needs only its requirements.txt: pip install -r ARTIFACT/requirements.txt).",
    )
    p.add_argument("artifact", help="artifact folder (manifest.json, exported.bin, params.npz)")
    p.add_argument("--rgb", required=True, help=".npy uint8 (B, H, W, 3) of the exported shape")
    p.add_argument("--intrinsics", help=".npy float32 (B, 3, 3), for --with-intrinsics exports")
    p.add_argument("--out", required=True, help="output .npz")
    a = p.parse_args(argv)
    try:
        model = load(a.artifact)
        import numpy as np

        K = np.load(a.intrinsics) if a.intrinsics else None
        out = model(np.load(a.rgb), K)
    except (ArtifactError, MissingRequirements, FileNotFoundError) as e:
        print(f"run_exported.py: error: {e}", file=sys.stderr)
        return 2
    np.savez(a.out, **out)
    for k, v in out.items():
        print(f"{k}: {v.shape} {v.dtype}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
