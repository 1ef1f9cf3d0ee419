"""One process of a multi-host test run (tests/test_multihost.py); not a test itself.

    python tests/_multihost_worker.py train WORKDIR --num_processes=2 --process_id=0 \
        --coordinator=127.0.0.1:PORT --record=FILE [--digests=FILE]
    python tests/_multihost_worker.py convert SRC_WORKDIR DST_WORKDIR --step=4 --dump=FILE

`train`: the tiny config (12 steps, small datasets, checkpoints every `--checkpoint_every`) via
`train_and_evaluate`, with jax.distributed on loopback when num_processes > 1; each host
appends the (dataset, sample index) of every sample it reads to `--record`, and process 0
the `digest` of the params and EMA params after every step to `--digests`.
`convert` (one process): restore SRC's checkpoint `--step` exactly as the trainer does (onto
this process's mesh), write its params to `--dump` (npz), and save it as DST's checkpoint.
4 CPU devices in all, split evenly over the processes: 2 per host keeps a host's local
batch split over more than one local device, as on a real pod, while the cross-process
collectives (Gloo, one rank per device) stay few; with 8 devices a step took ~20 s.
"""

import argparse
import json
import os
import sys
from pathlib import Path

TOTAL_DEVICES = 4
TOTAL_STEPS = 12


def experiment(args: argparse.Namespace):
    """The tiny config as these tests run it, on a shallower network.

    Compile time is much of this test (see `share_compiles`); one ViT block and one
    camera-level block fewer cut it, and the multi-host mechanics under test do not depend
    on depth.
    """
    from test_train import tiny_config

    c = tiny_config()
    c.model.encoder.depth = 4
    c.model.encoder.output_idx = (1, 2, 3, 4)
    c.model.decoder.depths = (1, 1, 1)
    c.total_steps = TOTAL_STEPS
    c.log_every = 1
    c.eval_every = 0
    c.checkpoint_every = args.checkpoint_every
    c.keep_checkpoints = 100
    for entry in c.data.datasets:
        entry["num_samples"] = 8  # 16 samples in all: one epoch = 4 steps of 4 samples
    if args.num_processes > 1:
        c.distributed = dict(
            enabled=True,
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
            # Long: on a 2-core CI machine, two processes compiling the train step beside
            # another test starved the coordination service for over a minute and it declared
            # both hosts dead (60 s). Nothing here waits for a timeout: the test kills peers.
            heartbeat_timeout_s=600,
        )
    return c


def share_compiles() -> None:
    """Let process 1 use process 0's compiled programs instead of compiling them itself.

    JAX writes its persistent cache from process 0 only, and on CPU its cache key hashes
    the local topology, which differs per process: every launch compiled the train step
    again in process 1 (~40 s of this test's 2 cores per launch). Keying on the global
    device kinds (JAX's own fallback for backends without a topology) makes the keys agree,
    so later launches load both processes' programs from the cache, and
    `jax_share_binary_between_hosts` hands process 0's fresh compiles of the first launch to
    its peer (two compiles side by side on 2 cores: 80 s, one shared: 53 s). Both processes
    run the same SPMD program, each on its own local devices.
    """
    import jax
    from jax._src import cache_key

    cache_key._hash_accelerator_config = lambda h, devices: cache_key._hash_devices(h, devices)
    jax.config.update("jax_share_binary_between_hosts", True)


def digest(leaves) -> str:
    """sha256 over the dtype, shape and bytes of each array, in order."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for x in leaves:
        x = np.ascontiguousarray(x)
        h.update(f"{x.dtype.str}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def train(args: argparse.Namespace) -> None:
    import jax
    import numpy as np

    from unidepth_jax.train.trainer import train_and_evaluate

    if args.num_processes > 1:
        share_compiles()

    record = Path(args.record) if args.record else None

    def on_batch(step, local):
        if record is None:
            return
        two = slice(None, None, 2)  # two views per sample
        row = {
            "step": int(step),
            "samples": [
                [int(d), int(i)]
                for d, i in zip(local["dataset"][two], local["sample_index"][two], strict=True)
            ],
            "rejected": int(local["num_rejected"].sum()),
        }
        with record.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def local(x):
        shard = x.addressable_shards[0].data
        if shard.shape != x.shape:
            raise ValueError(f"--digests needs replicated params (data mesh); got {x.sharding}")
        return np.asarray(shard)

    def on_step(step, state):
        if not args.digests or jax.process_index() != 0:  # after jax.distributed starts
            return
        row = {"step": int(step)}
        for name, tree in (("params", state.params), ("ema", state.ema_params)):
            row[name] = digest(local(x) for x in jax.tree.leaves(tree))
        with Path(args.digests).open("a") as f:
            f.write(json.dumps(row) + "\n")

    train_and_evaluate(experiment(args), args.workdir, on_batch=on_batch, on_step=on_step)


def convert(args: argparse.Namespace) -> None:
    import jax
    import numpy as np

    from unidepth_jax.data import pipeline
    from unidepth_jax.train import checkpoint as ckpt
    from unidepth_jax.train import sharding
    from unidepth_jax.train.trainer import state_spec

    c = experiment(args)
    mesh = sharding.make_mesh(c.mesh)
    _, abstract_state, shardings = state_spec(c, mesh)
    data_iter = pipeline.make_train_iterator(c.data)
    src = ckpt.make_manager(args.workdir, keep=100, async_save=False)
    target = ckpt.abstract(abstract_state, shardings)
    state, step = ckpt.restore(src, target, data_iter, step=args.step)
    src.close()
    leaves = jax.tree.leaves(jax.device_get(state.params))
    np.savez(args.dump, *[np.asarray(x) for x in leaves])
    Path(args.dst).mkdir(parents=True)
    ckpt.write_config(args.dst, c)
    dst = ckpt.make_manager(args.dst, keep=100, async_save=False)
    ckpt.save(dst, step, state, data_iter, force=True)
    dst.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("train", "convert"))
    ap.add_argument("workdir")
    ap.add_argument("dst", nargs="?")
    ap.add_argument("--num_processes", type=int, default=1)
    ap.add_argument("--process_id", type=int, default=0)
    ap.add_argument("--coordinator", default="")
    ap.add_argument("--record", default="")
    ap.add_argument("--digests", default="")
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--dump", default="")
    ap.add_argument("--checkpoint_every", type=int, default=1)
    args = ap.parse_args()
    devices = TOTAL_DEVICES // args.num_processes
    os.environ["XLA_FLAGS"] = (
        f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
    )
    sys.path.insert(0, str(Path(__file__).parent))
    train(args) if args.mode == "train" else convert(args)


if __name__ == "__main__":
    main()
