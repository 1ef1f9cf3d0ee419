"""Peak RSS of `UniDepthV1.from_pretrained(WORKDIR)` on a training workdir.

    python benchmarks/workdir_memory.py                  # ViT-S (configs/vit_s.py)
    python benchmarks/workdir_memory.py --config tiny --keep
    python benchmarks/workdir_memory.py --code /tmp/old  # load with another checkout's code

Builds a real workdir the way the trainer does (config.json, then a TrainState of random
params, the optimizer state and the EMA copy saved through `unidepth_jax.train.checkpoint`'s
manager), then loads it in a fresh subprocess that prints its peak RSS above the peak after
its imports (Linux: read from /proc/self/status). `--code ROOT` puts another checkout first
on the child's path (the workdir format is the same), to compare the loader before and after
a change on one workdir.

Measured on the 2-core dev machine (ViT-S: 62.1 M params = 0.248 GB float32; the TrainState
with Adam's two moments and the EMA copy is 0.99 GB): restoring the whole TrainState and
keeping the EMA params peaked at 1.33-1.34 GB above imports (3 runs), with a warning about a
missing `_CHECKPOINT_METADATA`; restoring only the `ema_params` subtree peaks at 0.47-0.51 GB
(3 runs), silently: the restored host copy plus its device copy, made one leaf at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The child: peak RSS after its imports, then after the load (`block_until_ready` so nothing
# is left lazy). VmHWM, not getrusage's ru_maxrss: Linux carries the parent's peak into a
# forked child's ru_maxrss, and the parent has just held the whole TrainState.
LOAD = """
import json, sys
import jax
from unidepth_jax.inference import UniDepthV1

def peak_rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024

base = peak_rss()
model = UniDepthV1.from_pretrained(sys.argv[1], compile_cache="off")
jax.block_until_ready(model.params)
leaves = jax.tree.leaves(model.params)
print(json.dumps({"base": base, "peak": peak_rss(), "params": sum(x.nbytes for x in leaves),
                  "module": sys.modules["unidepth_jax"].__file__}))
"""


def build(workdir: Path, config: str) -> int:
    """Write a one-checkpoint training workdir for `configs/<config>.py`; return state bytes."""
    import jax
    from _common import random_params

    from unidepth_jax.config import ModelConfig, load_experiment
    from unidepth_jax.train import checkpoint as ckpt
    from unidepth_jax.train import optim
    from unidepth_jax.train.step import init_state

    experiment = load_experiment(config)
    cfg = ModelConfig.from_dict(experiment.model)
    params = random_params(cfg)
    tx = optim.make_optimizer(experiment.optimizer, params, int(experiment.total_steps))
    state = jax.jit(lambda p: init_state(p, tx, jax.random.PRNGKey(0)))(params)
    ckpt.write_config(workdir, experiment)
    mgr = ckpt.make_manager(workdir, keep=1, async_save=False)
    ckpt.save(mgr, 1, state, None, force=True)
    mgr.close()
    return sum(x.nbytes for x in jax.tree.leaves(state))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="vit_s", help="a configs/ name")
    p.add_argument("--workdir", default=None, help="default: a fresh temporary folder")
    p.add_argument("--keep", action="store_true", help="keep the workdir")
    p.add_argument("--reuse", action="store_true", help="load an existing --workdir as is")
    p.add_argument("--code", default=str(ROOT), help="checkout whose unidepth_jax loads it")
    args = p.parse_args()

    sys.path.insert(0, str(ROOT))
    work = Path(args.workdir or tempfile.mkdtemp(prefix="workdir_bench_"))
    if not args.reuse:
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        state_bytes = build(work, args.config)
        print(f"{args.config}: TrainState {state_bytes / 1e9:.3f} GB written to {work}")
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join([str(Path(args.code)), os.environ.get("PYTHONPATH", "")]),
    }
    # In the code's folder: `python -c` puts the working directory first on sys.path.
    r = subprocess.run(
        [sys.executable, "-c", LOAD, str(work.absolute())],
        env=env,
        cwd=args.code,
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        sys.exit(f"loading failed:\n{r.stderr[-3000:]}")
    m = json.loads(r.stdout.strip().splitlines()[-1])
    warnings = [line for line in r.stderr.splitlines() if "WARNING" in line or "Warning" in line]
    print(f"code: {Path(m['module']).parent}")
    print(f"params returned:           {m['params'] / 1e9:.3f} GB")
    print(f"peak RSS after imports:    {m['base'] / 1e9:.3f} GB")
    print(f"peak RSS above imports:    {(m['peak'] - m['base']) / 1e9:.3f} GB")
    print(f"warnings on stderr:        {len(warnings)}")
    for line in warnings[:5]:
        print(f"  {line[:160]}")
    if not args.keep and not args.reuse:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work}")


if __name__ == "__main__":
    main()
