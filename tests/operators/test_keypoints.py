"""keypoints operator: the pose-file reader/backend (synthetic files and the shared real ones) and the MediaPipe
backend on the shared real videos (run once per module)."""
from __future__ import annotations

import pickle
import struct

import numpy as np
import pyarrow as pa
import pytest

from tamaththul3d import schemas
from tamaththul3d.operators.backends.pose_file import PoseFileError, holistic_pose_landmarks, read_pose_file
from tamaththul3d.operators.base import FrameBatch
from tamaththul3d.operators.keypoints import KeypointsOperator, landmarks_in_image, rows_for_frames
from tamaththul3d.workflow.config import Config
from tamaththul3d.workflow.run.frames import iter_frame_batches
from shared_data import SHARED_DATA, needs_clips, shared_videos

SHARED_VIDEOS = shared_videos()
SHARED_POSES = sorted((SHARED_DATA / "poses").glob("*.pose"))
needs_videos = needs_clips()
needs_poses = pytest.mark.skipif(not SHARED_POSES, reason=f"real .pose files not found under {SHARED_DATA}")

HOLISTIC = (("POSE_LANDMARKS", 33), ("FACE_LANDMARKS", 5), ("LEFT_HAND_LANDMARKS", 21),
            ("RIGHT_HAND_LANDMARKS", 21), ("POSE_WORLD_LANDMARKS", 33))


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<H", len(b)) + b


def write_pose_bytes(data: np.ndarray, conf: np.ndarray, *, version: float, width: int, height: int,
                     fps: float, components=HOLISTIC, fmt: str = "XYZC") -> bytes:
    """A pose-format file from (F, people, P, 3) data and (F, people, P) confidences (spec in pose_file.py)."""
    out = struct.pack("<f", version) + struct.pack("<HHH", width, height, 0) + struct.pack("<H", len(components))
    for name, n in components:
        out += _str(name) + _str(fmt) + struct.pack("<HHH", n, 1, 1)
        out += b"".join(_str(f"P{i}") for i in range(n)) + struct.pack("<HH", 0, 1) + struct.pack("<HHH", 255, 0, 0)
    frames, people = data.shape[:2]
    if version == 0.1:
        out += struct.pack("<HHH", int(fps), frames % 65536, people)
    else:
        out += struct.pack("<fIH", fps, frames, people)
    return out + data.astype("<f4").tobytes() + conf.astype("<f4").tobytes()


def synthetic_holistic(frames: int = 6, width: int = 640, height: int = 360, seed: int = 0):
    """Holistic data with known pose landmarks (pixels), world landmarks (metres) and one undetected frame."""
    rng = np.random.default_rng(seed)
    P = sum(n for _, n in HOLISTIC)
    data = np.zeros((frames, 1, P, 3), np.float32)
    conf = np.zeros((frames, 1, P), np.float32)
    pix = rng.uniform([0, 0, -1], [width, height, 1], (frames, 33, 3)).astype(np.float32)
    world_m = rng.uniform(-0.5, 0.5, (frames, 33, 3)).astype(np.float32)
    vis = rng.uniform(0.05, 1.0, (frames, 33)).astype(np.float32)
    data[:, 0, :33] = pix
    data[:, 0, P - 33:] = world_m * np.array([width, height, 1], np.float32)  # as pose-format stores them
    conf[:, 0, :33] = vis
    conf[:, 0, P - 33:] = vis
    data[2], conf[2] = 0, 0  # frame 2: nothing found
    return data, conf, pix, world_m, vis


@pytest.mark.parametrize("version", [0.1, 0.2])
def test_pose_file_round_trip(version):
    data, conf, pix, world_m, vis = synthetic_holistic()
    pf = read_pose_file(write_pose_bytes(data, conf, version=version, width=640, height=360, fps=25.0))
    assert (pf.version, pf.width, pf.height, pf.fps, pf.frame_count, pf.people) == (version, 640, 360, 25.0, 6, 1)
    assert list(pf.components) == [n for n, _ in HOLISTIC]
    lm = holistic_pose_landmarks(pf)
    np.testing.assert_array_equal(lm["pose_detected"], [True, True, False, True, True, True])
    ok = lm["pose_detected"]
    np.testing.assert_allclose(lm["keypoints_2d"][ok], pix[ok, :, :2], rtol=1e-6)
    np.testing.assert_allclose(lm["world_landmarks"][ok], world_m[ok], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lm["keypoints_conf"][ok], vis[ok])
    assert np.isnan(lm["keypoints_2d"][2]).all() and (lm["keypoints_conf"][2] == 0).all()


def test_pose_file_errors():
    data, conf, *_ = synthetic_holistic()
    good = write_pose_bytes(data, conf, version=0.2, width=640, height=360, fps=25.0)
    with pytest.raises(PoseFileError, match="truncated"):
        read_pose_file(good[:-100])
    with pytest.raises(PoseFileError, match="version"):
        read_pose_file(struct.pack("<f", 7.0) + good[4:])
    wrong = write_pose_bytes(data[:, :, :40], conf[:, :, :40], version=0.2, width=640, height=360, fps=25.0,
                             components=(("BODY_135", 40),))
    with pytest.raises(PoseFileError, match="Holistic"):
        holistic_pose_landmarks(read_pose_file(wrong))
    with pytest.raises(PoseFileError, match="does not exist"):
        read_pose_file("/nonexistent/x.pose")


def _frames(video_id: str, n: int, width: int, height: int, source_uri: str | None = None) -> FrameBatch:
    idx = np.arange(n, dtype=np.int32)
    return FrameBatch(video_id, idx, idx / 25.0, np.zeros((n, 1, 1, 3), np.uint8), width, height, 1.0, source_uri)


def test_pose_file_backend_finds_file_next_to_video_and_rescales(tmp_path):
    data, conf, pix, world_m, _ = synthetic_holistic(frames=6, width=640, height=360)
    (tmp_path / "clip7.pose").write_bytes(write_pose_bytes(data, conf, version=0.2, width=640, height=360, fps=25))
    op = KeypointsOperator.from_run_config(Config().replace(keypoints={"backend": "pose_file"}))
    # The video is twice the file's size: pixels scale, metres do not. 8 frames > 6 in the file: 2 undetected.
    frames = _frames("clip7", 8, 1280, 720, source_uri=str(tmp_path / "clip7.mp4"))
    with pytest.warns(RuntimeWarning, match="has 6 frames"):
        table = op({}, frames)
    det = table.column("pose_detected").to_numpy(zero_copy_only=False)
    np.testing.assert_array_equal(det, [True, True, False, True, True, True, False, False])
    kp = schemas.column_to_numpy(table, "keypoints_2d")
    np.testing.assert_allclose(kp[[0, 1, 3]], 2 * pix[[0, 1, 3], :, :2], rtol=1e-5)
    np.testing.assert_allclose(schemas.column_to_numpy(table, "world_landmarks")[0], world_m[0], atol=1e-6)
    missing = _frames("other", 2, 640, 360, source_uri=str(tmp_path / "other.mp4"))
    with pytest.raises(PoseFileError, match="no pose file for video 'other'"):
        op({}, missing)


@needs_poses
@pytest.mark.realdata
@pytest.mark.parametrize("path", SHARED_POSES, ids=lambda p: p.stem)
def test_real_pose_files_through_operator(path):
    pf = read_pose_file(path)
    op = KeypointsOperator.from_run_config(Config().replace(keypoints={"backend": "pose_file", "pose_dir": str(path.parent)}))
    uri = f"synthetic://{path.stem}?frames={pf.frame_count}&width={pf.width}&height={pf.height}&fps={pf.fps}"
    cfg = Config().replace(frames={"batch_size": 32})
    table = pa.concat_tables([op({}, b) for b in iter_frame_batches(uri, cfg)])
    assert table.num_rows == pf.frame_count
    det = table.column("pose_detected").to_numpy(zero_copy_only=False)
    assert det.all()  # MediaPipe Holistic found the body in every frame of both files
    world = schemas.column_to_numpy(table, "world_landmarks")
    shoulder_width = np.linalg.norm(world[:, 11] - world[:, 12], axis=-1)
    assert 0.2 < np.median(shoulder_width) < 0.5  # metres, after undoing pose-format's pixel scaling
    hips_mid = (world[:, 23] + world[:, 24]) / 2
    assert np.abs(np.median(hips_mid, 0)).max() < 0.03  # MediaPipe's world origin is between the hips


# ---- MediaPipe on the real videos -------------------------------------------------------------------------------

def run_keypoints(op: KeypointsOperator, path, config: Config) -> pa.Table:
    return pa.concat_tables([op({}, b) for b in iter_frame_batches(path, config)])


@pytest.fixture(scope="module")
def mediapipe_runs():
    """One KeypointsOperator over every shared clip in turn (one graph per video), with ms/frame per clip."""
    if not SHARED_VIDEOS:
        pytest.skip(f"real sample videos not found under {SHARED_DATA}")
    cfg = Config()
    op = KeypointsOperator.from_run_config(cfg)
    out = {}
    for path in SHARED_VIDEOS:
        before = op.stats.model_seconds
        table = run_keypoints(op, path, cfg)
        out[path.stem] = (table, 1000 * (op.stats.model_seconds - before) / table.num_rows)
    return op, out


@pytest.mark.slow
@needs_videos
@pytest.mark.realdata
def test_mediapipe_finds_the_signer(mediapipe_runs):
    _, runs = mediapipe_runs
    for stem, (table, ms_per_frame) in runs.items():
        schemas.validate(table, "keypoints")
        det = table.column("pose_detected").to_numpy(zero_copy_only=False)
        print(f"{stem}: pose in {det.sum()}/{len(det)} frames, {ms_per_frame:.1f} ms/frame")
        assert det.mean() > 0.95, stem  # one clearly visible signer in every clip
        kp = schemas.column_to_numpy(table, "keypoints_2d")[det]
        conf = schemas.column_to_numpy(table, "keypoints_conf")[det]
        w, h = table.column("image_width")[0].as_py(), table.column("image_height")[0].as_py()
        shoulders = kp[:, [11, 12]]
        assert (shoulders[..., 0] > 0).all() and (shoulders[..., 0] < w).all()
        assert (shoulders[..., 1] > 0).all() and (shoulders[..., 1] < h).all()
        # The subject's left shoulder (11) appears on the image's right in a non-mirrored video.
        assert np.median(kp[:, 11, 0] - kp[:, 12, 0]) > 0
        assert conf[:, [0, 11, 12]].mean() > 0.9
        world = schemas.column_to_numpy(table, "world_landmarks")[det]
        assert 0.2 < np.median(np.linalg.norm(world[:, 11] - world[:, 12], axis=-1)) < 0.5
        # y down: the shoulders are above (smaller y than) the hips, at the origin.
        assert np.median(world[:, [11, 12], 1]) < -0.2


@pytest.mark.slow
@needs_videos
@pytest.mark.realdata
def test_mediapipe_no_leak_across_videos_and_downscale(mediapipe_runs):
    op, runs = mediapipe_runs
    last = SHARED_VIDEOS[-1]
    # The last clip ran after the others on the same operator: a fresh operator must give the same landmarks.
    fresh = run_keypoints(KeypointsOperator.from_run_config(Config()), last, Config())
    a = schemas.column_to_numpy(runs[last.stem][0], "keypoints_2d")
    b = schemas.column_to_numpy(fresh, "keypoints_2d")
    np.testing.assert_allclose(a, b, atol=1e-3)
    # Downscaled frames: landmarks still in ORIGINAL pixels, close to the full-resolution ones.
    first = SHARED_VIDEOS[0]
    small_cfg = Config().replace(frames={"max_side": 160, "max_frames": 20})
    small = run_keypoints(KeypointsOperator.from_run_config(small_cfg), first, small_cfg)
    full = runs[first.stem][0].slice(0, 20)
    kp_small = schemas.column_to_numpy(small, "keypoints_2d")[:, [0, 11, 12]]
    kp_full = schemas.column_to_numpy(full, "keypoints_2d")[:, [0, 11, 12]]
    w = full.column("image_width")[0].as_py()
    assert np.nanmedian(np.linalg.norm(kp_small - kp_full, axis=-1)) < 0.03 * w


@pytest.mark.slow
@needs_videos
@pytest.mark.realdata
def test_mediapipe_blank_frames_and_pickling(mediapipe_runs):
    op, _ = mediapipe_runs
    clone = pickle.loads(pickle.dumps(op))  # heavy state (graphs) is never pickled
    assert clone.backend._heavy_pose is None
    blank = FrameBatch("blank", np.arange(3, dtype=np.int32), np.arange(3) / 30.0,
                       np.zeros((3, 96, 128, 3), np.uint8), 128, 96)
    table = clone({}, blank)
    assert not table.column("pose_detected").to_numpy(zero_copy_only=False).any()
    assert np.isnan(schemas.column_to_numpy(table, "keypoints_2d")).all()
    assert (schemas.column_to_numpy(table, "keypoints_conf") == 0).all()


def test_rows_for_frames_order_and_errors():
    cols = {"video_id": ["a"] * 3 + ["b"] * 2, "frame_index": np.array([0, 2, 4, 0, 1], np.int32)}
    table = pa.table({"video_id": cols["video_id"], "frame_index": pa.array(cols["frame_index"]),
                      "value": [10, 12, 14, 20, 21]})
    frames = _frames("a", 0, 10, 10)
    frames.frame_indices = np.array([2, 4], np.int32)
    assert rows_for_frames(table, frames, "t").column("value").to_pylist() == [12, 14]
    frames.frame_indices = np.array([1], np.int32)
    with pytest.raises(ValueError, match=r"no rows for video 'a' frame\(s\) \[1\]"):
        rows_for_frames(table, frames, "t")


def _in_image_slow(x: float, y: float, width: int, height: int) -> bool:
    """The obvious twin of landmarks_in_image for one point."""
    if not (np.isfinite(x) and np.isfinite(y)) or width <= 0 or height <= 0:
        return False
    return 0 <= x < width and 0 <= y < height


def test_landmarks_in_image_matches_the_pointwise_rule():
    rng = np.random.default_rng(3)
    n = 40
    width = rng.integers(0, 400, n)                      # some frames with an unknown (0) size
    height = rng.integers(0, 400, n)
    pts = rng.uniform(-50, 450, (n, 33, 2))
    pts[rng.random((n, 33)) < 0.1] = np.nan              # frames/landmarks without a detection
    pts[0, 0] = (0.0, 0.0)                               # the corner pixel is inside ...
    pts[0, 1] = (width[0], 5.0)                          # ... x = width is not
    width[0], height[0] = 100, 100
    got = landmarks_in_image(pts, width, height)
    assert got.shape == (n, 33) and got.dtype == bool
    want = np.array([[_in_image_slow(*pts[i, j], width[i], height[i]) for j in range(33)] for i in range(n)])
    np.testing.assert_array_equal(got, want)
    assert got[0, 0] and not got[0, 1]
    # Any batch shape after the frame axis.
    np.testing.assert_array_equal(landmarks_in_image(pts.reshape(n, 3, 11, 2), width, height), want.reshape(n, 3, 11))
    np.testing.assert_array_equal(landmarks_in_image(pts[:, 5], width, height), want[:, 5])
