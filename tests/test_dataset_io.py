"""Labelled-frames datasets: writer, reader, and every malformed case exiting 2 (io/dataset.py)."""

import json

import cv2
import numpy as np
import pytest

from visform.common.errors import InputError
from visform.io.dataset import FORMAT, Labels, read_dataset, write_dataset

W, H = 64, 48
ROBOTS = [{"id": 1, "front": [220, 40, 40], "back": [235, 215, 40]},
          {"id": 3, "front": [220, 40, 40], "back": [40, 90, 230]}]


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _labels(n):
    frame = np.repeat(np.arange(n), 2)
    robot = np.tile([1, 3], n)
    k = len(frame)
    u = np.linspace(0.5, 60.25, k)
    u[3] = np.nan                                    # not visible: unknown centre allowed
    return Labels(frame, robot, u, np.linspace(1, 40, k), np.linspace(-3, 3, k),
                  np.array([True, True, True, False] + [True] * (k - 4)),
                  np.linspace(-1, 1, k), np.linspace(1, -1, k), np.linspace(0, 1, k))


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "ds"
    meta = {"width": W, "height": H, "fps": 30.0, "robots": ROBOTS,
            "homography": np.diag([400.0, -400.0, 1.0]), "world_units": "m", "note": "extra key"}
    write_dataset(root, meta, iter(_frames(4)), _labels(4))
    return root


def test_round_trip(dataset):
    ds = read_dataset(dataset)
    assert (ds.width, ds.height, ds.fps, ds.n_frames) == (W, H, 30.0, 4)
    assert [r.id for r in ds.robots] == [1, 3] and ds.robots[1].back == (40, 90, 230)
    assert np.allclose(ds.homography, np.diag([400.0, -400.0, 1.0]))
    assert ds.meta["note"] == "extra key" and ds.meta["format"] == FORMAT
    for a, b in zip(ds, _frames(4)):
        assert np.array_equal(a, b)                   # PNG: lossless
    ref = _labels(4)
    assert np.array_equal(ds.labels.frame, ref.frame) and np.array_equal(ds.labels.visible, ref.visible)
    # written with 4 decimals (u, v) and 6 (angles, world pose)
    assert np.allclose(ds.labels.u, ref.u, atol=5e-5, equal_nan=True)
    assert np.isnan(ds.labels.u[3])
    assert np.allclose(ds.labels.theta, ref.theta, atol=5e-7)
    assert ds.labels.rows(2) == slice(4, 6)


def _edit_meta(root, **changes):
    meta = json.loads((root / "meta.json").read_text())
    for k, v in changes.items():
        if v is KeyError:
            del meta[k]
        else:
            meta[k] = v
    (root / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("change,message", [
    ({"width": KeyError}, "meta.json: width: missing"),
    ({"width": "64"}, "meta.json: width: expected an integer"),
    ({"height": 0}, "meta.json: height"),
    ({"fps": -1}, "meta.json: fps: must be > 0"),
    ({"format": "something/2"}, "meta.json: format: expected"),
    ({"format": KeyError}, "meta.json: format: missing"),
    ({"robots": KeyError}, "meta.json: robots: missing"),
    ({"robots": []}, "meta.json: robots: expected a non-empty array"),
    ({"robots": [{"id": 1, "front": [1, 2], "back": [1, 2, 3]}]}, "robots[0].front"),
    ({"robots": [{"front": [1, 2, 3], "back": [1, 2, 3]}]}, "robots[0].id: missing"),
    ({"robots": ROBOTS + [{"id": 1, "front": [1, 2, 3], "back": [4, 5, 6]}]}, "robots: duplicate id"),
    ({"homography": [[1, 0], [0, 1]]}, "meta.json: homography"),
    ({"frame_pattern": "frames/all.png"}, "meta.json: frame_pattern"),
    ({"frame_pattern": "../{frame:06d}.png"}, "frame_pattern: must be a relative path"),
    ({"frame_pattern": KeyError}, "meta.json: frame_pattern: missing"),
    ({"video": 3}, "meta.json: video: expected a string"),
], ids=["no-width", "width-str", "height-0", "fps-neg", "format", "no-format", "no-robots",
        "robots-empty", "rgb", "no-id", "dup-id", "homography-shape", "pattern", "pattern-escape",
        "no-pattern", "video-type"])
def test_bad_meta(dataset, change, message):
    _edit_meta(dataset, **change)
    with pytest.raises(InputError) as info:
        read_dataset(dataset)
    assert message in str(info.value)


def test_missing_or_malformed_meta_file(dataset, tmp_path):
    (dataset / "meta.json").write_text("{ not json")
    with pytest.raises(InputError, match="meta.json: malformed JSON"):
        read_dataset(dataset)
    (dataset / "meta.json").unlink()
    with pytest.raises(InputError, match="meta.json: no such file"):
        read_dataset(dataset)
    with pytest.raises(InputError, match="no such directory"):
        read_dataset(tmp_path / "nowhere")


def test_missing_frame(dataset):
    (dataset / "frames" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"000002\.png: missing \(labels.csv names frame 3\)"):
        read_dataset(dataset)


def test_frame_of_the_wrong_size(dataset):
    cv2.imwrite(str(dataset / "frames" / "000001.png"), np.zeros((H, W + 1, 3), np.uint8))
    with pytest.raises(InputError, match=r"000001\.png: frame is 65x48, meta.json says 64x48"):
        read_dataset(dataset)


def test_unreadable_frame_is_reported_when_read(dataset):
    (dataset / "frames" / "000001.png").write_bytes(b"garbage")
    ds = read_dataset(dataset)
    with pytest.raises(InputError, match=r"000001\.png: not a readable image"):
        ds.frame(1)


def _edit_labels(root, fn):
    lines = (root / "labels.csv").read_text().splitlines()
    lines = fn(lines)
    (root / "labels.csv").write_text("\n".join(lines) + "\n" if lines else "")


@pytest.mark.parametrize("edit,message", [
    (lambda L: L[:3] + [L[3].replace(",1,", ",2,", 1)] + L[4:], "line 4: robot: 2 is not in meta.json robots"),
    (lambda L: [L[0].replace("heading", "angle")] + L[1:], "line 1: missing column 'heading'"),
    (lambda L: L[:1] + ["x" + L[1]] + L[2:], "line 2: frame: expected an integer"),
    (lambda L: L[:1] + ["-1" + L[1][1:]] + L[2:], "line 2: frame: must be >= 0"),
    (lambda L: L[:1] + [L[1][:-2] + ",7"] + L[2:], "line 2: 10 fields, the header has 9"),
    (lambda L: L + [L[1]], "line 10: frame 0, robot 1 appears twice"),
    (lambda L: L[:1] + [L[1].split(",", 2)[0] + "," + L[1].split(",", 2)[1] + ",abc," + L[1].split(",", 3)[3]] + L[2:],
     "line 2: u: expected a number"),
    (lambda L: L[:2] + [",".join(L[2].split(",")[:5] + ["2"] + L[2].split(",")[6:])] + L[3:],
     "line 3: visible: expected 0 or 1"),
    (lambda L: L[:1] + [",".join(L[1].split(",")[:2] + [""] + L[1].split(",")[3:])] + L[2:],
     "line 2: u: empty (allowed only when visible is 0)"),
    (lambda L: L[:1] + [",".join(L[1].split(",")[:3] + ["nan"] + L[1].split(",")[4:])] + L[2:],
     "line 2: v: must be finite"),
    (lambda L: [], "empty file"),
], ids=["unknown-robot", "missing-column", "frame-text", "frame-negative", "field-count", "duplicate",
        "u-text", "visible-2", "u-empty", "v-nan", "empty"])
def test_bad_labels(dataset, edit, message):
    _edit_labels(dataset, edit)
    with pytest.raises(InputError) as info:
        read_dataset(dataset)
    assert "labels.csv" in str(info.value) and message in str(info.value)


def test_missing_labels_file(dataset):
    (dataset / "labels.csv").unlink()
    with pytest.raises(InputError, match="labels.csv: no such file"):
        read_dataset(dataset)


def test_extra_label_columns_and_no_pose_columns_are_fine(dataset):
    def drop_pose_add_extra(L):
        return [",".join(line.split(",")[:6] + ["q"]) for line in L]
    _edit_labels(dataset, drop_pose_add_extra)
    ds = read_dataset(dataset)
    assert ds.labels.x is None and len(ds.labels) == 8


def test_video_dataset(tmp_path, dataset):
    frames = _frames(5, seed=4)
    writer = cv2.VideoWriter(str(dataset / "frames.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (W, H))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    _edit_meta(dataset, video="frames.mkv", frame_pattern=KeyError)
    ds = read_dataset(dataset)
    assert ds.n_frames == 5
    assert np.array_equal(ds.frame(3), frames[3]) and np.array_equal(ds.frame(0), frames[0])
    assert all(np.array_equal(a, b) for a, b in zip(ds, frames))       # FFV1: lossless
    ds.close()
    _edit_meta(dataset, video="missing.mkv")
    with pytest.raises(InputError, match="video: .*missing.mkv: no such file"):
        read_dataset(dataset)
    writer = cv2.VideoWriter(str(dataset / "small.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (32, 24))
    for f in frames:
        writer.write(cv2.resize(f, (32, 24)))
    writer.release()
    _edit_meta(dataset, video="small.mkv")
    with pytest.raises(InputError, match="small.mkv: frames are 32x24, meta.json says 64x48"):
        read_dataset(dataset)


def test_writer_replaces_a_dataset_but_not_other_folders(tmp_path, dataset):
    meta = {"width": W, "height": H, "fps": 10.0, "robots": ROBOTS}
    write_dataset(dataset, meta, iter(_frames(2)), _labels(2))
    ds = read_dataset(dataset)
    assert ds.n_frames == 2 and ds.fps == 10.0 and ds.homography is None
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="holds no labelled-frames dataset"):
        write_dataset(other, meta, iter(_frames(2)), _labels(2))
    assert (other / "keep.txt").read_text() == "mine"
