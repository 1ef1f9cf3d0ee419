"""`unidepth-jax predict`: mixed folders, formats, failures, units, intrinsics, PLY, accuracy.

Compiles dominate: the CLI runs once in a subprocess on a mixed folder (two device signatures:
batch 2 at the network shape, with and without K); in-process checks add three more compiles
(`infer` at two original sizes, the batched predictor once).
"""

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import fixture_path, rel_err

from unidepth_jax import cli, pixels
from unidepth_jax import predict as P
from unidepth_jax.inference import UniDepthV1

ROOT = Path(__file__).resolve().parent.parent
K_GRAY = [[70.0, 0.0, 31.0], [0.0, 66.0, 29.5], [0.0, 0.0, 1.0]]
K_OTHER = [52.0, 50.0, 27.0, 29.0]  # fx, fy, cx, cy
# Accuracy of the network-shape batch path against `infer` at the original size (both
# float32). Observed on tiny_a: <= 4e-6 (depth and points).
BUCKET_TOL = 1e-4


def exif_app1(orientation: int) -> bytes:
    """A minimal JPEG APP1 EXIF segment with one Orientation tag (big-endian TIFF)."""
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + entry + b"\0" * 4
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def scene(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth uint8 BGR test picture (gradients and a disc), different per seed."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    a, b, c = rng.uniform(0.5, 3.0, 3)
    img = np.stack([np.sin(a * x + b * y), np.cos(b * x - c * y), x * y], -1)
    img[(x - 0.5) ** 2 + (y - 0.4) ** 2 < 0.05] = (1.0, -0.5, 0.2)
    return np.clip((img + 1) * 127.5, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A folder of mixed sizes and formats (and two broken files) plus one same-stem file."""
    root = tmp_path_factory.mktemp("predict_in")
    imgs, other = root / "imgs", root / "other"
    imgs.mkdir()
    other.mkdir()
    cv2.imwrite(str(imgs / "wide.png"), scene(45, 80, 0))  # 8-bit RGB, pads top/bottom
    g16 = (scene(60, 60, 1)[..., 1].astype(np.uint16) * 257 + 100).astype(np.uint16)
    cv2.imwrite(str(imgs / "gray16.png"), g16)  # 16-bit gray, pads left/right
    rgba = np.dstack([scene(30, 41, 2), np.full((30, 41), 90, np.uint8)])
    cv2.imwrite(str(imgs / "rgba.png"), rgba)  # 8-bit BGRA
    stored = scene(40, 64, 3)
    ok, buf = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, 95])
    jpg = buf.tobytes()
    (imgs / "rot.jpg").write_bytes(jpg[:2] + exif_app1(6) + jpg[2:])  # displayed 64x40
    (imgs / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    (imgs / "empty.jpg").write_bytes(b"")
    (imgs / "notes.txt").write_text("not an image, not listed")
    cv2.imwrite(str(other / "wide.png"), scene(56, 70, 4))  # same stem, exact network fit
    kfile = root / "K.json"
    kfile.write_text(json.dumps({"gray16": K_GRAY, str(other / "wide.png"): K_OTHER}))
    return root


@pytest.fixture(scope="module")
def run_cli(inputs):
    """The console entry point in a subprocess: (returncode, stdout, stderr, out dir)."""
    out = inputs / "out"
    cmd = [sys.executable, "-m", "unidepth_jax.cli", "predict", str(inputs / "imgs"),
           str(inputs / "other" / "*.png"), "--ckpt", str(fixture_path("tiny_a")),
           "--out", str(out), "--intrinsics", str(inputs / "K.json"), "--batch", "2"]  # fmt: skip
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    return r.returncode, r.stdout, r.stderr, out


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


EXPECTED = {  # output name -> (source, displayed (H, W), K given)
    "wide": ("imgs/wide.png", (45, 80), None),
    "gray16": ("imgs/gray16.png", (60, 60), np.array(K_GRAY)),
    "rgba": ("imgs/rgba.png", (30, 41), None),
    "rot": ("imgs/rot.jpg", (64, 40), None),
    "wide_2": ("other/wide.png", (56, 70), np.array([[52, 0, 27], [0, 50, 29], [0, 0, 1.0]])),
}


def test_cli_summary_and_exit_code(run_cli):
    rc, stdout, stderr, out = run_cli
    assert rc == 1, stderr  # two files failed
    assert "7 images: 5 written, 2 failed" in stdout, stdout
    # Mixed sizes: one compile per device signature (network shape; with / without K).
    assert "2 compile(s)" in stdout
    assert "2x56x70x3 float32, 2x56x70x3 float32 +K" in stdout
    assert "broken.png: not a decodable image" in stdout
    assert "empty.jpg: empty file" in stdout
    assert "images/s" in stdout
    s = json.loads((out / "predict_summary.json").read_text())
    assert s["written"] == 5 and s["compiles"] == 2 and s["exit_code"] == 1
    assert sorted(Path(f["path"]).name for f in s["failures"]) == ["broken.png", "empty.jpg"]
    assert "predict" in stderr  # the progress bar


def test_files_shapes_units_intrinsics(run_cli, inputs):
    out = run_cli[3]
    names = {p.name for p in out.iterdir()}
    assert not any(n.startswith(("broken", "empty", "notes")) for n in names)
    for name, (src, hw, K) in EXPECTED.items():
        mm = cv2.imread(str(out / f"{name}_depth_mm.png"), cv2.IMREAD_UNCHANGED)
        d = np.load(out / f"{name}_depth.npy")
        assert mm.dtype == np.uint16 and mm.shape == hw, name
        assert d.dtype == np.float32 and d.shape == hw, name
        np.testing.assert_array_equal(mm, np.clip(np.rint(d * 1000), 0, 65535).astype(np.uint16))
        color = cv2.imread(str(out / f"{name}_depth_color.png"))
        assert color.ndim == 3 and color.shape[0] >= hw[0] and color.shape[1] > hw[1]
        meta = json.loads((out / f"{name}.json").read_text())
        assert Path(meta["source"]).as_posix().endswith(src)
        assert (meta["image_size"]["height"], meta["image_size"]["width"]) == hw
        assert meta["depth_m"]["min"] == pytest.approx(float(d.min()))
        assert meta["depth_m"]["median"] == pytest.approx(float(np.median(d)))
        assert meta["depth_m"]["max"] == pytest.approx(float(d.max()))
        assert meta["checkpoint"] == str(fixture_path("tiny_a"))
        Kp = np.array(meta["intrinsics_pred"])
        if K is None:
            assert meta["intrinsics_source"] == "predicted"
            np.testing.assert_array_equal(meta["intrinsics"], Kp)
        else:
            assert meta["intrinsics_source"] == "given"
            np.testing.assert_allclose(meta["intrinsics"], K, rtol=1e-6)
            assert not np.allclose(Kp, K)  # the camera head still predicts its own
        assert Kp[0, 0] > 0 and Kp[1, 1] > 0 and Kp[2, 2] == 1


@pytest.mark.parametrize("name", ["wide", "gray16"])
def test_outputs_match_exact_infer(run_cli, inputs, model, name):
    """Depth, PLY points, colours and K agree with `infer` at the original size."""
    out = run_cli[3]
    src, hw, K = EXPECTED[name]
    rgb = P.read_image(inputs / src)
    ref = model.infer(rgb, None if K is None else K.astype(np.float32))
    depth = np.load(out / f"{name}_depth.npy")
    assert rel_err(depth, ref["depth"][0]) < BUCKET_TOL
    meta = json.loads((out / f"{name}.json").read_text())
    assert rel_err(meta["intrinsics_pred"], ref["intrinsics_pred"][0]) < BUCKET_TOL
    assert rel_err(meta["intrinsics"], ref["intrinsics"][0]) < BUCKET_TOL
    ply = P.read_ply(out / f"{name}.ply")
    assert set(ply) == {"x", "y", "z", "red", "green", "blue"}
    assert ply["x"].dtype == np.float32 and ply["red"].dtype == np.uint8
    pts = np.stack([ply["x"], ply["y"], ply["z"]], -1)
    assert pts.shape == (hw[0] * hw[1], 3)  # every pixel valid, row-major
    assert rel_err(pts, ref["points"][0].reshape(-1, 3)) < BUCKET_TOL
    cols = np.stack([ply["red"], ply["green"], ply["blue"]], -1)
    np.testing.assert_array_equal(cols, P.to_uint8(rgb).reshape(-1, 3))


def test_exif_rotation_reaches_the_outputs(run_cli, inputs):
    out = run_cli[3]
    stored = cv2.imread(
        str(inputs / "imgs" / "rot.jpg"), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    assert stored.shape[:2] == (40, 64)
    displayed = np.rot90(stored, -1)[..., ::-1]  # orientation 6: rotate 90 degrees clockwise
    ply = P.read_ply(out / "rot.ply")
    cols = np.stack([ply["red"], ply["green"], ply["blue"]], -1)
    np.testing.assert_array_equal(cols, displayed.reshape(-1, 3))
    assert np.load(out / "rot_depth.npy").shape == (64, 40)


def test_python_api_matches_cli_and_exact(run_cli, inputs, model):
    """The Python API is what the CLI runs; a padded last batch changes nothing; exact mode."""
    out = run_cli[3]
    wide = P.read_image(inputs / "imgs" / "wide.png")
    rot = P.read_image(inputs / "imgs" / "rot.jpg")
    pr = P.Predictor(model, batch_size=2)
    preds = pr.predict([wide, rot, wide])  # 2 + 1 (padded): one signature
    assert len(pr.signatures) == 1 and pr.compiles <= 1
    np.testing.assert_allclose(preds[0].depth, np.load(out / "wide_depth.npy"), rtol=1e-6)
    np.testing.assert_allclose(preds[1].depth, np.load(out / "rot_depth.npy"), rtol=1e-6)
    np.testing.assert_allclose(preds[2].depth, preds[0].depth, rtol=1e-6)
    np.testing.assert_allclose(preds[0].points[..., 2], preds[0].depth)
    # Exact mode is `infer` itself (compiled already by the test above).
    ex = P.predict_images(model, [wide], exact=True)[0]
    np.testing.assert_array_equal(ex.depth, model.infer(wide)["depth"][0])
    assert rel_err(preds[0].depth, ex.depth) < BUCKET_TOL


def test_read_image_formats(tmp_path):
    bgr = np.zeros((6, 8, 3), np.uint8)
    bgr[..., 2] = 200  # red in BGR
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    rgb = P.read_image(tmp_path / "red.png")
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.float32
    np.testing.assert_allclose(rgb[0, 0], [200 / 255, 0, 0])
    bgra = np.dstack([bgr, np.full((6, 8), 7, np.uint8)])
    cv2.imwrite(str(tmp_path / "rgba.png"), bgra)
    np.testing.assert_array_equal(P.read_image(tmp_path / "rgba.png"), rgb)  # alpha dropped
    g16 = np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000
    cv2.imwrite(str(tmp_path / "g16.png"), g16)
    x = P.read_image(tmp_path / "g16.png")
    np.testing.assert_allclose(x, np.repeat(g16[..., None] / 65535, 3, -1), rtol=1e-6)
    rgb16 = np.dstack([g16, g16 // 2, g16 // 4])
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16)
    x = P.read_image(tmp_path / "c16.png")
    np.testing.assert_allclose(x, rgb16[..., ::-1] / 65535, rtol=1e-6)  # BGR -> RGB
    ok, buf = cv2.imencode(".jpg", scene(10, 16, 5))
    jpg = buf.tobytes()
    for orientation, k in ((1, 0), (3, 2), (6, -1), (8, 1)):
        (tmp_path / "o.jpg").write_bytes(jpg[:2] + exif_app1(orientation) + jpg[2:])
        plain = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] / 255
        np.testing.assert_allclose(P.read_image(tmp_path / "o.jpg"), np.rot90(plain, k), atol=1e-6)
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(P.ImageReadError, match="not a decodable image"):
        P.read_image(tmp_path / "bad.png")
    with pytest.raises(P.ImageReadError, match="cannot read file"):
        P.read_image(tmp_path / "missing.png")


def test_as_rgb_float_layouts():
    g = np.full((4, 5), 51, np.uint8)
    np.testing.assert_allclose(P.as_rgb_float(g), 0.2)
    np.testing.assert_allclose(P.as_rgb_float(g[..., None]), 0.2)
    np.testing.assert_allclose(P.as_rgb_float(np.dstack([g, g * 0])), 0.2)  # gray + alpha
    np.testing.assert_allclose(P.as_rgb_float(np.full((2, 2, 3), 7.0)), 1.0)  # clipped
    with pytest.raises(P.ImageReadError, match="dtype"):
        P.as_rgb_float(np.zeros((2, 2, 3), np.int32))
    with pytest.raises(P.ImageReadError, match="shape"):
        P.as_rgb_float(np.zeros((2, 2, 5), np.uint8))


def test_host_resize_and_letterbox_match_the_device():
    import jax.numpy as jnp

    from unidepth_jax import geometry
    from unidepth_jax.inference import IMAGENET_MEAN, Letterbox, preprocess

    rng = np.random.default_rng(0)
    x = rng.random((97, 151, 3), np.float32)
    for size, aa in (((40, 62), True), ((200, 301), True), ((40, 62), False)):
        dev = np.asarray(geometry.resize_bilinear(jnp.asarray(x[None]), size, aa))[0]
        np.testing.assert_allclose(P.resize_linear(x, size, aa), dev, atol=2e-6)
    net, box = P.letterbox_image(x, (56, 70))
    assert box == Letterbox.fit((97, 151), (56, 70))
    dev, _ = preprocess(jnp.asarray(x[None]), (56, 70))
    ours = (net - IMAGENET_MEAN) / np.array([0.229, 0.224, 0.225], np.float32)
    np.testing.assert_allclose(ours, np.asarray(dev)[0], atol=1e-5)
    assert np.all(ours[: box.pad_top] == 0) and np.all(ours[56 - box.pad_bottom :] == 0)
    K = np.array([[80.0, 0, 70], [0, 81, 50], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(box.to_input(box.to_network(K)), K, rtol=1e-6)
    np.testing.assert_allclose(
        box.to_network(K), np.asarray(box.to_network(jnp.asarray(K[None])))[0]
    )


def test_backproject_pixel_centres():
    d = np.full((3, 4), 2.0, np.float32)
    K = np.array([[2.0, 0, 2], [0, 4, 1.5], [0, 0, 1]])
    p = pixels.backproject(d, K, np.float32)
    np.testing.assert_allclose(p[0, 0], [2 * (0.5 - 2) / 2, 2 * (0.5 - 1.5) / 4, 2])
    np.testing.assert_allclose(p[2, 3], [2 * (3.5 - 2) / 2, 2 * (2.5 - 1.5) / 4, 2])


def test_parse_intrinsics_forms(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_allclose(P.parse_intrinsics("500,510,320,240")(Path("a.png")), K)
    np.save(tmp_path / "K.npy", K)
    np.testing.assert_allclose(P.parse_intrinsics(tmp_path / "K.npy")(Path("a.png")), K)
    np.savetxt(tmp_path / "K.txt", K)
    np.testing.assert_allclose(P.parse_intrinsics(tmp_path / "K.txt")(Path("a.png")), K)
    (tmp_path / "K.json").write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240}))
    np.testing.assert_allclose(P.parse_intrinsics(tmp_path / "K.json")(Path("a.png")), K)
    (tmp_path / "m.json").write_text(json.dumps({"a.png": K.tolist(), "b": [1, 2, 3, 4]}))
    look = P.parse_intrinsics(tmp_path / "m.json")
    np.testing.assert_allclose(look(Path("x/a.png")), K)  # by file name
    np.testing.assert_allclose(look(Path("y/b.jpg"))[0, 0], 1.0)  # by stem
    assert look(Path("c.png")) is None  # not in the mapping: predicted camera
    assert P.parse_intrinsics(None)(Path("a.png")) is None


@pytest.mark.parametrize(
    "spec, match",
    [
        ("0,500,10,10", "focal"),
        ("1,2,3", "neither a file nor four numbers"),
        ("a,b,c,d", "neither a file nor four numbers"),
        ("nan,500,10,10", "NaN"),
    ],
)
def test_bad_intrinsics_are_usage_errors(tmp_path, capsys, spec, match):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), scene(8, 8, 0))
    # A missing checkpoint shows K is checked first, before anything loads or runs.
    rc = cli.main(["predict", str(img), "--ckpt", str(tmp_path / "nockpt"),
                   "--out", str(tmp_path / "o"), "--intrinsics", spec])  # fmt: skip
    assert rc == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_bad_mapping_entry_and_other_usage_errors(tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), scene(8, 8, 0))
    (tmp_path / "m.json").write_text(json.dumps({"a": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}))
    base = ["predict", "--ckpt", str(fixture_path("tiny_a")), "--out", str(tmp_path / "o")]
    assert cli.main([*base, str(img), "--intrinsics", str(tmp_path / "m.json")]) == 2
    assert "m.json['a']" in capsys.readouterr().err
    assert cli.main([*base, str(tmp_path / "nothing*.png")]) == 2
    assert "no input files" in capsys.readouterr().err
    assert cli.main([*base[:1], str(img), "--out", "o"]) == 2  # --ckpt missing: argparse
    assert cli.main([*base, str(img), "--batch", "0"]) == 2
    assert cli.main(["predict", str(img), "--ckpt", str(tmp_path), "--out", "o"]) == 2
    assert "not a checkpoint folder" in capsys.readouterr().err
    assert cli.main(["nope"]) == 2
    assert cli.main(["--help"]) == 0


def test_default_batch_is_one_on_cpu(tmp_path):
    """Without --batch, CPU runs unbatched (batching is slower per image there)."""
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i}.png"), scene(20, 30, i))
    out = tmp_path / "o"
    argv = ["predict", str(tmp_path / "*.png"), "--ckpt", str(fixture_path("tiny_a")),
            "--out", str(out), "--no-ply", "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    s = json.loads((out / "predict_summary.json").read_text())
    assert s["written"] == 2 and s["device_shapes"] == ["1x56x70x3 float32"]


def test_expand_inputs_and_unique_names(tmp_path):
    (tmp_path / "d" / "sub").mkdir(parents=True)
    for p in ("d/a.png", "d/b.JPG", "d/c.txt", "d/sub/a.png", "e.png"):
        (tmp_path / p).write_bytes(b"x")
    files, missing = P.expand_inputs([tmp_path / "d", str(tmp_path / "*.png"), "nope.png"])
    assert [f.name for f in files] == ["a.png", "b.JPG", "e.png"] and missing == ["nope.png"]
    files, _ = P.expand_inputs([tmp_path / "d", tmp_path / "d" / "a.png"], recursive=True)
    assert [f.relative_to(tmp_path).as_posix() for f in files] == [
        "d/a.png", "d/b.JPG", "d/sub/a.png"
    ]  # fmt: skip
    assert P.unique_names(files, reserved=["b"]) == ["a", "b_2", "a_2"]


def test_ply_roundtrip_and_ascii(tmp_path):
    pts = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    cols = np.arange(15, dtype=np.uint8).reshape(5, 3)
    P.write_ply(tmp_path / "a.ply", pts, cols, comments=["hello"])
    ply = P.read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(np.stack([ply[c] for c in "xyz"], -1), pts)
    np.testing.assert_array_equal(np.stack([ply[c] for c in ("red", "green", "blue")], -1), cols)
    head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty uchar red\n"
    (tmp_path / "b.ply").write_text(head + "end_header\n1.5 3\n-2 255\n")
    b = P.read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(b["x"], [1.5, -2])
    np.testing.assert_array_equal(b["red"], [3, 255])


def test_depth_mm_and_colorize():
    d = np.array([[0.5, 1.0], [70.0, np.nan]], np.float32)
    np.testing.assert_array_equal(P.depth_to_mm(d), [[500, 1000], [65535, 0]])
    depth = np.linspace(0.5, 8.0, 50 * 60, dtype=np.float32).reshape(50, 60)
    img = P.colorize_depth(depth)
    assert img.dtype == np.uint8 and img.shape[0] >= 240 and img.shape[1] > 60 * 5
    # Near is red-ish, far is blue-ish (TURBO on inverse depth); BGR order.
    k = img.shape[0] // 50
    near, far = img[0, 0].astype(int), img[49 * k, 59 * k].astype(int)
    assert near[2] > near[0] and far[0] > far[2]
    assert P.colorize_depth(np.zeros((4, 4), np.float32)).shape[0] >= 240  # no valid depth
