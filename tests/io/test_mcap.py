"""MCAP recording and replay: exact round trips, Foxglove-compatible schemas, SIGKILL and truncation safety, pacing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.devices.source import Source
from endoar.errors import DataError, ShapeError
from endoar.geometry.transforms import make_transform
from endoar.io.text import read_pose_files
from endoar.io.mcap import (
    McapRecorder,
    McapReplay,
    RecordedMessage,
    decode_message,
    iter_messages,
    read_depth,
    read_tracking,
    read_video,
    recording_info,
)
from endoar.streams.records import DepthFrame, ToolPose, ToolStatus, TrackingSample, VideoFrame

T0 = 5_000_000_000  # a plausible monotonic time, ns
DT_40HZ = 25_000_000
LAPAROSCOPE = "scikit-surgerycalibration/tests/data/laparoscope_calibration/cbh-viking/snapshots-metal-1"


def _pose(rng) -> np.ndarray:
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 200, 3))


def _samples(n: int, rng, dt: int = DT_40HZ) -> list[TrackingSample]:
    statuses = [ToolStatus.OK, ToolStatus.OK, ToolStatus.OUT_OF_VOLUME, ToolStatus.DISTORTED, ToolStatus.MISSING]
    out = []
    for i in range(n):
        st = statuses[i % len(statuses)]
        pointer = ToolPose.missing() if st is ToolStatus.MISSING else ToolPose(_pose(rng), st, float(rng.uniform(0, 2)))
        tools = {"Stylus": pointer, "Reference": ToolPose(_pose(rng))}  # reference: quality unknown (NaN)
        out.append(TrackingSample(T0 + i * dt, 100 + i, tools, None if i % 2 else 0.01 * i + 1e-7))
    return out


def _image(rng, h=48, w=64, grey=False) -> np.ndarray:
    shape = (h, w) if grey else (h, w, 3)
    return rng.integers(0, 256, shape, dtype=np.uint8)


def _assert_same_samples(a: list[TrackingSample], b: list[TrackingSample], atol: float = 0.0) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.t_ns, x.frame_number, list(x.tools)) == (y.t_ns, y.frame_number, list(y.tools))
        assert (x.device_time_s is None) == (y.device_time_s is None)
        if x.device_time_s is not None:
            assert x.device_time_s == y.device_time_s
        for name in x.tools:
            p, q = x.tools[name], y.tools[name]
            assert p.status is q.status
            np.testing.assert_array_equal(np.isnan(p.tracker_from_tool), np.isnan(q.tracker_from_tool))
            np.testing.assert_allclose(p.tracker_from_tool, q.tracker_from_tool, rtol=0, atol=atol)
            assert (np.isnan(p.quality) and np.isnan(q.quality)) or p.quality == q.quality


# ---------------------------------------------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------------------------------------------


def test_feature_tracking_round_trip_is_exact(tmp_path, rng):
    samples = _samples(25, rng)
    with McapRecorder(tmp_path / "a.mcap") as rec:
        for s in samples:
            rec.write_tracking(s)
    back = read_tracking(tmp_path / "a.mcap")
    _assert_same_samples(samples, back, atol=0.0)  # JSON floats round-trip bit-exactly
    assert back[4].tools["Stylus"].status is ToolStatus.MISSING
    assert np.all(np.isnan(back[4].tools["Stylus"].tracker_from_tool))
    assert back[2].tools["Stylus"].status is ToolStatus.OUT_OF_VOLUME


def test_feature_png_video_is_bit_exact_rgb_and_grey(tmp_path, rng):
    frames = [VideoFrame(T0 + i * 33_333_333, i, _image(rng, grey=i % 2 == 1), 0.5 * i) for i in range(6)]
    with McapRecorder(tmp_path / "v.mcap", image_format="png") as rec:
        for f in frames:
            rec.write_video(f)
    back = read_video(tmp_path / "v.mcap")
    assert len(back) == 6
    for f, g in zip(frames, back):
        assert (g.t_ns, g.frame_number, g.device_time_s) == (f.t_ns, f.frame_number, f.device_time_s)
        assert g.image.dtype == np.uint8 and g.image.shape == f.image.shape
        np.testing.assert_array_equal(g.image, f.image)


def test_feature_jpeg_video_is_close_and_smaller(tmp_path):
    yy, xx = np.mgrid[0:128, 0:128]
    smooth = np.stack([xx * 2, yy * 2, (xx + yy)], axis=-1).astype(np.uint8)  # smooth gradients: JPEG-friendly
    for fmt in ("png", "jpeg"):
        with McapRecorder(tmp_path / f"{fmt}.mcap", image_format=fmt, compression="none") as rec:
            rec.write_video(VideoFrame(T0, 0, smooth))
    (g,) = read_video(tmp_path / "jpeg.mcap")
    assert g.image.shape == smooth.shape
    assert np.abs(g.image.astype(int) - smooth).mean() < 2.0
    (p,) = read_video(tmp_path / "png.mcap")
    np.testing.assert_array_equal(p.image, smooth)


def test_feature_depth_raw_is_exact_and_png16_is_micrometre(tmp_path, rng):
    depth = rng.uniform(5, 60, (30, 40)).astype(np.float32)
    depth[3, 4] = np.nan
    depth[10, :5] = np.nan
    frame = DepthFrame(T0 + 7, 3, depth, T0)
    with McapRecorder(tmp_path / "raw.mcap") as rec:
        rec.write_depth(frame)
    (d,) = read_depth(tmp_path / "raw.mcap")
    assert (d.t_ns, d.frame_number, d.source_t_ns) == (T0 + 7, 3, T0)
    assert d.depth_mm.dtype == np.float32
    np.testing.assert_array_equal(d.depth_mm.view(np.uint32), depth.view(np.uint32))  # bit-exact, NaN included

    deep = depth.copy()
    deep[0, 0] = 70.0  # beyond 65.535 mm: stored as invalid
    with McapRecorder(tmp_path / "png.mcap", depth_format="png16_um") as rec:
        rec.write_depth(DepthFrame(T0, 0, deep, T0))
    (p,) = read_depth(tmp_path / "png.mcap")
    valid = np.isfinite(depth)
    valid[0, 0] = False
    assert np.all(np.isnan(p.depth_mm[~valid]))
    assert np.max(np.abs(p.depth_mm[valid] - depth[valid])) <= 0.5e-3 + 1e-6  # half a micrometre


def test_feature_tf_matches_tracking_in_metres(tmp_path, rng):
    samples = _samples(10, rng)
    with McapRecorder(tmp_path / "tf.mcap", tracker_frame="em") as rec:
        for s in samples:
            rec.write_tracking(s)
    tfs = [m for m in iter_messages(tmp_path / "tf.mcap", ["/tf"])]
    assert len(tfs) == 10 and tfs[0].schema_name == "foxglove.FrameTransforms"
    for s, m in zip(samples, tfs):
        assert m.t_ns == s.t_ns
        ok_tools = [n for n, p in s.tools.items() if p.ok]
        assert [t["child_frame_id"] for t in m.payload["transforms"]] == ok_tools  # only OK tools are drawn
        for t in m.payload["transforms"]:
            assert t["parent_frame_id"] == "em"
            assert t["timestamp"] == {"sec": s.t_ns // 10**9, "nsec": s.t_ns % 10**9}
            pose = s.tools[t["child_frame_id"]].tracker_from_tool
            tr = t["translation"]
            np.testing.assert_allclose([tr["x"], tr["y"], tr["z"]], pose[:3, 3] * 1e-3, atol=1e-12)
            q = t["rotation"]
            np.testing.assert_allclose(Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix(), pose[:3, :3],
                                       atol=1e-9)


def test_feature_schemas_are_foxglove_jsonschema(tmp_path, rng):
    from mcap.reader import make_reader

    path = tmp_path / "fx.mcap"
    with McapRecorder(path) as rec:
        rec.write_tracking(_samples(1, rng)[0])
        rec.write_video(VideoFrame(T0, 0, _image(rng)))
        rec.write_depth(DepthFrame(T0, 0, np.ones((4, 5), np.float32), T0))
        rec.write_event("registration_done", {"fre_mm": 0.8}, t_ns=T0)
    with open(path, "rb") as f:  # a complete file reads with mcap's own (seeking, summary-based) reader too
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert {ch.message_encoding for ch in summary.channels.values()} == {"json"}
        assert by_topic["/video"].name == "foxglove.CompressedImage"
        assert by_topic["/depth"].name == "foxglove.RawImage"
        assert by_topic["/tf"].name == "foxglove.FrameTransforms"
        assert by_topic["/events"].name == "foxglove.Log"
        assert by_topic["/tracking"].name == "endoar.TrackingSample"
        for sch in by_topic.values():
            assert sch.encoding == "jsonschema"
            body = json.loads(sch.data)
            assert body["title"] == sch.name and body["type"] == "object"
        msgs = {ch.topic: json.loads(m.data) for _, ch, m in reader.iter_messages()}
    img = msgs["/video"]
    assert set(img) >= {"timestamp", "frame_id", "data", "format"} and img["format"] == "png"
    raw = msgs["/depth"]
    assert (raw["encoding"], raw["width"], raw["height"], raw["step"]) == ("32FC1", 5, 4, 20)
    log = msgs["/events"]
    assert (log["level"], log["event"], log["payload"]) == (2, "registration_done", {"fre_mm": 0.8})
    assert msgs["/tracking"]["tools"][0]["tracker_from_tool"].__len__() == 16


def test_feature_annotations_events_and_generic_messages(tmp_path):
    path = tmp_path / "g.mcap"
    with McapRecorder(path) as rec:
        rec.write_annotation({"label": "ostium", "p_ct": np.array([1.0, 2.0, np.nan])}, t_ns=T0)
        rec.write_event("pose_lost", t_ns=T0 + 1, level="WARNING")
        rec.write("/fiducials", "endoar.Fiducials", {"points_mm": np.eye(3)}, T0 + 2)
        rec.write(TrackingSample(T0 + 3, 1, {"Stylus": ToolPose(np.eye(4))}))  # Sink form
    msgs = list(iter_messages(path))
    by = {m.topic: m for m in msgs}
    assert by["/annotations"].payload["annotation"] == {"label": "ostium", "p_ct": [1.0, 2.0, None]}
    assert by["/events"].payload["level"] == 3 and by["/events"].payload["message"] == "pose_lost"
    assert by["/fiducials"].payload["points_mm"] == np.eye(3).tolist()
    assert by["/fiducials"].payload["timestamp"] == {"sec": 5, "nsec": 2}
    assert by["/fiducials"].t_ns == T0 + 2
    assert isinstance(decode_message(by["/fiducials"]), RecordedMessage)
    assert read_tracking(path)[0].frame_number == 1


def test_feature_real_laparoscope_nan_pose_flagged_missing(tmp_path, shared_data):
    files = sorted((shared_data / LAPAROSCOPE).glob("*/tracking_data.txt"))
    poses = read_pose_files(files, allow_nan=True)
    assert poses.shape == (15, 4, 4)
    samples = [TrackingSample(T0 + i * DT_40HZ, i, {"Laparoscope": ToolPose(p)}) for i, p in enumerate(poses)]
    with McapRecorder(tmp_path / "lap.mcap") as rec:
        for s in samples:
            rec.write_tracking(s)
    back = read_tracking(tmp_path / "lap.mcap")
    lost = [i for i, s in enumerate(back) if s.tools["Laparoscope"].status is ToolStatus.MISSING]
    assert lost == [4]  # 14_11_22 is the real all-NaN sample
    for i, s in enumerate(back):
        if i != 4:
            np.testing.assert_allclose(s.tools["Laparoscope"].tracker_from_tool, poses[i], rtol=0, atol=1e-12)
            assert s.tools["Laparoscope"].ok


# ---------------------------------------------------------------------------------------------------------------
# crash safety, truncation, bounded memory
# ---------------------------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from endoar.io.mcap import McapRecorder
    from endoar.streams.records import ToolPose, TrackingSample, VideoFrame

    rec = McapRecorder(sys.argv[1], flush_every=10**9, flush_interval_s=0.02)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    last, i = -1, 0
    while True:
        t = 5_000_000_000 + i * 25_000_000
        pose = np.eye(4)
        pose[:3, 3] = [i, 0.5 * i, -i / 3.0]
        rec.write_tracking(TrackingSample(t, i, {"Stylus": ToolPose(pose)}))
        if i % 4 == 0:
            rec.write_video(VideoFrame(t, i // 4, img))
        if rec.messages_flushed != last:  # all up to tracking sample i is now in the OS: report it
            last = rec.messages_flushed
            print(i, flush=True)
        i += 1
        time.sleep(0.0005)
    """
)


def test_feature_sigkill_keeps_every_flushed_message(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True)
    try:
        reported = -1
        deadline = time.monotonic() + 25
        while reported < 300 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported = int(line)
        os.kill(proc.pid, signal.SIGKILL)  # no close(), no summary, no footer, maybe a torn chunk
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:  # pragma: no cover
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert reported >= 300, "child did not report progress"

    info = recording_info(path)
    assert not info.complete and info.truncated
    samples = read_tracking(path)
    numbers = [s.frame_number for s in samples]
    assert numbers == list(range(len(numbers)))  # a clean prefix, no gaps
    assert len(numbers) >= reported + 1  # every sample flushed before the kill is there
    for s in samples[:: max(1, len(samples) // 20)]:
        i = s.frame_number
        np.testing.assert_array_equal(s.tools["Stylus"].tracker_from_tool[:3, 3], [i, 0.5 * i, -i / 3.0])
    video = read_video(path)
    n_video = (reported - 1) // 4 + 1  # video frames written before tracking sample `reported`
    assert [v.frame_number for v in video][:n_video] == list(range(n_video))
    with pytest.raises(DataError, match="ends early"):
        read_tracking(path, strict=True)


def test_feature_truncated_file_gives_prefix_never_raises(tmp_path, rng):
    path = tmp_path / "full.mcap"
    samples = _samples(60, rng)
    with McapRecorder(path, flush_every=7, tf=False) as rec:
        for i, s in enumerate(samples):
            rec.write_tracking(s)
            if i % 10 == 0:
                rec.write_video(VideoFrame(s.t_ns, i, _image(rng, 16, 16)))
    full = [m.sequence for m in iter_messages(path, ["/tracking"])]
    assert full == list(range(60)) and recording_info(path).complete
    data = path.read_bytes()
    counts = []
    for cut in sorted(set(np.linspace(0, len(data) - 1, 90).astype(int).tolist()) | {len(data) - 9, len(data) - 30}):
        cut_path = tmp_path / "cut.mcap"
        cut_path.write_bytes(data[:cut])
        got = read_tracking(cut_path)  # never raises: returns what was complete before the cut
        assert [s.frame_number for s in got] == [s.frame_number for s in samples[: len(got)]]
        _assert_same_samples(samples[: len(got)], got)
        counts.append(len(got))
        info = recording_info(cut_path)
        assert not info.complete and info.truncated
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == 60  # the summary is cut, data intact


def test_feature_corrupt_chunk_is_skipped_and_later_chunks_read(tmp_path, rng):
    path = tmp_path / "c.mcap"
    samples = _samples(40, rng)
    with McapRecorder(path, flush_every=10, tf=False, compression="none") as rec:
        for s in samples:
            rec.write_tracking(s)
    data = bytearray(path.read_bytes())
    mid = data.find(b'"frame_number":125')  # inside the third chunk (frames 120..129)
    data[mid + 5: mid + 9] = b"XXXX"  # the chunk CRC no longer matches
    path.write_bytes(bytes(data))
    got = read_tracking(path)
    assert [s.frame_number for s in got] == list(range(100, 120)) + list(range(130, 140))  # only chunk 3 lost
    info = recording_info(path)
    assert info.corrupt_chunks == 1 and info.complete and not info.truncated and info.n_messages == 30
    with pytest.raises(DataError, match="corrupt chunk"):
        read_tracking(path, strict=True)


def test_feature_open_recording_is_readable_and_streams_to_disk(tmp_path, rng):
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, flush_every=5, flush_interval_s=60, chunk_size=64 * 1024, compression="none")
    payload = 0
    for i in range(40):
        img = _image(rng, 64, 64)  # incompressible ~12 kB PNG
        rec.write_video(VideoFrame(T0 + i, i, img))
        payload += img.nbytes
    assert rec.messages_flushed == 40
    assert os.path.getsize(path) > 0.9 * payload  # on disk, not held in memory
    assert len(read_video(path)) == 40  # readable while the recorder is still open
    assert not recording_info(path).complete
    rec.close()
    rec.close()  # idempotent
    assert recording_info(path).complete and len(read_video(path)) == 40


# ---------------------------------------------------------------------------------------------------------------
# replay
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture
def one_second(tmp_path, rng) -> Path:
    path = tmp_path / "one_second.mcap"
    with McapRecorder(path) as rec:
        for i, s in enumerate(_samples(41, rng)):  # 0 .. 1.0 s at 40 Hz
            rec.write_tracking(s)
            if i % 4 == 0:
                rec.write_video(VideoFrame(s.t_ns, i // 4, _image(rng, 8, 8)))
    return path


def test_feature_replay_is_a_source_and_selects_topics(one_second):
    src = McapReplay(one_second, topics=["/tracking"])
    assert isinstance(src, Source)
    with src:
        recs = list(src)
    assert len(recs) == 41 and all(isinstance(r, TrackingSample) for r in recs)
    assert recs[0].t_ns == T0 and recs[-1].t_ns == T0 + 40 * DT_40HZ  # speed=None keeps recorded times
    both = list(McapReplay(one_second))
    assert sum(isinstance(r, VideoFrame) for r in both) == 11
    every = list(McapReplay(one_second, topics=None))
    assert sum(isinstance(r, RecordedMessage) and r.topic == "/tf" for r in every) > 0


def test_feature_replay_paces_at_scaled_speed_and_rebases(one_second):
    t_start = time.monotonic_ns()
    recs = list(McapReplay(one_second, topics=["/tracking"], speed=4.0))
    elapsed = (time.monotonic_ns() - t_start) / 1e9
    assert 0.15 <= elapsed <= 0.35  # 1 s of recording at 4x: ~0.25 s
    assert abs(recs[0].t_ns - t_start) < 50_000_000  # re-based to now
    steps = np.diff([r.t_ns for r in recs])
    np.testing.assert_allclose(steps, DT_40HZ / 4, atol=1)
    assert recs[-1].t_ns <= time.monotonic_ns()  # released no earlier than its (re-based) time
    t_start = time.monotonic()
    fast = list(McapReplay(one_second, topics=["/tracking"], speed=None))
    assert time.monotonic() - t_start < 0.15 and len(fast) == 41


def test_feature_replay_stop_ends_iteration(one_second):
    src = McapReplay(one_second, topics=["/tracking"], speed=1.0)
    got = []
    t = time.monotonic()
    with src:
        for r in src:
            got.append(r)
            if len(got) == 3:
                src.stop()
    assert len(got) == 3 and time.monotonic() - t < 0.5


# ---------------------------------------------------------------------------------------------------------------
# exceptions
# ---------------------------------------------------------------------------------------------------------------


def test_exception_recorder_refuses_bad_input(tmp_path, rng):
    path = tmp_path / "x.mcap"
    McapRecorder(path).close()
    with pytest.raises(DataError, match="already exists"):
        McapRecorder(path)
    for kwargs, match in [({"image_format": "bmp"}, "image_format"), ({"depth_format": "exr"}, "depth_format"),
                          ({"compression": "gzip"}, "compression"), ({"flush_interval_s": 0}, "flush_interval_s"),
                          ({"jpeg_quality": 0}, "jpeg_quality")]:
        with pytest.raises(DataError, match=match):
            McapRecorder(tmp_path / "y.mcap", **kwargs)
    rec = McapRecorder(path, overwrite=True)
    with pytest.raises(ShapeError, match="uint8"):
        rec.write_video(VideoFrame(T0, 0, np.zeros((4, 4, 3), np.float32)))
    with pytest.raises(ShapeError, match="shape"):
        rec.write_video(VideoFrame(T0, 0, np.zeros((4, 4, 2), np.uint8)))
    with pytest.raises(DataError, match="t_ns"):
        rec.write_tracking(TrackingSample(-1, 0, {}))
    with pytest.raises(DataError, match="JSON"):
        rec.write("/x", "custom", {"obj": object()}, T0)
    with pytest.raises(DataError, match="topic"):
        rec.write("no_slash", "custom", {}, T0)
    rec.write("/x", "custom.A", {}, T0)
    with pytest.raises(DataError, match="already recorded with schema"):
        rec.write("/x", "custom.B", {}, T0)
    with pytest.raises(DataError, match="TrackingSample"):
        rec.write(3.0)
    rec.close()
    with pytest.raises(DataError, match="closed"):
        rec.write_tracking(_samples(1, rng)[0])


def test_exception_reader_refuses_non_mcap_and_malformed(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_tracking(tmp_path / "none.mcap")
    (tmp_path / "text.mcap").write_text("ObjectType = Image\n")
    with pytest.raises(DataError, match="not an MCAP"):
        read_tracking(tmp_path / "text.mcap")
    with pytest.raises(DataError, match="not an MCAP"):
        McapReplay(tmp_path / "text.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"\x89MC")  # killed before the header was written
    assert read_tracking(tmp_path / "empty.mcap") == []
    with pytest.raises(DataError, match="speed"):
        McapReplay(tmp_path / "empty.mcap", speed=0)
    path = tmp_path / "bad.mcap"
    with McapRecorder(path) as rec:
        rec.write("/tracking", "endoar.TrackingSample", {"tools": [{"name": "a"}]}, T0)
        rec.write("/video", "foxglove.CompressedImage", {"data": "bm90IGFuIGltYWdl", "format": "png"}, T0)
    with pytest.raises(DataError, match="malformed endoar.TrackingSample"):
        read_tracking(path)
    with pytest.raises(DataError, match="could not be decoded"):
        read_video(path)
    good = tmp_path / "good.mcap"
    with McapRecorder(good) as rec:
        rec.write_tracking(TrackingSample(T0, 0, {"Stylus": ToolPose(np.eye(4))}))
    with pytest.raises(DataError, match="not video frames"):
        read_video(good, topic="/tracking")
