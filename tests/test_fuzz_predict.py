"""Bad input, tried systematically, on `predict` and the `unidepth-jax predict` CLI (issue 16).

Image files of every kind (formats, bit depths, EXIF rotations, truncations, garbage, empty
files, folders and unreadable files under image names, non-UTF-8 names), `--intrinsics`
strings and files of every malformed kind, and output folders that cannot be used. The real
tiny_a model runs through the network-shape path, where every image size shares one compile
(batch 1, with and without K), so arbitrary sizes up to 4096 pixels a side cost no compile.
"""

import json
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from _fuzz import call, examples
from conftest import fixture_path
from hypothesis import assume, example, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from unidepth_jax import cli, pixels
from unidepth_jax import predict as P
from unidepth_jax.inference import UniDepthV1

UNREADABLE = Path("/proc/self/mem")  # unreadable from offset 0, even for root


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


def exif_app1(orientation: int) -> bytes:
    """A minimal JPEG APP1 EXIF segment with one Orientation tag (big-endian TIFF)."""
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + entry + b"\0" * 4
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def forged_png(h: int, w: int) -> bytes:
    """A PNG whose header claims h x w pixels but holds almost no data."""
    import zlib

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))


# A JPEG cut 2 bytes short: cv2 decodes it (libjpeg fills the missing data) unless caught.
TRUNCATED_JPEG = cv2.imencode(
    ".jpg", np.random.default_rng(5).integers(0, 256, (9, 1, 3), dtype=np.uint8)
)[1].tobytes()[:-2]

GOOD = ["png8", "png16", "gray8", "gray16", "rgba", "jpeg", "jpeg_exif", "bmp", "tiff16"]
BAD = ["truncated", "zero_byte", "garbage", "text", "forged_header", "unreadable"]


SMALL = st.tuples(st.integers(1, 40), st.integers(1, 40))


@st.composite
def image_file(draw, sizes=SMALL):
    """(kind, bytes or None, displayed (H, W) or None): an image file's content."""
    kind = draw(st.sampled_from(GOOD + BAD))
    h, w = draw(sizes)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    img8 = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    hw = (h, w)
    if kind in ("png8", "bmp"):
        data = cv2.imencode(".png" if kind == "png8" else ".bmp", img8)[1].tobytes()
    elif kind in ("png16", "tiff16"):
        data = cv2.imencode(".png" if kind == "png16" else ".tiff", img8.astype(np.uint16) * 257)[1]
        data = data.tobytes()
    elif kind == "gray8":
        data = cv2.imencode(".png", img8[..., 0])[1].tobytes()
    elif kind == "gray16":
        data = cv2.imencode(".png", img8[..., 0].astype(np.uint16) * 200)[1].tobytes()
    elif kind == "rgba":
        data = cv2.imencode(".png", np.dstack([img8, img8[..., :1]]))[1].tobytes()
    elif kind in ("jpeg", "jpeg_exif"):
        data = cv2.imencode(".jpg", img8)[1].tobytes()
        if kind == "jpeg_exif":
            o = draw(st.integers(1, 8))
            data = data[:2] + exif_app1(o) + data[2:]
            hw = (w, h) if o >= 5 else (h, w)
    elif kind == "truncated":
        full = cv2.imencode(draw(st.sampled_from([".png", ".jpg"])), img8)[1].tobytes()
        data = full[: draw(st.integers(1, len(full) - 1))]
        hw = None
    elif kind == "forged_header":
        data, hw = forged_png(*draw(st.sampled_from([(30000, 30000), (100000, 100000)]))), None
    elif kind == "zero_byte":
        data, hw = b"", None
    elif kind == "garbage":
        data, hw = draw(st.binary(min_size=1, max_size=64)), None
    elif kind == "text":
        data, hw = "not an image \u00e9".encode(), None
    else:
        data, hw = None, None  # a symlink to an unreadable file
    return kind, data, hw


def write_file(path: Path, data: bytes | None) -> Path:
    """Write `data` to `path`, or link `path` to an unreadable file for None."""
    if data is None:
        os.symlink(UNREADABLE, path)
    else:
        path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------
# Reading files: no model.
# ---------------------------------------------------------------------------------------


@examples(60)
@given(f=image_file(), utf8=st.booleans())
@example(
    f=("truncated", cv2.imencode(".png", np.zeros((9, 9, 3), np.uint8))[1][:40].tobytes(), None),
    utf8=True,
)
@example(f=("forged_header", forged_png(100000, 100000), None), utf8=True)  # was a cv2.error
@example(f=("truncated", TRUNCATED_JPEG, None), utf8=True)  # cv2 decoded it, rows filled grey
@example(f=("unreadable", None, None), utf8=True)
def test_read_image_any_file(tmp_path_factory, f, utf8):
    kind, data, hw = f
    d = tmp_path_factory.mktemp("read")
    name = b"img.png" if utf8 else b"\xff\xfe img.png"  # non-UTF-8 bytes in the name
    path = write_file(Path(os.fsdecode(os.path.join(os.fsencode(d), name))), data)
    rgb = call(P.read_image, path, needles=("image", "file", "empty"))
    if rgb is None:
        assert hw is None, f"a good {kind} file failed"
    else:
        assert hw is not None, f"a broken {kind} file was read as {rgb.shape}"
        assert rgb.shape == (*hw, 3) and rgb.dtype == np.float32
        assert np.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1


def test_unreadable_permissions(tmp_path):
    """chmod 000 blocks reading unless we are root (root reads anyway: then it must work)."""
    p = tmp_path / "locked.png"
    cv2.imwrite(str(p), np.zeros((4, 5, 3), np.uint8))
    p.chmod(0)
    try:
        if os.geteuid() == 0:  # honest: root bypasses the permission bits
            assert P.read_image(p).shape == (4, 5, 3)
        else:
            with pytest.raises(P.ImageReadError, match="cannot read file"):
                P.read_image(p)
    finally:
        p.chmod(0o644)
    with pytest.raises(P.ImageReadError, match="cannot read file"):
        P.read_image(UNREADABLE)


# ---------------------------------------------------------------------------------------
# --intrinsics: strings and files.
# ---------------------------------------------------------------------------------------


def npy_bytes(arr: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def check_lookup(lookup) -> None:
    K = lookup(Path("x.png"))
    if K is not None:
        assert K.shape == (3, 3) and K.dtype == np.float32 and np.isfinite(K).all()
        assert K[0, 0] > 0 and K[1, 1] > 0


number_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    st.integers(-5, 5).map(str),
    st.sampled_from(["", " ", "1e999", "-0", "0x10", "nan", "1,5", "\u0661"]),
)


@examples(60)
@given(
    spec=st.one_of(
        st.text(max_size=30),
        st.lists(number_text, min_size=1, max_size=6).map(",".join),
    )
)
@example(spec="60,60,nan,20")
@example(spec="1e999,60,30,20")
@example(spec="a\0b")
@example(spec="x" * 300)  # longer than NAME_MAX: Path.is_file() raised OSError
def test_intrinsics_any_string(spec):
    lookup = call(P.parse_intrinsics, spec, needles=("intrinsics", "fx"))
    if lookup is not None:
        check_lookup(lookup)


json_value = st.recursive(
    st.one_of(
        st.none(), st.booleans(), st.floats(), st.integers(-(10**400), 10**400), st.text(max_size=3)
    ),
    lambda kids: (
        st.lists(kids, max_size=9)
        | st.dictionaries(
            st.sampled_from(["fx", "fy", "cx", "cy", "K", "x.png", "a"]), kids, max_size=5
        )
    ),
    max_leaves=20,
)


@st.composite
def intrinsics_file(draw):
    """(suffix, bytes): a K file of any malformed (or valid) kind."""
    kind = draw(st.sampled_from(["npy", "npy_truncated", "npz_as_npy", "json", "txt", "bytes"]))
    if kind.startswith("npy") or kind == "npz_as_npy":
        import io

        arr = draw(
            hnp.arrays(
                st.sampled_from([np.float64, np.float32, np.int32, np.bool_, np.complex64, "U2"]),
                st.sampled_from([(3, 3), (4,), (9,), (2, 2), (), (3, 3, 1), (0,)]),
            )
        )
        buf = io.BytesIO()
        if kind == "npz_as_npy":
            np.savez(buf, K=arr)
        else:
            np.save(buf, arr)
        data = buf.getvalue()
        if kind == "npy_truncated":
            data = data[: draw(st.integers(0, len(data) - 1))]
        return ".npy", data
    if kind == "json":
        return ".json", json.dumps(draw(json_value)).encode()
    if kind == "txt":
        return ".txt", " ".join(draw(st.lists(number_text, max_size=10))).encode()
    return draw(st.sampled_from([".json", ".txt", ".npy"])), draw(st.binary(max_size=40))


@examples(80)
@given(f=intrinsics_file())
@example(f=(".npy", b""))  # np.load: EOFError, was a traceback
@example(f=(".json", b"\xff\xfe"))  # not UTF-8: UnicodeDecodeError without the file name
@example(f=(".json", b'{"x.png": [[1, 2], [3]]}'))  # ragged: numpy's error named nothing
@example(f=(".json", b'{"x.png": {"fx": 1}}'))
@example(f=(".json", b"[" + b"1," * 8 + b"1" + b"0" * 400 + b"]"))  # 10^400: OverflowError
@example(f=(".npy", npy_bytes(np.eye(3, dtype=np.complex64) * (1 + 1j))))  # .imag dropped
def test_intrinsics_any_file(tmp_path_factory, f):
    suffix, data = f
    path = tmp_path_factory.mktemp("k") / f"K{suffix}"
    path.write_bytes(data)
    lookup = call(P.parse_intrinsics, str(path), needles=(str(path),))
    if lookup is not None:
        check_lookup(lookup)


# ---------------------------------------------------------------------------------------
# The real model on arbitrary sizes (network-shape path: one compile per K given or not).
# ---------------------------------------------------------------------------------------

sides = st.one_of(st.integers(1, 4096), st.sampled_from([1, 2, 4096]))


@examples(12)
@given(
    hw=st.tuples(sides, sides).filter(lambda s: s[0] * s[1] <= 1 << 18),
    with_k=st.booleans(),
    layout=st.sampled_from(["uint8", "uint16", "float", "gray", "rgba"]),
)
@example(hw=(2, 3000), with_k=False, layout="uint8")  # issue 16: "division by zero"
@example(hw=(3000, 2), with_k=True, layout="uint8")
@example(hw=(1, 1), with_k=True, layout="gray")
@example(hw=(1, 4096), with_k=False, layout="float")
def test_predict_any_size(model, hw, with_k, layout):
    h, w = hw
    rng = np.random.default_rng(h * 7919 + w)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    img = {
        "uint8": img,
        "uint16": img.astype(np.uint16) * 257,
        "float": img / np.float32(255),
        "gray": img[..., 0],
        "rgba": np.dstack([img, img[..., :1]]),
    }[layout]
    f = 0.8 * max(h, w)  # a 64 degree field of view on the long side
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]) if with_k else None
    (pred,) = P.predict_images(model, [img], [K], batch_size=1)
    assert pred.depth.shape == (h, w) and pred.points.shape == (h, w, 3)
    assert np.isfinite(pred.depth).all() and (pred.depth > 0).all()
    np.testing.assert_array_equal(
        pred.points, pixels.backproject(pred.depth, pred.intrinsics, np.float32)
    )
    if K is not None:
        np.testing.assert_array_equal(pred.intrinsics, np.float32(K))


# ---------------------------------------------------------------------------------------
# predict_files: folders of good and bad files, nothing lost.
# ---------------------------------------------------------------------------------------


@examples(8)
@given(
    files=st.lists(image_file(), min_size=1, max_size=4),
    names=st.lists(
        st.sampled_from(["a", "b", "a_depth", "a_depth_mm", "\udcff"]), min_size=4, max_size=4
    ),
    out_is_input=st.booleans(),
)
@example(
    files=[
        ("png8", cv2.imencode(".png", np.zeros((2, 3000, 3), np.uint8))[1].tobytes(), (2, 3000))
    ],
    names=["thin"] * 4,
    out_is_input=False,
)  # issue 16: `thin.png: division by zero`
@example(
    files=[("png8", cv2.imencode(".png", np.zeros((5, 6, 3), np.uint8))[1].tobytes(), (5, 6))] * 2,
    names=["a", "a_depth_mm", "x", "x"],
    out_is_input=True,
)  # a.png's a_depth_mm.png would have overwritten the input a_depth_mm.png
@example(
    files=[("png8", cv2.imencode(".png", np.zeros((5, 6, 3), np.uint8))[1].tobytes(), (5, 6))],
    names=["\udcff", "a", "b", "c"],
    out_is_input=False,
)  # a non-UTF-8 name: cv2.imwrite crashed the process, the PLY header and summary raised
def test_predict_files_any_folder(tmp_path_factory, model, files, names, out_is_input):
    root = tmp_path_factory.mktemp("pf")
    src = root / "in"
    src.mkdir()
    (src / "dir.png").mkdir()  # a folder with an image name: not an input
    paths, good = [], {}
    for i, (kind, data, hw) in enumerate(files):
        stem = f"{names[i % len(names)]}{'' if i < len(names) else i}"
        ext = ".jpg" if kind.startswith("jpeg") else ".png"
        p = src / f"{stem}{ext}"
        assume(not p.exists() and not p.is_symlink())
        write_file(p, data)
        paths.append(p)
        if hw is not None:
            good[str(p)] = hw
    out = src if out_is_input else root / "out"
    out.mkdir(exist_ok=True)
    precious = out / "precious_depth.npy"  # an earlier result with another name
    np.save(precious, np.arange(3.0))
    before = {p: p.read_bytes() for p in src.iterdir() if p.is_file() and not p.is_symlink()}
    s = P.predict_files([src], model, out, batch_size=1, workers=1, progress=False)
    n_inputs = len({p.resolve() for p in paths})  # two links to one file are one input
    assert s.images == n_inputs and s.written + len(s.failures) == s.images
    assert s.written == len(good), s.text()
    for path, why in s.failures:
        assert path not in good and why, (path, why)
        assert not why.startswith(("division", "list index", "KeyError")), why
    s.text().encode("utf-8")  # printable as it is printed (strict UTF-8 stdout)
    for p, data in before.items():  # no input and no earlier output was touched
        assert p.read_bytes() == data, p
    assert np.array_equal(np.load(precious), np.arange(3.0))
    records = [json.loads(r.read_text()) for r in out.glob("*.json") if r.stem != P.SUMMARY_NAME]
    assert sorted(r["source"] for r in records) == sorted(good)
    for r in records:
        d = np.load(out / r["files"]["depth_npy"])
        assert d.shape == good[r["source"]] and np.isfinite(d).all() and (d > 0).all()


# ---------------------------------------------------------------------------------------
# The CLI: usage errors before anything loads, exit code 2, one line, no traceback.
# ---------------------------------------------------------------------------------------


def run_cli(capsys, *argv: str) -> tuple[int, str]:
    rc = cli.main(["predict", *argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err


@pytest.mark.parametrize(
    "intrinsics, match",
    [
        ("60,60,30", "neither a file nor four numbers"),
        ("60,-60,30,20", "focal lengths"),
        ("nan,60,30,20", "NaN or Inf"),
        ("1e13,60,30,20", "out of range"),
        ("{tmp}/K.npy", "cannot read the file"),  # zero bytes
        ("{tmp}/K.json", "cannot read the file"),  # not JSON
        ("{tmp}", "neither a file"),  # a folder
    ],
)
def test_cli_bad_intrinsics(tmp_path, capsys, intrinsics, match):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((5, 6, 3), np.uint8))
    (tmp_path / "K.npy").write_bytes(b"")
    (tmp_path / "K.json").write_text("{fx: 1")
    spec = intrinsics.format(tmp=tmp_path)
    rc, err = run_cli(
        capsys, str(img), "--ckpt", "nowhere", "--out", str(tmp_path / "o"), "--intrinsics", spec
    )
    assert rc == 2 and match in err, err
    assert not (tmp_path / "o").exists()


def test_cli_bad_output_folders(tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((5, 6, 3), np.uint8))
    ckpt = str(fixture_path("tiny_a"))
    as_file = tmp_path / "out.txt"
    as_file.write_text("keep me")
    rc, err = run_cli(capsys, str(img), "--ckpt", ckpt, "--out", str(as_file))
    assert rc == 2 and "exists and is not a folder" in err, err
    assert as_file.read_text() == "keep me"
    rc, err = run_cli(capsys, str(img), "--ckpt", ckpt, "--out", str(as_file / "sub"))
    assert rc == 2 and "not writable" in err, err
    # /proc takes no new files, even from root (chmod 000 would not stop root).
    rc, err = run_cli(capsys, str(img), "--ckpt", ckpt, "--out", "/proc")
    assert rc == 2 and "/proc is not writable" in err, err
    rc, err = run_cli(capsys, str(img), "--ckpt", str(tmp_path), "--out", str(tmp_path / "o"))
    assert rc == 2 and "not a checkpoint folder" in err, err
    rc, err = run_cli(
        capsys, str(tmp_path / "dir.png"), "--ckpt", ckpt, "--out", str(tmp_path / "o")
    )
    assert rc == 2 and "no input files" in err, err
