"""Multi-host training for real: 2 processes on 127.0.0.1 (jax.distributed, 2 CPU devices
each, one global 4-device mesh) train the tiny config, and survive faults.

One test, in phases that build on each other (each phase is a set of real processes running
tests/_multihost_worker.py through `train_and_evaluate`):

A. 2 processes train 12 steps from scratch, checkpointing every 4 steps and recording a
   digest of the state after every step: the reference. Each process reads its own Grain
   shard; together they read each global batch exactly once.
B. 1 process (4 devices) restores A's step-4 checkpoint (written by 2 processes): the same
   params, bitwise; it saves it again as a single-process checkpoint.
C. 2 processes resume from B's single-process checkpoint (checkpointing every 2 steps); one
   is killed with kill -9 after a few steps (then the other).
D. Both restart and resume; SIGTERM to one host makes both checkpoint the same step and
   exit 0. Every checkpoint C and D wrote equals A's state of the same step bitwise (params
   and EMA, by digest), so the single -> multi-process restore, the kill -9 resume and the
   preemption checkpoint are all exact.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from _multihost_worker import digest

from unidepth_jax import checkpoints

ROOT = Path(__file__).parent.parent
WORKER = Path(__file__).parent / "_multihost_worker.py"
STEPS = 12


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["PYTHONPATH"] = f"{ROOT}{os.pathsep}{e.get('PYTHONPATH', '')}"
    e["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache_multihost"))
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    e["PYTHONUNBUFFERED"] = "1"
    return e


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(env, tmp, tag, workdir, n=2, checkpoint_every=2, digests=False):
    """Start the n processes of one run; their output goes to tmp/<tag>_<i>.log."""
    port = _free_port()
    procs = []
    for i in range(n):
        log = (tmp / f"{tag}_{i}.log").open("w")
        cmd = [sys.executable, str(WORKER), "train", str(workdir), f"--num_processes={n}"]
        cmd += [f"--process_id={i}", f"--coordinator=127.0.0.1:{port}"]
        cmd += [f"--record={tmp / f'{tag}_{i}.jsonl'}", f"--checkpoint_every={checkpoint_every}"]
        cmd += [f"--digests={tmp / f'{tag}_digests.jsonl'}"] if digests else []
        procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
    return procs


def _wait(procs, timeout):
    deadline = time.time() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.time(), 1))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    return [p.returncode for p in procs]


def _tail(tmp, tag, n=2):
    return "\n".join((tmp / f"{tag}_{i}.log").read_text()[-2500:] for i in range(n))


def _records(tmp, tag, i):
    path = tmp / f"{tag}_{i}.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _logged_steps(workdir):
    path = workdir / "metrics.jsonl"
    return [json.loads(x)["step"] for x in path.read_text().splitlines()] if path.exists() else []


def _state(workdir, step):
    return [
        [
            np.asarray(x)
            for x in jax.tree.leaves(checkpoints.load_workdir(workdir, ema=e, step=step)[1])
        ]
        for e in (False, True)
    ]


def _assert_state_is(workdir, step, want):
    """The checkpoint of `step` in `workdir` holds the state `want` (a digests row)."""
    params, ema = _state(workdir, step)
    assert (digest(params), digest(ema)) == (want["params"], want["ema"]), f"step {step}"


@pytest.mark.slow
@pytest.mark.longest
def test_two_hosts_train_restore_kill_and_preempt(tmp_path, env):
    t0 = time.time()
    timings = {}
    # --- A: reference run on 2 hosts -------------------------------------------------------
    wa = tmp_path / "A"
    procs = _launch(env, tmp_path, "A", wa, checkpoint_every=4, digests=True)
    assert _wait(procs, 900) == [0, 0], _tail(tmp_path, "A")
    assert checkpoints.complete_steps(wa) == [4, 8, STEPS]
    for step in (4, STEPS):  # every host wrote its part of each checkpoint
        files = sorted(p.name for p in (wa / "checkpoints" / str(step) / "data").glob("*.json"))
        assert files == ["process_0-of-2.json", "process_1-of-2.json"], files
    # The reference states, step by step (checkpointing each step was most of A's time).
    ref = [json.loads(x) for x in (tmp_path / "A_digests.jsonl").read_text().splitlines()]
    assert [r["step"] for r in ref] == list(range(1, STEPS + 1))
    ref = {r["step"]: r for r in ref}
    state4 = _state(wa, 4)  # the live state's digests are its checkpoint's
    assert (digest(state4[0]), digest(state4[1])) == (ref[4]["params"], ref[4]["ema"])
    timings["A"] = time.time() - t0

    # Each host read its own shard; together, every global batch exactly once.
    from test_train import tiny_config

    from unidepth_jax.data import pipeline

    c = tiny_config()
    for entry in c.data.datasets:
        entry["num_samples"] = 8
    it = pipeline.make_train_iterator(c.data, 0, 1)
    r0, r1 = _records(tmp_path, "A", 0), _records(tmp_path, "A", 1)
    assert [r["step"] for r in r0] == [r["step"] for r in r1] == list(range(STEPS))
    epoch = []
    for a, b in zip(r0, r1, strict=True):
        g = next(it)
        assert a["rejected"] == b["rejected"] == 0
        want = [[int(d), int(i)] for d, i in zip(g["dataset"][::2], g["sample_index"][::2])]
        assert a["samples"] + b["samples"] == want, a["step"]  # process 0 first, as the mesh
        assert not {tuple(x) for x in a["samples"]} & {tuple(x) for x in b["samples"]}
        epoch += a["samples"] + b["samples"]
        if len(epoch) == 16:  # 2 datasets x 8 samples: each sample once per epoch
            assert len({tuple(x) for x in epoch}) == 16, epoch
            epoch = []

    # --- B: the 2-host checkpoint restores on 1 host (4 devices); saved back from there ---
    t = time.time()
    w1 = tmp_path / "W1"
    dump = tmp_path / "restored.npz"
    r = subprocess.run(
        [sys.executable, str(WORKER), "convert", str(wa), str(w1), "--step=4", f"--dump={dump}"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    restored = np.load(dump)
    for k, want in enumerate(state4[0]):
        np.testing.assert_array_equal(restored[f"arr_{k}"], want)
    assert [p.name for p in (w1 / "checkpoints" / "4" / "data").glob("*.json")] == [
        "process_0-of-1.json"
    ]
    timings["B"] = time.time() - t

    # --- C: 2 hosts resume from the 1-host checkpoint; kill -9 one of them -----------------
    t = time.time()
    procs = _launch(env, tmp_path, "C", w1)
    deadline = time.time() + 600
    while time.time() < deadline and all(p.poll() is None for p in procs):
        if max(checkpoints.complete_steps(w1)) >= 6:
            break
        time.sleep(0.05)
    assert all(p.poll() is None for p in procs), _tail(tmp_path, "C")
    os.kill(procs[1].pid, signal.SIGKILL)
    procs[1].wait()
    # Its peer would abort by itself after distributed.heartbeat_timeout_s (600 s here, sized
    # for a busy CI machine); kill it too rather than wait: the restart is what is tested.
    os.kill(procs[0].pid, signal.SIGKILL)
    procs[0].wait()
    done_c = checkpoints.complete_steps(w1)
    assert max(done_c) < STEPS, done_c
    timings["C"] = time.time() - t

    # --- D: restart both; SIGTERM to one host -> all checkpoint the same step and exit 0 ---
    t = time.time()
    resumed_at = max(done_c)
    # Only D's own lines count: C may have logged steps past its last checkpoint before its
    # kill, and a SIGTERM sent before D trains kills that host outright and leaves its peer
    # waiting (seen once on a loaded CI machine).
    logged_before = len(_logged_steps(w1))
    procs = _launch(env, tmp_path, "D", w1)
    deadline = time.time() + 600
    while time.time() < deadline and all(p.poll() is None for p in procs):
        if any(s > resumed_at for s in _logged_steps(w1)[logged_before:]):
            break
        time.sleep(0.02)
    assert all(p.poll() is None for p in procs), _tail(tmp_path, "D")
    procs[1].send_signal(signal.SIGTERM)
    assert _wait(procs, 300) == [0, 0], _tail(tmp_path, "D")
    stops = set()
    for i in range(2):
        lines = [x for x in (tmp_path / f"D_{i}.log").read_text().splitlines() if "preempted" in x]
        assert len(lines) == 1, _tail(tmp_path, "D")
        stops.add(int(lines[0].split("preempted at step ")[1].split(";")[0]))
    assert len(stops) == 1, stops  # the same step on both hosts
    stop = stops.pop()
    assert resumed_at < stop < STEPS, (resumed_at, stop)
    assert max(checkpoints.complete_steps(w1)) == stop
    # D read the same shards as A from where it resumed.
    for i in range(2):
        a = {r["step"]: r["samples"] for r in _records(tmp_path, "A", i)}
        for r in _records(tmp_path, "D", i):
            assert r["samples"] == a[r["step"]], (i, r["step"])
    timings["D"] = time.time() - t

    # Every checkpoint written by C and D (1-host restore, kill -9 resume, preemption) holds
    # the reference's state of the same step.
    written = [s for s in checkpoints.complete_steps(w1) if s > 4]
    assert written[0] == 6 and written[-1] == stop
    for s in written:
        _assert_state_is(w1, s, ref[s])
    print(
        f"\nmulti-host: killed after checkpoint {resumed_at}, SIGTERM stop at step {stop}, "
        f"bitwise checkpoints {written[0]}..{written[-1]}; phase times "
        + ", ".join(f"{k} {v:.0f}s" for k, v in timings.items())
        + f"; total {time.time() - t0:.0f}s"
    )
