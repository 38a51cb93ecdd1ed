"""Issue 11 over the CLI: replay / convert / register acquire on crafted files; exit 2 with one stderr line."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.io.mcap import McapRecorder
from endoar.io.plus import write_plus
from endoar.streams.records import ToolPose, TrackingSample
from test_acquisition import TIP, pointer_session  # tests/registration is on sys.path via conftest

T0 = 5_000_000_000
LANDMARKS = np.array([[0, 0, 0], [30, 5, 2], [15, 40, -5], [-20, 25, 10], [-10, -15, 20], [25, -20, 30]], float)


def _ok(capsys, argv) -> dict:
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def _fails(capsys, argv, needle: str) -> str:
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and needle in err, (code, err)
    return err


def _recording(path, n=50, per_chunk=10) -> list[tuple[int, int]]:
    with McapRecorder(path, flush_every=per_chunk, tf=False) as rec:
        for i in range(n):
            pose = np.eye(4)
            pose[:3, 3] = [i, 0, 0]
            rec.write_tracking(TrackingSample(T0 + i * 25_000_000, i, {"Stylus": ToolPose(pose)}))
    data, pos, chunks = path.read_bytes(), 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            chunks.append((pos, 9 + length))
        pos += 9 + length
    return chunks


def test_feature_replay_json_reports_corrupt_chunks_and_truncation(capsys, tmp_path):
    path = tmp_path / "r.mcap"
    chunks = _recording(path)
    clean = _ok(capsys, ["replay", str(path)])
    assert clean["n_samples"] == 50 and clean["truncated"] is False and clean["corrupt_chunks"] == 0
    data = bytearray(path.read_bytes())
    off, length = chunks[0]
    data[off + length // 2] ^= 0x01  # one flipped bit in the first chunk
    path.write_bytes(bytes(data))
    rep = _ok(capsys, ["replay", str(path)])
    assert rep["n_samples"] == 40 and rep["corrupt_chunks"] == 1 and rep["truncated"] is False
    assert rep["tools"]["Stylus"] == {"OK": 40} and rep["source"] == "mcap"  # existing keys kept
    path.write_bytes(bytes(data[: chunks[3][0] + 20]))  # and cut inside chunk 4
    cut = _ok(capsys, ["replay", str(path)])
    assert cut["n_samples"] == 20 and cut["corrupt_chunks"] == 1 and cut["truncated"] is True


def test_exception_replay_refuses_a_60_gib_chunk_claim(capsys, tmp_path):
    path = tmp_path / "r.mcap"
    off, _ = _recording(path, n=5)[0]
    data = bytearray(path.read_bytes())
    data[off + 9 + 16: off + 9 + 24] = struct.pack("<Q", 60 << 30)
    path.write_bytes(bytes(data))
    _fails(capsys, ["replay", str(path)], "claims 64424509440 bytes")
    _fails(capsys, ["convert", str(path), str(tmp_path / "r.tum")], "claims")


PLUS_HEAD = """\
ObjectType = Image
NDims = 3
BinaryData = True
BinaryDataByteOrderMSB = False
CompressedData = False
DimSize = 0 0 {n}
ElementSpacing = 1 1 1
ElementType = MET_OTHER
UltrasoundImageOrientation = MF
"""


def _plus_tracker_only(path, samples) -> None:
    """A tracker-only sequence as PLUS writes it: MET_OTHER, DimSize 0 0 N, ImageStatus INVALID, no pixels."""
    lines = [PLUS_HEAD.format(n=len(samples))]
    for i, s in enumerate(samples):
        pre = f"Seq_Frame{i:04d}_"
        lines.append(f"{pre}FrameNumber = {s.frame_number}\n{pre}ImageStatus = INVALID\n")
        for name, pose in s.tools.items():
            ok = pose.ok
            m = pose.tracker_from_tool if ok else np.eye(4)
            lines.append(f"{pre}{name}ToTrackerTransform = {' '.join(repr(float(v)) for v in m.ravel())}\n"
                         f"{pre}{name}ToTrackerTransformStatus = {'OK' if ok else 'INVALID'}\n")
        lines.append(f"{pre}Timestamp = {s.t_ns // 1_000_000_000}.{s.t_ns % 1_000_000_000:09d}\n")
    path.write_text("".join(lines) + "ElementDataFile = LOCAL\n")


def test_feature_plus_tracker_only_in_replay_convert_and_register_acquire(capsys, tmp_path, rng):
    times, ptr, ref = pointer_session(rng, LANDMARKS)
    samples = [TrackingSample(int(round(t * 1e9)), i, {"Stylus": ToolPose(p), "Reference": ToolPose(r)})
               for i, (t, p, r) in enumerate(zip(times, ptr, ref))]
    path = tmp_path / "tracker_only.igs.mha"
    _plus_tracker_only(path, samples)
    rep = _ok(capsys, ["replay", str(path)])
    assert rep["n_samples"] == len(samples) and rep["source"] == "mha" and rep["truncated"] is False
    conv = _ok(capsys, ["convert", str(path), str(tmp_path / "t.mcap")])
    assert conv["n_samples"] == len(samples)
    np.savetxt(tmp_path / "model.txt", LANDMARKS)
    acq = _ok(capsys, ["register", "acquire", str(path), "--pointer", "Stylus", "--reference", "Reference",
                       "--tip-mm", *map(str, TIP), "--model-points", str(tmp_path / "model.txt")])
    assert acq["n_dwells"] == 6 and acq["fre_mm"] < 0.15
    np.testing.assert_allclose(acq["fiducials_mm"], LANDMARKS, atol=0.2)


def test_exception_scaled_plus_pose_is_invalid_in_replay_and_refused_by_convert(capsys, tmp_path):
    path = tmp_path / "s.igs.mha"
    write_plus(path, [TrackingSample(T0 + i, i, {"Stylus": ToolPose(np.eye(4))}) for i in range(3)])
    text = path.read_text().replace("Seq_Frame0001_StylusToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                                    "Seq_Frame0001_StylusToTrackerTransform = 3 0 0 0 0 3 0 0 0 0 3 0 0 0 0 1")
    assert text != path.read_text()
    path.write_text(text)
    rep = _ok(capsys, ["replay", str(path)])
    assert rep["tools"]["StylusToTracker"] == {"OK": 2, "INVALID": 1}
    _fails(capsys, ["convert", str(path), str(tmp_path / "s.tum")], "1 of 3 samples hold a non-rigid pose")
    assert not (tmp_path / "s.tum").exists()


@pytest.mark.parametrize("source", ["/etc/passwd", "../outside.raw"])
def test_exception_plus_data_file_outside_folder_exit_2(capsys, tmp_path, source):
    (tmp_path / "h").mkdir()
    (tmp_path / "outside.raw").write_bytes(b"\0" * 16)
    path = tmp_path / "h" / "x.mhd"
    path.write_text(PLUS_HEAD.format(n=1).replace("MET_OTHER", "MET_UCHAR").replace("0 0 1", "4 4 1")
                    + "Seq_Frame0000_Timestamp = 1.0\nSeq_Frame0000_ImageStatus = OK\n"
                    + "Seq_Frame0000_StylusToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n"
                    + f"ElementDataFile = {source}\n")
    _fails(capsys, ["replay", str(path)], "pixel data file")
