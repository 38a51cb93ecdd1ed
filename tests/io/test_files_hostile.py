"""Issue 11, file inputs: crafted MCAP and PLUS files must not exhaust memory or CPU (class 6), read files outside
their folder (class 8), lose intact chunks after one flipped byte (class 10), refuse PLUS tracker-only files
(class 11), or pass non-rigid poses as OK (class 2, file part). Every file is built in the test."""

from __future__ import annotations

import json
import struct
import time
import tracemalloc
import zlib

import numpy as np
import pytest
import zstandard

from endoar.errors import DataError
from endoar.geometry.transforms import make_transform
from endoar.io import mcap as mcap_io
from endoar.io.convert import convert, read_tracking_any
from endoar.io.mcap import McapRecorder, McapReplay, iter_messages, read_tracking, recording_info
from endoar.io.plus import read_plus, write_plus
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample

T0 = 5_000_000_000
MAGIC = b"\x89MCAP0\r\n"


# ---------------------------------------------------------------------------------------------------------------
# hand-made MCAP records
# ---------------------------------------------------------------------------------------------------------------


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _schema(sid: int, name: str) -> bytes:
    return _rec(0x03, struct.pack("<H", sid) + _str(name) + _str("jsonschema") + struct.pack("<I", 2) + b"{}")


def _channel(cid: int, sid: int, topic: str) -> bytes:
    return _rec(0x04, struct.pack("<HH", cid, sid) + _str(topic) + _str("json") + struct.pack("<I", 0))


def _message(cid: int, seq: int, t: int, payload: dict) -> bytes:
    return _rec(0x05, struct.pack("<HIQQ", cid, seq, t, t) + json.dumps(payload).encode())


def _chunk(records: bytes, compression: str = "", declared: int | None = None, crc: int | None = None,
           data: bytes | None = None) -> bytes:
    if data is None:
        data = zstandard.compress(records) if compression == "zstd" else records
    body = struct.pack("<QQQI", 0, 0, len(records) if declared is None else declared,
                       zlib.crc32(records) if crc is None else crc)
    body += _str(compression) + struct.pack("<Q", len(data)) + data
    return _rec(0x06, body)


def _header() -> bytes:
    return MAGIC + _rec(0x01, _str("") + _str("test"))


def _tracking_payload(i: int, matrix=None, status: str = "OK") -> dict:
    m = np.eye(4) if matrix is None else np.asarray(matrix, float)
    if matrix is None:
        m[:3, 3] = [i, 2 * i, 3 * i]
    return {"t_ns": T0 + i, "frame_number": i, "tools": [{"name": "Stylus", "status": status, "quality": None,
                                                             "tracker_from_tool": m.ravel().tolist()}]}


def _chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    """(offset, record length incl. the 9-byte header) of every top-level chunk of a well-formed file."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos, 9 + length))
        if op == 0x02:
            break
        pos += 9 + length
    return out


def _recording(path, n: int = 50, per_chunk: int = 10, compression: str = "zstd") -> None:
    with McapRecorder(path, flush_every=per_chunk, tf=False, compression=compression) as rec:
        for i in range(n):
            pose = np.eye(4)
            pose[:3, 3] = [i, 0.5 * i, -i]
            rec.write_tracking(TrackingSample(T0 + i * 25_000_000, i, {"Stylus": ToolPose(pose)}))


def _peak_mib(fn) -> tuple[float, object]:
    tracemalloc.start()
    try:
        out = fn()
    except Exception as exc:  # noqa: BLE001 - returned for the test to inspect
        out = exc
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20, out


# ---------------------------------------------------------------------------------------------------------------
# class 6: MCAP decompression bombs
# ---------------------------------------------------------------------------------------------------------------


def test_exception_chunk_claiming_60_gib_is_refused_without_allocating(tmp_path):
    path = tmp_path / "claim.mcap"
    records = _schema(1, "endoar.TrackingSample") + _channel(1, 1, "/tracking") + _message(1, 0, T0, _tracking_payload(0))
    path.write_bytes(_header() + _chunk(records, "zstd", declared=60 << 30))
    t = time.monotonic()
    peak, err = _peak_mib(lambda: read_tracking(path))
    assert isinstance(err, DataError) and "claims 64424509440 bytes" in str(err) and "\n" not in str(err)
    assert peak < 8 and time.monotonic() - t < 1.0


def test_exception_zstd_bomb_of_1_gib_zeros_is_refused_fast_and_small(tmp_path):
    cctx = zstandard.ZstdCompressor(level=1)
    zeros = b"\0" * (64 << 20)
    one = cctx.compress(zeros)  # 64 MiB of zeros, within the per-chunk allowance (CHUNK_FREE_BYTES)
    del zeros
    path = tmp_path / "bomb.mcap"
    chunk = _chunk(b"", "zstd", declared=64 << 20, crc=0, data=one)
    path.write_bytes(_header() + chunk * 16)  # 16 chunks: 1 GiB of zeros from a file of a few kB
    assert path.stat().st_size < 100_000
    t = time.monotonic()
    peak, err = _peak_mib(lambda: read_tracking(path))
    elapsed = time.monotonic() - t
    # the file total is capped at max(FILE_FREE_BYTES, MAX_FILE_RATIO x size) = 512 MiB: refused at chunk 9
    assert isinstance(err, DataError) and "more than 536870912 bytes in all" in str(err)
    assert elapsed < 5.0
    assert peak < 64 + 1 + 8  # one chunk's output at a time (bounded streaming read), never the 1 GiB


def test_exception_one_chunk_of_1_gib_zeros_is_refused_by_its_claim(tmp_path):
    path = tmp_path / "one.mcap"
    data = zstandard.ZstdCompressor(level=1).compress(b"\0" * (1 << 20))  # what it holds does not matter
    path.write_bytes(_header() + _chunk(b"", "zstd", declared=1 << 30, crc=0, data=data))
    with pytest.raises(DataError, match=r"limit 67108864 bytes per chunk"):
        read_tracking(path)


def test_feature_chunk_lying_small_expands_no_further_than_its_claim(tmp_path):
    """A chunk that says 1 kB but holds 256 MiB of zeros: decompression stops after 1 kB + 1; the chunk is corrupt."""
    cctx = zstandard.ZstdCompressor(level=1, write_content_size=False)
    data = cctx.compress(b"\0" * (256 << 20))
    good = _schema(1, "endoar.TrackingSample") + _channel(1, 1, "/tracking") + _message(1, 0, T0, _tracking_payload(0))
    path = tmp_path / "lie.mcap"
    path.write_bytes(_header() + _chunk(good) + _chunk(b"", "zstd", declared=1000, crc=0, data=data)
                     + _chunk(_message(1, 1, T0 + 1, _tracking_payload(1))))
    status: dict = {}
    peak, got = _peak_mib(lambda: [m.sequence for m in iter_messages(path, status=status)])
    assert got == [0, 1] and status["corrupt_chunks"] == 1 and status["truncated"]  # no footer
    assert peak < 8


def test_exception_message_count_is_capped_relative_to_the_file(tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_io, "MESSAGES_FREE", 100)
    records = _schema(1, "x") + _channel(1, 1, "/x") + b"".join(_message(1, i, T0 + i, {}) for i in range(150))
    path = tmp_path / "many.mcap"
    path.write_bytes(_header() + _chunk(records, "zstd"))
    size = path.stat().st_size
    assert size // mcap_io.BYTES_PER_MESSAGE < 100
    with pytest.raises(DataError, match="more than 100 messages"):
        list(iter_messages(path))


def test_exception_record_over_the_file_or_the_absolute_limit(tmp_path, monkeypatch):
    path = tmp_path / "big.mcap"
    body = _channel(1, 1, "/x")[9:]
    path.write_bytes(_header() + struct.pack("<BQ", 0x04, 1 << 40) + body)  # length past the end: truncated
    status: dict = {}
    assert list(iter_messages(path, status=status)) == [] and status["truncated"]
    monkeypatch.setattr(mcap_io, "MAX_RECORD_BYTES", 10)
    path.write_bytes(_header() + _channel(1, 1, "/x"))
    with pytest.raises(DataError, match="limit 10"):
        list(iter_messages(path))


# ---------------------------------------------------------------------------------------------------------------
# class 10: chunk-by-chunk recovery
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("closed", [True, False])
def test_feature_flipped_byte_in_first_chunk_loses_only_that_chunk(tmp_path, closed):
    path = tmp_path / "r.mcap"
    _recording(path)
    data = bytearray(path.read_bytes())
    chunks = _chunk_offsets(bytes(data))
    assert len(chunks) == 5
    if not closed:  # a killed recorder: no summary, the channels come from the endoar.channels metadata
        data = data[: chunks[-1][0] + chunks[-1][1]]
    off, length = chunks[0]
    data[off + length // 2] ^= 0x5A  # inside the compressed records of the first chunk
    path.write_bytes(bytes(data))
    got = read_tracking(path)
    assert [s.frame_number for s in got] == list(range(10, 50))  # the 4 intact chunks, every sample
    info = recording_info(path)
    assert info.corrupt_chunks == 1 and info.truncated is (not closed) and info.complete is closed
    with McapReplay(path, topics=["/tracking"]) as src:
        assert sum(1 for _ in src) == 40
    assert src.corrupt_chunks == 1 and src.truncated is (not closed)


def test_feature_flip_anywhere_in_a_chunk_never_loses_other_chunks(tmp_path):
    path = tmp_path / "r.mcap"
    _recording(path, n=40, compression="none")
    clean = path.read_bytes()
    chunks = _chunk_offsets(clean)
    off, length = chunks[1]  # frames 10..19
    positions = sorted(set(np.linspace(off, off + length - 1, 60).astype(int).tolist()) | set(range(off, off + 50)))
    size_field = range(off + 9 + 16, off + 9 + 24)  # the chunk's uncompressed-size claim
    for p in positions:
        data = bytearray(clean)
        data[p] ^= 0xFF
        path.write_bytes(bytes(data))
        if p in size_field[3:]:  # a claim over MAX_CHUNK_BYTES is refused, never allocated (class 6 wins)
            with pytest.raises(DataError, match="claims"):
                read_tracking(path)
            continue
        numbers = [s.frame_number for s in read_tracking(path)]  # never raises
        others = list(range(0, 10)) + list(range(20, 40))
        assert numbers in (others[:10] + list(range(10, 20)) + others[10:], others), p


def test_feature_corrupt_outer_length_resyncs_at_the_next_chunk(tmp_path):
    path = tmp_path / "r.mcap"
    _recording(path)
    data = bytearray(path.read_bytes())
    off, _ = _chunk_offsets(bytes(data))[0]
    data[off + 1] ^= 0x3C  # low byte of the first chunk's record length
    path.write_bytes(bytes(data))
    status: dict = {}
    got = [m.payload["frame_number"] for m in iter_messages(path, ["/tracking"], status=status)]
    assert got == list(range(10, 50)) and status["corrupt_chunks"] == 1 and status["complete"]


def test_feature_truncated_file_is_reported(tmp_path):
    path = tmp_path / "r.mcap"
    _recording(path)
    data = path.read_bytes()
    off, length = _chunk_offsets(data)[3]
    path.write_bytes(data[: off + length // 2])  # cut inside chunk 4: chunks 1..3 intact
    info = recording_info(path)
    assert info.truncated and not info.complete and info.corrupt_chunks == 0 and info.topics["/tracking"] == 30
    assert info.to_dict()["corrupt_chunks"] == 0


# ---------------------------------------------------------------------------------------------------------------
# class 2 (file part): non-rigid poses in MCAP and PLUS files
# ---------------------------------------------------------------------------------------------------------------

SCALED = np.diag([3.0, 3.0, 3.0, 1.0])
BAD_ROW = np.eye(4)
BAD_ROW[3] = [0.0, 0.0, 1.0, 1.0]


@pytest.mark.parametrize("matrix", [SCALED, BAD_ROW], ids=["scaled", "last_row"])
def test_feature_non_rigid_mcap_pose_written_as_ok_reads_invalid(tmp_path, matrix):
    path = tmp_path / "n.mcap"
    with McapRecorder(path, tf=False) as rec:  # a foreign writer: status OK on a scaled matrix
        rec.write("/tracking", "endoar.TrackingSample", _tracking_payload(0), T0)
        rec.write("/tracking", "endoar.TrackingSample", _tracking_payload(1, matrix), T0 + 1)
    got = read_tracking(path)
    assert [s.tools["Stylus"].status for s in got] == [ToolStatus.OK, ToolStatus.INVALID]
    with pytest.raises(DataError, match=r"1 of 2 samples hold a non-rigid pose .* frame 1, tool 'Stylus'"):
        convert(path, tmp_path / "n.tum")
    assert not (tmp_path / "n.tum").exists()


PLUS_HEAD = """\
ObjectType = Image
NDims = 3
AnatomicalOrientation = RAI
BinaryData = True
BinaryDataByteOrderMSB = False
CenterOfRotation = 0 0 0
CompressedData = False
DimSize = 0 0 {n}
ElementSpacing = 1 1 1
ElementType = {etype}
Offset = 0 0 0
TransformMatrix = 1 0 0 0 1 0 0 0 1
UltrasoundImageOrientation = MF
"""


def _plus_frames(matrices) -> str:
    lines = []
    for i, m in enumerate(matrices):
        pre = f"Seq_Frame{i:04d}_"
        lines += [f"{pre}FrameNumber = {i}", f"{pre}ImageStatus = INVALID",
                  f"{pre}StylusToTrackerTransform = {' '.join(repr(float(v)) for v in np.ravel(m))}",
                  f"{pre}StylusToTrackerTransformStatus = OK", f"{pre}Timestamp = {10 + 0.025 * i:.3f}"]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("matrix", [SCALED, BAD_ROW], ids=["scaled", "last_row"])
def test_feature_non_rigid_plus_pose_reads_invalid_and_convert_refuses(tmp_path, matrix):
    path = tmp_path / "n.igs.mha"
    ok = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    path.write_text(PLUS_HEAD.format(n=3, etype="MET_UCHAR") + _plus_frames([ok, matrix, ok]) + "ElementDataFile = LOCAL\n")
    got = read_plus(path).samples
    assert [s.tools["StylusToTracker"].status for s in got] == [ToolStatus.OK, ToolStatus.INVALID, ToolStatus.OK]
    for out in ("n.tum", "n.mcap"):
        with pytest.raises(DataError, match="1 of 3 samples hold a non-rigid pose"):
            convert(path, tmp_path / out)


# ---------------------------------------------------------------------------------------------------------------
# class 11: PLUS tracker-only files
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("etype", ["MET_OTHER", "MET_UCHAR"])
def test_feature_plus_tracker_only_file_reads(tmp_path, etype):
    path = tmp_path / "t.igs.mha"
    poses = [make_transform(np.eye(3), [i, 0.0, -i]) for i in range(4)]
    path.write_text(PLUS_HEAD.format(n=4, etype=etype) + _plus_frames(poses) + "ElementDataFile = LOCAL\n")
    seq = read_plus(path)
    assert len(seq.samples) == 4 and seq.images is None and seq.video_frames() == []
    np.testing.assert_array_equal([s.tools["StylusToTracker"].tracker_from_tool[0, 3] for s in seq.samples], [0, 1, 2, 3])
    assert [s.t_ns for s in seq.samples] == [10_000_000_000, 10_025_000_000, 10_050_000_000, 10_075_000_000]
    assert len(read_tracking_any(path)) == 4
    res = convert(path, tmp_path / "t.tum")
    assert res.n_written == 4


def test_exception_plus_met_other_with_unknown_type_and_pixels_refused(tmp_path):
    path = tmp_path / "t.igs.mha"
    text = PLUS_HEAD.format(n=1, etype="MET_QUATERNION").replace("DimSize = 0 0 1", "DimSize = 2 2 1")
    path.write_text(text + _plus_frames([np.eye(4)]) + "ElementDataFile = LOCAL\n" + "\0" * 4)
    with pytest.raises(DataError, match="unsupported ElementType 'MET_QUATERNION'"):
        read_plus(path)


# ---------------------------------------------------------------------------------------------------------------
# class 8: ElementDataFile outside the header's folder
# ---------------------------------------------------------------------------------------------------------------


def _detached(tmp_path, source: str) -> object:
    head = PLUS_HEAD.format(n=1, etype="MET_UCHAR").replace("DimSize = 0 0 1", "DimSize = 4 2 1")
    (tmp_path / "h").mkdir(exist_ok=True)
    path = tmp_path / "h" / "s.mhd"
    path.write_text(head + _plus_frames([np.eye(4)]).replace("INVALID", "OK") + f"ElementDataFile = {source}\n")
    return path


def test_exception_element_data_file_outside_the_folder_is_refused(tmp_path):
    secret = tmp_path / "secret.raw"
    secret.write_bytes(bytes(range(8)))
    for source, match in [(str(secret), "absolute path"), ("/etc/passwd", "absolute path"),
                          ("../secret.raw", "outside the header's folder"), ("sub/../../secret.raw", "outside"),
                          ("LIST", "lists/patterns"), ("s%03d.raw 0 1 1", "lists/patterns")]:
        with pytest.raises(DataError, match=match):
            read_plus(_detached(tmp_path, source))
    link = tmp_path / "h" / "link.raw"
    link.symlink_to(secret)  # a link inside the folder pointing out of it
    with pytest.raises(DataError, match="outside the header's folder"):
        read_plus(_detached(tmp_path, "link.raw"))


def test_feature_element_data_file_next_to_the_header_is_read(tmp_path):
    path = _detached(tmp_path, "pixels.raw")
    (tmp_path / "h" / "pixels.raw").write_bytes(bytes(range(8)))
    seq = read_plus(path)
    np.testing.assert_array_equal(seq.images[0], np.arange(8, dtype=np.uint8).reshape(2, 4))


# ---------------------------------------------------------------------------------------------------------------
# class 6: PLUS pixel data limits
# ---------------------------------------------------------------------------------------------------------------


def _compressed_plus(tmp_path, dims: str, payload: bytes) -> object:
    path = tmp_path / "z.igs.mha"
    n = int(dims.split()[-1])
    head = PLUS_HEAD.format(n=n, etype="MET_UCHAR").replace(f"DimSize = 0 0 {n}", f"DimSize = {dims}")
    head = head.replace("CompressedData = False", f"CompressedData = True\nCompressedDataSize = {len(payload)}")
    frames = _plus_frames([np.eye(4)] * n).replace("INVALID", "OK")
    path.write_bytes((head + frames + "ElementDataFile = LOCAL\n").encode() + payload)
    return path


def test_exception_compressed_plus_bomb_is_refused_before_inflating(tmp_path):
    zeros = zlib.compress(b"\0" * (4 << 20), 9)  # ~4 kB that would inflate to 4 MiB, declared as 1 GiB of pixels
    path = _compressed_plus(tmp_path, "1024 1024 1024", zeros)
    t = time.monotonic()
    peak, err = _peak_mib(lambda: read_plus(path))
    assert isinstance(err, DataError) and "would expand to 1073741824 bytes" in str(err)
    assert peak < 8 and time.monotonic() - t < 2.0
    path = _compressed_plus(tmp_path, "2048 2048 300", zeros)  # 1.2 GB of pixels: over MAX_PIXEL_BYTES
    with pytest.raises(DataError, match="over the limit of 1073741824"):
        read_plus(path)


def test_feature_compressed_plus_inflates_no_more_than_declared(tmp_path):
    """Compressed data holding 32 MiB for a header that declares 4 kB: only 4 kB are ever produced."""
    path = _compressed_plus(tmp_path, "64 64 1", zlib.compress(bytes(range(256)) * (128 << 10), 1))
    peak, seq = _peak_mib(lambda: read_plus(path))
    assert seq.images.shape == (1, 64, 64) and peak < 8
    np.testing.assert_array_equal(seq.images[0].ravel()[:256], np.arange(256))


def test_exception_plus_header_without_end_is_bounded(tmp_path, monkeypatch):
    from endoar.io import plus as plus_io

    monkeypatch.setattr(plus_io, "MAX_LINE_BYTES", 1000)
    path = tmp_path / "l.igs.mha"
    path.write_bytes(b"ObjectType = Image\nNDims = 3\n" + b"x" * 5000)
    with pytest.raises(DataError, match="longer than 1000 bytes"):
        read_plus(path)
    monkeypatch.setattr(plus_io, "MAX_HEADER_BYTES", 2000)
    path.write_bytes(b"ObjectType = Image\n" + b"A = 1\n" * 1000)
    with pytest.raises(DataError, match="header longer than 2000 bytes"):
        read_plus(path)


def test_feature_write_plus_keeps_invalid_status(tmp_path):
    s = TrackingSample(T0, 0, {"Stylus": ToolPose(SCALED)})
    assert s.tools["Stylus"].status is ToolStatus.INVALID
    path = write_plus(tmp_path / "w.igs.mha", [s])
    assert "StylusToTrackerTransformStatus = INVALID" in path.read_text()
    assert read_plus(path).samples[0].tools["StylusToTracker"].status is ToolStatus.MISSING
