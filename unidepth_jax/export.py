"""Export the jitted inference function with `jax.export` (StableHLO) plus its params.

The artifact is a folder (see `export_runtime` for the layout and the loader); its
`requirements.txt` pins what the loader needs to the versions exported with. Params are an
input of the exported function rather than baked-in constants: the StableHLO stays small, the
weights live in a plain `.npz` that can be swapped, and one export serves any checkpoint of
the same architecture. Shapes are static: the function is exported for one batch size and one
input image size (`infer`'s letterbox and resampling weights are fixed at trace time).
"""

from __future__ import annotations

import importlib.metadata
import platform
import shutil
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from unidepth_jax import export_runtime
from unidepth_jax.inference import UniDepthV1, infer_core
from unidepth_jax.predict import compact_json

OUTPUTS_DOC = {
    "depth": "(B, H, W) float32 z-buffer depth in metres",
    "points": "(B, H, W, 3) float32 camera-frame points in metres (x right, y down, z forward)",
    "intrinsics": "(B, 3, 3) float32 K used for the points, input pixels (the given K if any)",
    "intrinsics_pred": "(B, 3, 3) float32 K predicted by the camera head, input pixels",
    "rays": "(B, H, W, 3) float32 unit camera rays of the K used",
}


def param_names(params) -> list[str]:
    """'/'-joined paths of the params' leaves in `jax.tree_util` flattening order."""
    paths, _ = zip(*jax.tree_util.tree_flatten_with_path(params)[0])
    return ["/".join(str(getattr(k, "key", k)) for k in path) for path in paths]


def runtime_requirements() -> dict[str, str]:
    """Versions installed here of what the artifact's loader needs (`RUNTIME_PACKAGES`)."""
    return {n: importlib.metadata.version(n) for n in export_runtime.RUNTIME_PACKAGES}


def requirements_txt(reqs: dict[str, str], platforms: Sequence[str]) -> str:
    """The artifact's requirements.txt: the exported-with versions, pinned."""
    lines = [
        "# Runtime of this unidepth-jax export, pinned to the versions it was exported with",
        "# (see manifest.json). Install: pip install -r requirements.txt",
    ]
    if "cuda" in platforms:
        lines.append(
            f"# On an NVIDIA GPU, also: pip install 'jax[cuda12]=={reqs['jax']}' (or cuda13)"
        )
    return "\n".join(lines + [f"{n}=={v}" for n, v in reqs.items()]) + "\n"


def check_platforms(platforms: Sequence[str] | None) -> tuple[str, ...] | None:
    """Validate `jax.export` platform names (None: this backend)."""
    if platforms is None:
        return None
    platforms = tuple(platforms)
    bad = [p for p in platforms if p not in export_runtime.PLATFORMS]
    if bad or not platforms or len(set(platforms)) != len(platforms):
        hint = " ('gpu' is cuda or rocm)" if "gpu" in bad else ""
        raise ValueError(
            f"platforms {list(platforms)}: need distinct names among "
            f"{list(export_runtime.PLATFORMS)}{hint}"
        )
    return platforms


def export_model(
    model: UniDepthV1,
    out: str | Path,
    shape: tuple[int, int],
    batch: int = 1,
    with_intrinsics: bool = False,
    platforms: Sequence[str] | None = None,
    checkpoint: str | None = None,
) -> Path:
    """Write an artifact for `(params, rgb uint8 (B,H,W,3)[, K (B,3,3)]) -> infer outputs`."""
    h, w = (int(v) for v in shape)
    if batch < 1 or h < 1 or w < 1:
        raise ValueError(f"need positive batch and shape, got batch={batch}, shape={shape}")
    platforms = check_platforms(platforms)
    cfg = model.config
    leaves, treedef = jax.tree_util.tree_flatten(model.params)
    flat = [np.asarray(v) for v in leaves]
    names = param_names(model.params)

    def fn(flat_params, rgb, intrinsics=None):
        params = jax.tree_util.tree_unflatten(treedef, flat_params)
        return infer_core(params, rgb, intrinsics, cfg)

    specs = [jax.ShapeDtypeStruct(v.shape, v.dtype) for v in flat]
    inputs = [("rgb", (batch, h, w, 3), np.uint8)]
    if with_intrinsics:
        inputs.append(("intrinsics", (batch, 3, 3), np.float32))
    args = [jax.ShapeDtypeStruct(s, d) for _, s, d in inputs]
    exported = jax.export.export(jax.jit(fn), platforms=platforms)(specs, *args)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "exported.bin").write_bytes(exported.serialize())
    # .npz has no bfloat16 (numpy reads it back as raw void bytes): store its bits as uint16;
    # the loader views them back by the manifest's dtype.
    stored = [v.view(np.uint16) if v.dtype == jnp.bfloat16 else v for v in flat]
    np.savez(out / "params.npz", **{f"p{i:04d}": v for i, v in enumerate(stored)})
    reqs = runtime_requirements()
    out_avals = jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals)
    manifest = {
        "format": export_runtime.FORMAT,
        "exported": "exported.bin",
        "params_file": "params.npz",
        "function": "(params, rgb[, intrinsics]) -> dict of outputs; see `outputs`",
        "inputs": [{"name": n, "shape": list(s), "dtype": np.dtype(d).name} for n, s, d in inputs],
        "input_notes": {
            "rgb": "RGB (not BGR) uint8 at the exported batch and H, W",
            "intrinsics": "pinhole K in pixels of the input image (only fx, fy, cx, cy used)",
        },
        "outputs": [
            {
                "name": k,
                "shape": list(a.shape),
                "dtype": str(a.dtype),
                "doc": OUTPUTS_DOC[k],
            }
            for k, a in out_avals.items()
        ],
        "params": [
            {"name": n, "shape": list(v.shape), "dtype": str(v.dtype)} for n, v in zip(names, flat)
        ],
        "platforms": list(exported.platforms),
        "calling_convention_version": exported.calling_convention_version,
        "jax_version": jax.__version__,
        # What run_exported.py needs (and checks before importing jax), as exported with.
        "requirements": reqs,
        "python_version": platform.python_version(),
        "network_shape": list(cfg.image_shape),
        "model_config": cfg.to_dict(),
        "checkpoint": checkpoint,
    }
    (out / "manifest.json").write_text(compact_json(manifest) + "\n")
    (out / "requirements.txt").write_text(requirements_txt(reqs, exported.platforms))
    shutil.copyfile(export_runtime.__file__, out / "run_exported.py")
    return out
