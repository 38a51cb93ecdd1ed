"""Conversion between MCAP, PLUS sequence files and TUM: exact where the format allows, clear errors otherwise."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import DataError
from endoar.geometry.transforms import make_transform
from endoar.io.convert import convert, read_tracking_any, tracking_format, write_tracking_any
from endoar.io.plus import read_plus, write_plus
from endoar.io.text import read_pose_files, read_tum
from endoar.io.mcap import McapRecorder, read_tracking, read_video
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample

LAPAROSCOPE = "scikit-surgerycalibration/tests/data/laparoscope_calibration/cbh-viking/snapshots-metal-1"


def _samples(rng, n=12, tools=("Stylus", "Reference")):
    out = []
    for i in range(n):
        poses = {}
        for k, name in enumerate(tools):
            if k == 0 and i % 5 == 3:
                poses[name] = ToolPose.missing()
            else:
                m = make_transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 100, 3))
                poses[name] = ToolPose(m, ToolStatus.OK, float(rng.uniform(0, 1)))
        out.append(TrackingSample(2_000_000_000 + i * 25_000_000, i, poses))
    return out


def _mcap(path, samples):
    with McapRecorder(path) as rec:
        for s in samples:
            rec.write_tracking(s)
    return path


def _assert_same(a, b, atol=0.0, names=None):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.t_ns, x.frame_number) == (y.t_ns, y.frame_number)
        for k in x.tools:
            k2 = names[k] if names else k
            p, q = x.tools[k], y.tools[k2]
            assert p.status is q.status
            np.testing.assert_allclose(q.tracker_from_tool, p.tracker_from_tool, rtol=0, atol=atol)


def test_feature_mcap_to_plus_and_back_is_exact(tmp_path, rng):
    samples = _samples(rng)
    src = _mcap(tmp_path / "in.mcap", samples)
    r = convert(src, tmp_path / "out.igs.mha")
    assert (r.in_format, r.out_format, r.n_samples, r.n_written) == ("mcap", "mha", 12, 12)
    assert r.tools == ("Stylus", "Reference") and r.to_dict()["tools"] == ["Stylus", "Reference"]
    assert read_plus(tmp_path / "out.igs.mha").tools == ("StylusToTracker", "ReferenceToTracker")
    convert(tmp_path / "out.igs.mha", tmp_path / "back.mcap", reference="Tracker")
    _assert_same(samples, read_tracking(tmp_path / "back.mcap"))  # bit-exact through text
    convert(tmp_path / "out.igs.mha", tmp_path / "out.igs.nrrd", reference="Tracker")
    _assert_same(samples, read_tracking_any(tmp_path / "out.igs.nrrd"),
                 names={"Stylus": "StylusToTracker", "Reference": "ReferenceToTracker"})


def test_feature_tum_holds_one_tool(tmp_path, rng):
    samples = _samples(rng)
    src = _mcap(tmp_path / "in.mcap", samples)
    with pytest.raises(DataError, match="2 tools"):
        convert(src, tmp_path / "out.tum")
    r = convert(src, tmp_path / "out.tum", tool="Stylus")
    assert r.n_written == 10 and r.tools == ("Stylus",)  # the two MISSING samples are left out
    times, poses = read_tum(tmp_path / "out.tum")
    ok = [s for s in samples if s.tools["Stylus"].ok]
    np.testing.assert_allclose(times, [s.t_ns * 1e-9 for s in ok], atol=1e-9)
    np.testing.assert_allclose(poses, [s.tools["Stylus"].tracker_from_tool for s in ok], atol=1e-7)
    convert(tmp_path / "out.tum", tmp_path / "tum.igs.mha", tool="Stylus", reference="Reference")
    back = read_tracking_any(tmp_path / "tum.igs.mha", reference="Reference")
    assert list(back[0].tools) == ["Stylus"] and len(back) == 10
    np.testing.assert_allclose(back[0].tools["Stylus"].tracker_from_tool, ok[0].tools["Stylus"].tracker_from_tool,
                               atol=1e-7)
    single = _mcap(tmp_path / "single.mcap", _samples(rng, 4, tools=("Endoscope",)))
    assert convert(single, tmp_path / "single.tum").tools == ("Endoscope",)  # the only tool needs no name


def test_feature_plus_images_become_video(tmp_path, rng):
    samples = _samples(rng, 5)
    images = rng.integers(0, 256, (5, 8, 6, 3), dtype=np.uint8)
    write_plus(tmp_path / "us.igs.mha", samples, images=images)
    convert(tmp_path / "us.igs.mha", tmp_path / "us.mcap")
    video = read_video(tmp_path / "us.mcap")
    assert [v.t_ns for v in video] == [s.t_ns for s in samples]
    np.testing.assert_array_equal(np.stack([v.image for v in video]), images)


def test_feature_real_laparoscope_nan_pose_through_both_formats(tmp_path, shared_data):
    poses = read_pose_files(sorted((shared_data / LAPAROSCOPE).glob("*/tracking_data.txt")), allow_nan=True)
    samples = [TrackingSample(i * 40_000_000, i, {"Laparoscope": ToolPose(p)}) for i, p in enumerate(poses)]
    write_tracking_any(tmp_path / "lap.mcap", samples)
    write_tracking_any(tmp_path / "lap.igs.mha", samples, reference="Tracker")
    for path, kw in ((tmp_path / "lap.mcap", {}), (tmp_path / "lap.igs.mha", {"reference": "Tracker"})):
        back = read_tracking_any(path, **kw)
        assert [i for i, s in enumerate(back) if s.tools["Laparoscope"].status is ToolStatus.MISSING] == [4]
        for i in set(range(15)) - {4}:
            np.testing.assert_allclose(back[i].tools["Laparoscope"].tracker_from_tool, poses[i], rtol=0, atol=1e-12)
    convert(tmp_path / "lap.mcap", tmp_path / "lap.tum")
    assert read_tum(tmp_path / "lap.tum")[1].shape == (14, 4, 4)


def test_exception_unsupported_combinations(tmp_path, rng):
    src = _mcap(tmp_path / "in.mcap", _samples(rng))
    with pytest.raises(DataError, match="nothing to convert"):
        convert(src, tmp_path / "copy.mcap")
    with pytest.raises(DataError, match="unknown tracking file type"):
        convert(src, tmp_path / "out.csv")
    with pytest.raises(DataError, match="unknown tracking file type"):
        tracking_format("video.mp4")
    (tmp_path / "exists.igs.mha").write_text("x")
    with pytest.raises(DataError, match="already exists"):
        convert(src, tmp_path / "exists.igs.mha")
    assert convert(src, tmp_path / "exists.igs.mha", overwrite=True).n_written == 12
    with pytest.raises(DataError, match="'Pointer' is not in"):
        convert(src, tmp_path / "p.tum", tool="Pointer")
    with pytest.raises(DataError, match="reference"):
        read_tracking_any(src, reference="Reference")
    with pytest.raises(DataError, match="nothing to write"):
        write_tracking_any(tmp_path / "empty.mcap", [])
    lost = [TrackingSample(i, i, {"Stylus": ToolPose.missing()}) for i in range(3)]
    with pytest.raises(DataError, match="no OK pose"):
        write_tracking_any(tmp_path / "lost.tum", lost)
    assert [type(s) for s in read_tracking_any(src, tool="Reference")] == [TrackingSample] * 12
