"""Time and peak RSS of converting a full-size checkpoint (random values, manifest shapes).

    python benchmarks/convert_memory.py                       # ViT-L (config_v1_vitl14)
    python benchmarks/convert_memory.py --manifest config_v1_cnvnxtl
    python benchmarks/convert_memory.py --manifest dinov2_vitl14_pretrain   # training init
    python benchmarks/convert_memory.py --workdir /tmp/me/bench --keep

Writes an official folder (config.json + model.safetensors of random float32 values with the
manifest's keys and shapes; for a DINOv2 manifest a bare .safetensors converted with
--config configs/vit_?.py), then runs, each in its own subprocess so its peak RSS is its own:
the CLI conversion to an Orbax folder, `checkpoints.load` of that folder, and the CLI export
back to torch; finally checks the export equals the source bit for bit, tensor by tensor.

Measured on the 2-core dev machine (peak RSS includes ~0.2 GB of Python + jax): ViT-L
(1.39 GB) converts in 17 s at 2.8 GB peak, restores in 6 s at 2.3 GB, exports in 12 s;
the DINOv2 ViT-L backbone (decoder init compile included) converts in 26 s at 3.2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = ROOT / "tests" / "fixtures" / "manifests"


class RandomTensor:
    """Lazy random float32 tensor (seeded by its index), made only when written."""

    def __init__(self, index: int, shape: tuple[int, ...]):
        self.index, self.shape, self.dtype = index, shape, np.dtype(np.float32)

    def __getitem__(self, _):
        rng = np.random.default_rng(self.index)
        return rng.standard_normal(self.shape, dtype=np.float32) * np.float32(0.02)


def run(label: str, cmd: list[str], weights_bytes: int, env: dict) -> dict:
    """Run `cmd`; return wall seconds and the child's own peak RSS."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _, status, usage = os.wait4(proc.pid, 0)
    secs = time.perf_counter() - t0
    out = proc.stdout.read().decode()
    proc.stdout.close()
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"{label} failed:\n{out}")
    rss = usage.ru_maxrss * 1024  # Linux reports KiB
    last = [line for line in out.splitlines() if line.strip()][-1:] or [""]
    return {
        "step": label,
        "seconds": secs,
        "peak_rss_gb": rss / 1e9,
        "x_weights": rss / weights_bytes,
        "said": last[0][:110],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--manifest", default="config_v1_vitl14")
    p.add_argument("--workdir", default=None, help="default: a fresh temporary folder")
    p.add_argument("--keep", action="store_true", help="keep the workdir")
    args = p.parse_args()

    sys.path.insert(0, str(ROOT))
    from unidepth_jax import formats

    m = json.loads((MANIFESTS / f"{args.manifest}.json").read_text())
    work = Path(args.workdir or tempfile.mkdtemp(prefix="convert_bench_"))
    src, out, back = work / "src", work / "orbax", work / "back.safetensors"
    for path in (src, out):
        shutil.rmtree(path, ignore_errors=True)
    back.unlink(missing_ok=True)
    src.mkdir(parents=True)
    dino = args.manifest.startswith("dinov2_")
    if dino:  # a bare backbone file; our config for the matching ViT
        weights_file = src / f"{args.manifest}.safetensors"
        convert_args = ["--config", str(ROOT / "configs" / f"vit_{args.manifest[10]}.py")]
    else:
        weights_file, convert_args = src / "model.safetensors", []
        (src / "config.json").write_text(json.dumps(m["config"]))
    tensors = {e["key"]: RandomTensor(i, tuple(e["shape"])) for i, e in enumerate(m["state_dict"])}
    t0 = time.perf_counter()
    formats.write_safetensors(weights_file, tensors)
    weights = weights_file.stat().st_size
    n = sum(int(np.prod(t.shape)) for t in tensors.values())
    print(
        f"{args.manifest}: {len(tensors)} tensors, {n:,} float32 "
        f"values = {weights / 1e9:.2f} GB written in {time.perf_counter() - t0:.1f} s"
    )

    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    py = sys.executable
    load_snippet = (
        "import sys, jax; from unidepth_jax import checkpoints; "
        "cfg, p = checkpoints.load(sys.argv[1]); "
        "print('restored', sum(x.size for x in jax.tree_util.tree_leaves(p)), 'params')"
    )
    steps = [
        ("python + jax + unidepth_jax imported", [py, "-c", "import unidepth_jax.convert"]),
        (
            "convert official -> Orbax (CLI)",
            [py, "-m", "unidepth_jax.convert", str(weights_file if dino else src), str(out)]
            + convert_args
            + ["--no-progress"],
        ),
        ("restore Orbax (checkpoints.load)", [py, "-c", load_snippet, str(out)]),
        (
            "export Orbax -> torch (CLI)",
            [py, "-m", "unidepth_jax.convert", "--to-torch", str(back), str(out), "--no-progress"],
        ),
    ]
    rows = [run(label, cmd, weights, env) for label, cmd in steps]

    t0 = time.perf_counter()
    a, b = (
        formats.read_safetensors(weights_file),
        formats.read_safetensors(back),
    )
    prefix = "pixel_encoder." if dino else ""  # the export adds the fresh decoder
    added = {"pixel_encoder.register_tokens"} if dino else set()  # zeros, as officially
    assert {k for k in b if k.startswith(prefix)} == {prefix + k for k in a} | added
    for k in a:
        x, y = a[k][...], b[prefix + k][...]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k
    print(
        f"export == source, bitwise, all {len(a)} source tensors ({time.perf_counter() - t0:.1f} s)"
    )

    print(f"\n{'step':40s} {'s':>7s} {'peak RSS':>9s} {'x weights':>9s}")
    for r in rows:
        print(
            f"{r['step']:40s} {r['seconds']:7.1f} {r['peak_rss_gb']:7.2f}GB {r['x_weights']:9.2f}"
        )
    print(f"(weights: {weights / 1e9:.2f} GB float32; {os.cpu_count()} CPUs)")
    for r in rows[1:]:
        print(f"  {r['step']}: {r['said']}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work}")


if __name__ == "__main__":
    main()
