"""Sequences (`predict --shared-camera`): shared K, natural order, video, streaming."""

import json
import weakref

import cv2
import numpy as np
import pytest
from conftest import fixture_path

from unidepth_jax import cli
from unidepth_jax import sequence as S
from unidepth_jax.data.synthetic import SyntheticSequence
from unidepth_jax.inference import UniDepthV1
from unidepth_jax.predict import Predictor, predict_images

HW = (48, 64)
N_FRAMES = 12


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


@pytest.fixture(scope="module")
def seq():
    return SyntheticSequence("indoor", 0, num_frames=N_FRAMES, image_size=HW)


def write_video(path, frames, fps=10.0):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory, seq):
    path = tmp_path_factory.mktemp("video") / "walk.mp4"
    return write_video(path, [seq[i]["rgb"] for i in range(len(seq))])


def decoded(path):
    """The video's frames as OpenCV decodes them (RGB), independently of sequence.py."""
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            return out
        out.append(bgr[..., ::-1].copy())


def test_synthetic_sequence_is_one_static_scene_with_fixed_k(seq):
    a, b = seq[0], seq[5]
    np.testing.assert_array_equal(a["K"], b["K"])
    assert seq.travel > 0.5 and not np.allclose(a["pose"], b["pose"])
    np.testing.assert_array_equal(seq[5]["rgb"], b["rgb"])  # deterministic
    # Frame 0's depth moved into frame 5's camera by the poses matches frame 5's depth.
    K, (h, w) = a["K"].astype(float), a["depth"].shape
    v, u = np.mgrid[0:h, 0:w] + 0.5
    m = a["depth"] > 0
    z = a["depth"][m]
    pts = np.stack([(u[m] - K[0, 2]) / K[0, 0] * z, (v[m] - K[1, 2]) / K[1, 1] * z, z], 1)
    world = pts @ a["pose"][:3, :3].T + a["pose"][:3, 3]
    cam = (world - b["pose"][:3, 3]) @ b["pose"][:3, :3]
    ub = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    vb = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    ok = (cam[:, 2] > 0.1) & (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    seen = b["depth"][vb[ok].astype(int), ub[ok].astype(int)]
    rel = np.abs(seen - cam[ok, 2]) / cam[ok, 2]
    assert ok.sum() > 0.3 * m.sum()
    assert np.median(rel[seen > 0]) < 0.01


def test_spread_indices_and_natural_order():
    assert S.spread_indices(12, 5) == [0, 3, 6, 8, 11]
    assert S.spread_indices(12, None) == list(range(12))
    assert S.spread_indices(3, 10) == [0, 1, 2]
    names = ["f10.png", "f2.png", "f1.png", "F3.png"]
    assert sorted(names, key=S.natural_key) == ["f1.png", "f2.png", "F3.png", "f10.png"]


def test_video_shared_camera_cli(tmp_path, model, video):
    out = tmp_path / "out"
    argv = ["predict", str(video), "--shared-camera", "--camera-frames", "5", "--no-ply"]
    argv += ["--ckpt", str(fixture_path("tiny_a")), "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    rec = json.loads((out / "sequence.json").read_text())
    assert rec["kind"] == "video" and rec["frames"] == N_FRAMES and rec["written"] == N_FRAMES
    cam = rec["camera"]
    assert cam["frames_used"] == [0, 3, 6, 8, 11]
    # The shared K is the median of the camera predicted on those frames, computed here
    # without sequence.py: OpenCV decode, plain `predict_images`.
    frames = decoded(video)
    assert len(frames) == N_FRAMES
    preds = predict_images(model, [frames[i] for i in cam["frames_used"]], batch_size=1)
    per = np.array([[p.intrinsics_pred[0, 0], p.intrinsics_pred[1, 1]] for p in preds])
    per = np.concatenate(
        [per, [[p.intrinsics_pred[0, 2], p.intrinsics_pred[1, 2]] for p in preds]], 1
    )
    np.testing.assert_allclose([cam["fx"], cam["fy"], cam["cx"], cam["cy"]], np.median(per, 0))
    np.testing.assert_allclose(cam["spread"]["fx"]["std"], per[:, 0].std(), rtol=1e-6)
    assert cam["spread"]["fx"]["std"] > 0  # the per-frame cameras really differ
    K = np.array(cam["K"])
    # Every frame was prompted with it: same outputs as predicting that frame with K given.
    for i in (1, 7):
        meta = json.loads((out / f"walk_{i:06d}.json").read_text())
        assert meta["intrinsics_source"] == "shared" and meta["frame_index"] == i
        np.testing.assert_allclose(meta["intrinsics"], K, rtol=1e-6)
        ref = predict_images(model, [frames[i]], intrinsics=[K], batch_size=1)[0]
        np.testing.assert_allclose(np.load(out / f"walk_{i:06d}_depth.npy"), ref.depth, rtol=1e-5)
    # The depth video: one picture per frame, depth enlarged to >= 240 rows plus the legend.
    cap = cv2.VideoCapture(str(out / "walk_depth.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == N_FRAMES
    assert cap.get(cv2.CAP_PROP_FRAME_HEIGHT) == 240
    assert cap.get(cv2.CAP_PROP_FRAME_WIDTH) > 320
    assert rec["depth_video"]["frames"] == N_FRAMES


def test_frames_folder_natural_order_and_given_intrinsics(tmp_path, model, seq):
    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    order = [3, 10, 1, 2, 0, 11]  # written as f3, f10, ...: natural order is f0, f1, f2, ...
    for i in order:
        cv2.imwrite(str(frames_dir / f"f{i}.png"), seq[i]["rgb"][..., ::-1])
    base = ["predict", str(frames_dir), "--ckpt", str(fixture_path("tiny_a")), "--no-progress"]
    out = tmp_path / "shared"
    assert cli.main([*base, "--shared-camera", "--out", str(out), "--no-ply"]) == 0
    rec = json.loads((out / "sequence.json").read_text())
    assert rec["kind"] == "frames" and rec["camera_mode"] == "shared"
    assert rec["camera"]["frame_names"] == ["f0", "f1", "f2", "f3", "f10", "f11"]
    # The camera head ignores the K prompt: the depth pass sees the same per-frame cameras.
    for k in ("fx", "cy"):
        np.testing.assert_allclose(
            rec["predicted_camera_spread"][k]["std"], rec["camera"]["spread"][k]["std"], rtol=1e-4
        )
    assert not (out / "frames_depth.mp4").exists()  # a depth video only for video input
    # --intrinsics wins over the shared estimate, and the camera pass is skipped.
    out2 = tmp_path / "given"
    argv = [*base, "--shared-camera", "--out", str(out2), "--intrinsics", "50,50,32,24", "--no-ply"]
    assert cli.main(argv) == 0
    rec2 = json.loads((out2 / "sequence.json").read_text())
    assert rec2["camera_mode"] == "given" and "spread" not in rec2["camera"]
    meta = json.loads((out2 / "f10.json").read_text())
    assert meta["intrinsics_source"] == "given"
    np.testing.assert_allclose(meta["intrinsics"], [[50, 0, 32], [0, 50, 24], [0, 0, 1]])


def test_sequence_usage_errors(tmp_path, capsys, seq):
    d = tmp_path / "mixed"
    d.mkdir()
    cv2.imwrite(str(d / "a1.png"), seq[0]["rgb"])
    cv2.imwrite(str(d / "a2.png"), cv2.resize(seq[1]["rgb"], (40, 30)))
    base = ["--ckpt", str(fixture_path("tiny_a")), "--out", str(tmp_path / "o"), "--no-progress"]
    assert cli.main(["predict", str(d), "--shared-camera", *base]) == 2
    assert "a2 is 30x40 but a1 is 48x64" in capsys.readouterr().err
    assert cli.main(["predict", str(d), "--camera-frames", "3", *base]) == 2
    assert "--camera-frames needs --shared-camera" in capsys.readouterr().err
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video")
    assert cli.main(["predict", str(bad), "--shared-camera", *base]) == 2
    assert "OpenCV cannot open this video" in capsys.readouterr().err


class CountingFrames:
    """A real video source whose frames report how many of them are alive at once."""

    def __init__(self, source):
        self.source, self.live, self.peak, self.yielded = source, 0, 0, 0
        self.stem, self.fps, self.path = source.stem, source.fps, source.path

    def __len__(self):
        return len(self.source)

    def _track(self, frames):
        for f in frames:
            self.live += 1
            self.yielded += 1
            self.peak = max(self.peak, self.live)
            weakref.finalize(f.rgb, self._release)
            yield f

    def _release(self):
        self.live -= 1

    def __iter__(self):
        return self._track(iter(self.source))

    def skip(self, keep):
        return self._track(self.source.skip(keep))


def test_long_video_streams_with_bounded_frames_in_memory(tmp_path, model, seq):
    """300 frames pass through both passes with at most a dozen decoded frames alive."""
    n = 300
    base = [seq[i]["rgb"] for i in range(len(seq))]
    path = write_video(tmp_path / "long.mp4", [base[i % len(base)] for i in range(n)])
    src = CountingFrames(S.VideoFrames(path))
    summary = S.predict_sequence(
        src, model, tmp_path / "out", camera_frames=6, batch_size=1, ply=False, progress=False
    )
    assert summary.written == n and not summary.failures
    assert src.yielded == n + 6  # every frame once in the depth pass, 6 in the camera pass
    print(f"\n{n} frames: at most {src.peak} decoded frames alive at once")
    assert src.peak <= 12
    assert src.live == 0
    assert len(list((tmp_path / "out").glob("long_*_depth.npy"))) == n


def test_per_frame_camera_for_a_video_without_shared_camera(tmp_path, model, video):
    out = tmp_path / "pf"
    src = S.VideoFrames(video)
    S.predict_sequence(src, model, out, shared_camera=False, batch_size=1, ply=False,
                       progress=False)  # fmt: skip
    rec = json.loads((out / "sequence.json").read_text())
    assert rec["camera_mode"] == "per-frame" and "camera" not in rec
    spread = rec["predicted_camera_spread"]
    assert spread["frames"] == N_FRAMES and spread["fx"]["std"] > 0
    m3 = json.loads((out / "walk_000003.json").read_text())
    assert m3["intrinsics_source"] == "predicted"
    p = Predictor(model, 1).predict([decoded(video)[3]])[0]
    np.testing.assert_allclose(m3["intrinsics"], p.intrinsics, rtol=1e-5)
