"""`unidepth-jax export`: the artifact runs in a venv holding only its requirements.txt, = infer.

Artifacts of tiny_a at input 50x90: batch 2 with intrinsics for cpu and cuda (via the CLI),
batch 1 without (via the Python API), and a cuda-only one the CPU loader must refuse. The
minimal-venv test grows a fresh venv (no system site-packages, pip from the package
registry through pip's own cache) from nothing to the artifact's requirements.txt, runs
`run_exported.py` at each step and compares the final outputs with `model.infer`.
"""

import dataclasses
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from conftest import fixture_path, rel_err

from unidepth_jax import cli, export_runtime
from unidepth_jax.export import export_model, runtime_requirements
from unidepth_jax.inference import UniDepthV1

# Same StableHLO compiled by another process: float32 tolerance, observed exactly 0 here.
EXPORT_TOL = 1e-5
K = np.array([[60.0, 0, 45], [0, 58, 25], [0, 0, 1]], np.float32)
# Never importable in the minimal venv: the loader must not need any of the project's stack.
PROJECT_ONLY = ("unidepth_jax", "flax", "optax", "orbax", "grain", "cv2", "ml_collections")
# A second camera (fx, fy, cx, cy x 1.1): a pinhole K, as infer requires (last row 0 0 1).
K_B = np.array([[66.0, 0, 49.5], [0, 63.8, 27.5], [0, 0, 1]], np.float32)


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory, model):
    root = tmp_path_factory.mktemp("export")
    rc = cli.main(["export", "--ckpt", str(fixture_path("tiny_a")), "--shape", "50,90",
                   "--batch", "2", "--with-intrinsics", "--platforms", "cpu,cuda",
                   str(root / "b2K")])  # fmt: skip
    assert rc == 0
    export_model(model, root / "b1", (50, 90), batch=1)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 50, 90, 3), dtype=np.uint8)
    np.save(root / "rgb2.npy", rgb)
    np.save(root / "K2.npy", np.stack([K, K_B]))
    np.save(root / "rgb1.npy", rgb[:1])
    return root


def _sub(cmd, **kw):
    """Run cmd with no PYTHON* or VIRTUAL_ENV variables of this process leaking in."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON") and k != "VIRTUAL_ENV"}
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env,
                          timeout=600, **kw)  # fmt: skip


def _pip(py, *args):
    # pip's default cache dir is kept between runs, so repeated CI runs reuse the wheels.
    r = _sub([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", *args])
    assert r.returncode == 0, (
        f"pip install {args} failed (package registry reachable?):\n{r.stderr}"
    )


def test_minimal_venv_runs_artifact_equal_to_infer(artifacts, model, tmp_path):
    """From nothing to requirements.txt: the loader names what is missing, then equals infer."""
    reqs = runtime_requirements()
    venv, times = tmp_path / "venv", {}
    py = venv / "bin" / "python"
    t = time.perf_counter()
    assert _sub([sys.executable, "-m", "venv", venv]).returncode == 0
    assert "include-system-site-packages = false" in (venv / "pyvenv.cfg").read_text()
    times["venv"] = time.perf_counter() - t
    cli_b1 = [py, artifacts / "b1" / "run_exported.py", artifacts / "b1",
              "--rgb", artifacts / "rgb1.npy", "--out", tmp_path / "never.npz"]  # fmt: skip

    # 1. Bare venv: no jax, no numpy. One pip line with every pinned requirement.
    r = _sub(cli_b1)
    line = "pip install " + " ".join(f"{n}=={v}" for n, v in reqs.items())
    assert r.returncode == 2 and r.stderr.splitlines()[-1] == "  " + line, r.stderr
    assert "Traceback" not in r.stderr

    # 2. Everything but flatbuffers (= `pip install jax numpy`, what the README once promised).
    no_fb = tmp_path / "no_flatbuffers.txt"
    text = (artifacts / "b2K" / "requirements.txt").read_text()
    no_fb.write_text("".join(x for x in text.splitlines(True) if not x.startswith("flatbuffers")))
    t = time.perf_counter()
    _pip(py, "-r", no_fb)
    times["pip_jax_numpy"] = time.perf_counter() - t
    r = _sub(cli_b1)
    print("\nrun_exported.py without flatbuffers, stderr:\n" + r.stderr)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("run_exported.py: error: this artifact needs flatbuffers, not")
    assert r.stderr.splitlines()[-1] == f"  pip install flatbuffers=={reqs['flatbuffers']}"
    assert "Traceback" not in r.stderr and not (tmp_path / "never.npz").exists()

    # 3. The artifact's own requirements.txt: the README command, then the Python API.
    t = time.perf_counter()
    _pip(py, "-r", artifacts / "b2K" / "requirements.txt")
    times["pip_flatbuffers"] = time.perf_counter() - t
    t = time.perf_counter()
    r = _sub([py, artifacts / "b2K" / "run_exported.py", artifacts / "b2K",
              "--rgb", artifacts / "rgb2.npy", "--intrinsics", artifacts / "K2.npy",
              "--out", tmp_path / "out2.npz"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "depth: (2, 50, 90) float32" in r.stdout  # the loader's CLI output
    script = textwrap.dedent(
        f"""
        import importlib.metadata, importlib.util, json, sys
        sys.path.insert(0, {str(artifacts / "b1")!r})
        import numpy as np
        import run_exported

        m = run_exported.load({str(artifacts / "b1")!r})
        np.savez({str(tmp_path / "out1.npz")!r}, **m(np.load({str(artifacts / "rgb1.npy")!r})))
        print(json.dumps({{
            "dists": sorted(d.metadata["Name"].lower() for d in importlib.metadata.distributions()),
            "importable": [k for k in {PROJECT_ONLY!r} if importlib.util.find_spec(k)],
            "prefix": sys.prefix,
        }}))
        """
    )
    r = _sub([py, "-c", script], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    times["run_both"] = time.perf_counter() - t
    env = json.loads(r.stdout.splitlines()[-1])
    assert env["importable"] == [] and env["prefix"] == str(venv), env
    assert set(reqs) <= set(env["dists"]) and "unidepth-jax" not in env["dists"], env
    print(f"minimal venv: {env['dists']}; seconds: { {k: round(v, 1) for k, v in times.items()} }")

    for out, ref in [
        (tmp_path / "out2.npz", model.infer(np.load(artifacts / "rgb2.npy"),
                                            np.load(artifacts / "K2.npy"))),
        (tmp_path / "out1.npz", model.infer(np.load(artifacts / "rgb1.npy"))),
    ]:  # fmt: skip
        got = dict(np.load(out))
        assert set(got) == set(ref)
        for k in ref:
            assert got[k].shape == ref[k].shape and got[k].dtype == ref[k].dtype, k
            err = rel_err(got[k], ref[k])
            print(f"{out.name} {k}: max rel. error vs infer {err:.1e}")
            assert err <= EXPORT_TOL, (out.name, k, err)
    np.testing.assert_allclose(np.load(tmp_path / "out2.npz")["intrinsics"][1], K_B, rtol=1e-6)


def test_manifest_and_files(artifacts, model):
    art = artifacts / "b2K"
    assert sorted(p.name for p in art.iterdir()) == [
        "exported.bin", "manifest.json", "params.npz", "requirements.txt", "run_exported.py"
    ]  # fmt: skip
    m = json.loads((art / "manifest.json").read_text())
    assert m["format"] == export_runtime.FORMAT
    assert m["inputs"] == [
        {"name": "rgb", "shape": [2, 50, 90, 3], "dtype": "uint8"},
        {"name": "intrinsics", "shape": [2, 3, 3], "dtype": "float32"},
    ]
    outs = {o["name"]: o for o in m["outputs"]}
    assert outs["depth"]["shape"] == [2, 50, 90] and outs["points"]["shape"] == [2, 50, 90, 3]
    assert set(outs) == {"depth", "points", "intrinsics", "intrinsics_pred", "rays"}
    n = sum(int(np.prod(p["shape"])) for p in m["params"])
    assert n == sum(int(np.prod(v.shape)) for v in jax.tree_util.tree_leaves(model.params))
    assert m["network_shape"] == [56, 70] and m["platforms"] == ["cpu", "cuda"]
    assert json.loads((artifacts / "b1" / "manifest.json").read_text())["platforms"] == ["cpu"]
    # Requirements: the four the loader imports, at the versions installed here, in both files.
    want = {n: importlib.metadata.version(n) for n in ("jax", "jaxlib", "numpy", "flatbuffers")}
    assert m["requirements"] == want
    lines = (art / "requirements.txt").read_text().splitlines()
    assert [x for x in lines if not x.startswith("#")] == [f"{n}=={v}" for n, v in want.items()]
    assert any("jax[cuda12]" in x for x in lines)  # cuda among the platforms: say how
    with np.load(art / "params.npz") as z:
        assert len(z.files) == len(m["params"])
    src = (art / "run_exported.py").read_text()
    assert "import unidepth_jax" not in src and "from unidepth_jax" not in src
    assert "flax" not in src.replace("no flax", "")


def test_loader_refuses_other_platform(model, tmp_path, capsys):
    """A cuda-only export on this CPU: a clear error before any compile, also from the CLI."""
    art = export_model(model, tmp_path / "cuda", (50, 90), batch=1, platforms=("cuda",))
    assert json.loads((art / "manifest.json").read_text())["platforms"] == ["cuda"]
    msg = r"exported for platforms \['cuda'\], but jax here runs on 'cpu'.*jax\[cuda12\]"
    with pytest.raises(export_runtime.ArtifactError, match=msg):
        export_runtime.load(art)
    np.save(tmp_path / "rgb.npy", np.zeros((1, 50, 90, 3), np.uint8))
    rc = export_runtime.main([str(art), "--rgb", str(tmp_path / "rgb.npy"),
                              "--out", str(tmp_path / "o.npz")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "run_exported.py: error:" in err and "--platforms cuda,cpu" in err, err


def test_loader_warns_on_other_versions(artifacts, tmp_path):
    """Installed versions other than the exported ones: a warning with the pinning pip line."""
    art = tmp_path / "art"
    shutil.copytree(artifacts / "b1", art)
    m = json.loads((art / "manifest.json").read_text())
    m["requirements"]["jax"] = "0.0.1"
    (art / "manifest.json").write_text(json.dumps(m))
    with pytest.warns(UserWarning, match=r"jax 0\.\d+.*pip install jax==0\.0\.1$"):
        export_runtime.load(art)
    m["requirements"]["no-such-dist"] = "1.0"
    (art / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(export_runtime.MissingRequirements, match=r"pip install no-such-dist==1\.0"):
        export_runtime.load(art)


def test_loader_checks_inputs_and_params(artifacts, tmp_path):
    m = export_runtime.load(artifacts / "b2K")  # deserialises; compiles only when called
    rgb = np.zeros((2, 50, 90, 3), np.uint8)
    with pytest.raises(ValueError, match="takes inputs"):
        m(rgb)  # K missing
    with pytest.raises(ValueError, match=r"shape \(2, 50, 90, 3\)"):
        m(rgb[:1], K[None])
    with pytest.raises(ValueError, match="must be uint8"):
        m(rgb.astype(np.float32), np.stack([K, K]))
    with np.load(artifacts / "b2K" / "params.npz") as z:
        bad = {k: z[k] for k in z.files}
    bad["p0000"] = np.zeros((1, 2), np.float32)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="p0000"):
        export_runtime.load(artifacts / "b2K", params_file=tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="no manifest.json"):
        export_runtime.load(tmp_path)


def test_export_cli_usage_errors(tmp_path, capsys):
    ck = str(fixture_path("tiny_a"))
    assert cli.main(["export", "--ckpt", ck, "--shape", "50", str(tmp_path / "a")]) == 2
    assert cli.main(["export", "--ckpt", ck, "--shape", "0,9", str(tmp_path / "a")]) == 2
    assert cli.main(["export", "--ckpt", str(tmp_path), "--shape", "5,9", str(tmp_path)]) == 2
    capsys.readouterr()
    args = ["export", "--ckpt", ck, "--shape", "5,9", "--platforms", "cpu,gpu", str(tmp_path)]
    assert cli.main(args) == 2
    assert "'gpu' is cuda or rocm" in capsys.readouterr().err


def test_bf16_mode_artifact_equal_to_infer(model, tmp_path):
    """A bf16-mode model stores bf16 weights; .npz has no bf16, the artifact round-trips them."""
    low = UniDepthV1(dataclasses.replace(model.config, matmul_dtype="bfloat16"), model.params)
    art = export_model(low, tmp_path / "bf16", (50, 90), batch=1)
    specs = json.loads((art / "manifest.json").read_text())["params"]
    assert "bfloat16" in {s["dtype"] for s in specs}
    rgb = np.random.default_rng(1).integers(0, 256, (1, 50, 90, 3), dtype=np.uint8)
    got, want = export_runtime.load(art)(rgb), low.infer(rgb)
    for name in want:
        assert rel_err(np.asarray(got[name]), want[name]) < 1e-6, name
