"""`unidepth-jax export`: the serialised function runs without the model code and equals infer.

Two artifacts of tiny_a at input 50x90: batch 2 with intrinsics (via the CLI) and batch 1
without (via the Python API). One subprocess loads both with the standalone loader copied
into the artifact and must never import unidepth_jax or flax.
"""

import json
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from conftest import fixture_path, rel_err

from unidepth_jax import cli, export_runtime
from unidepth_jax.export import export_model
from unidepth_jax.inference import UniDepthV1

# Same StableHLO compiled by another process: float32 tolerance, observed exactly 0 here.
EXPORT_TOL = 1e-5
K = np.array([[60.0, 0, 45], [0, 58, 25], [0, 0, 1]], np.float32)
# A second camera (fx, fy, cx, cy x 1.1): a pinhole K, as infer requires (last row 0 0 1).
K_B = np.array([[66.0, 0, 49.5], [0, 63.8, 27.5], [0, 0, 1]], np.float32)


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory, model):
    root = tmp_path_factory.mktemp("export")
    rc = cli.main(["export", "--ckpt", str(fixture_path("tiny_a")), "--shape", "50,90",
                   "--batch", "2", "--with-intrinsics", str(root / "b2K")])  # fmt: skip
    assert rc == 0
    export_model(model, root / "b1", (50, 90), batch=1)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 50, 90, 3), dtype=np.uint8)
    np.save(root / "rgb2.npy", rgb)
    np.save(root / "K2.npy", np.stack([K, K_B]))
    np.save(root / "rgb1.npy", rgb[:1])
    return root


@pytest.fixture(scope="module")
def run_standalone(artifacts):
    """Run both artifacts in a fresh interpreter through `run_exported.py` alone."""
    script = textwrap.dedent(
        f"""
        import json, sys
        sys.path.insert(0, {str(artifacts / "b2K")!r})
        import numpy as np
        import run_exported

        root = {str(artifacts)!r}
        run_exported.main([root + "/b2K", "--rgb", root + "/rgb2.npy",
                           "--intrinsics", root + "/K2.npy", "--out", root + "/out2.npz"])
        m = run_exported.load(root + "/b1")
        np.savez(root + "/out1.npz", **m(np.load(root + "/rgb1.npy")))
        bad = sorted(k for k in sys.modules if k.split(".")[0] in ("unidepth_jax", "flax"))
        print("FORBIDDEN_MODULES=" + json.dumps(bad))
        """
    )
    # unidepth_jax stays importable here; the check is that the loader never imports it.
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       cwd=artifacts, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_loader_imports_no_model_code(run_standalone):
    line = [x for x in run_standalone.splitlines() if x.startswith("FORBIDDEN_MODULES=")][0]
    assert json.loads(line.split("=", 1)[1]) == []
    assert "depth: (2, 50, 90) float32" in run_standalone  # the loader's CLI output


def test_exported_equals_infer_with_intrinsics(artifacts, run_standalone, model):
    got = dict(np.load(artifacts / "out2.npz"))
    ref = model.infer(np.load(artifacts / "rgb2.npy"), np.load(artifacts / "K2.npy"))
    assert set(got) == set(ref)
    for k in ref:
        assert got[k].shape == ref[k].shape and got[k].dtype == ref[k].dtype, k
        assert rel_err(got[k], ref[k]) <= EXPORT_TOL, k
    np.testing.assert_allclose(got["intrinsics"][1], K_B, rtol=1e-6)


def test_exported_equals_infer_without_intrinsics(artifacts, run_standalone, model):
    got = dict(np.load(artifacts / "out1.npz"))
    ref = model.infer(np.load(artifacts / "rgb1.npy"))
    for k in ref:
        assert rel_err(got[k], ref[k]) <= EXPORT_TOL, k


def test_manifest_and_files(artifacts, model):
    art = artifacts / "b2K"
    assert sorted(p.name for p in art.iterdir()) == [
        "exported.bin", "manifest.json", "params.npz", "run_exported.py"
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
    assert m["network_shape"] == [56, 70] and m["platforms"] == ["cpu"]
    with np.load(art / "params.npz") as z:
        assert len(z.files) == len(m["params"])
    src = (art / "run_exported.py").read_text()
    assert "import unidepth_jax" not in src and "from unidepth_jax" not in src
    assert "flax" not in src.replace("no flax", "")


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


def test_export_cli_usage_errors(tmp_path):
    ck = str(fixture_path("tiny_a"))
    assert cli.main(["export", "--ckpt", ck, "--shape", "50", str(tmp_path / "a")]) == 2
    assert cli.main(["export", "--ckpt", ck, "--shape", "0,9", str(tmp_path / "a")]) == 2
    assert cli.main(["export", "--ckpt", str(tmp_path), "--shape", "5,9", str(tmp_path)]) == 2
