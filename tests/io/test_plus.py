"""PLUS sequence files (.igs.mha / .igs.nrrd): a literal PLUS-style file, a PLUS-spec fixture generator, exact
round trips, the real all-NaN laparoscope pose, Slicer-reader compatibility and bad files (never a crash)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import DataError, ShapeError
from endoar.geometry.transforms import make_transform
from endoar.io.plus import read_plus, read_plus_tracking, split_transform_name, write_plus
from endoar.io.text import read_pose_files
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample

LAPAROSCOPE = "scikit-surgerycalibration/tests/data/laparoscope_calibration/cbh-viking/snapshots-metal-1"

# As PLUS writes a tracking-only sequence (vtkPlusMetaImageSequenceIO: ObjectType and NDims first, fields in
# alphabetical order, DimSize/Kinds padded to 40 columns, frame fields alphabetical, ElementDataFile last).
PLUS_LITERAL = """\
ObjectType = Image
NDims = 3
AnatomicalOrientation = RAI
BinaryData = True
BinaryDataByteOrderMSB = False
CenterOfRotation = 0 0 0
CompressedData = False
DimSize = 0 0                          3
ElementNumberOfChannels = 1
ElementSpacing = 1 1 1
ElementType = MET_UCHAR
Kinds = domain domain                list
Offset = 0 0 0
TransformMatrix = 1 0 0 0 1 0 0 0 1
UltrasoundImageOrientation = MF
Seq_Frame0000_FrameNumber = 11
Seq_Frame0000_ReferenceToTrackerTransform = 1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1
Seq_Frame0000_ReferenceToTrackerTransformStatus = OK
Seq_Frame0000_StylusToReferenceTransform = 0 -1 0 1.5 1 0 0 -2.25 0 0 1 -300.125 0 0 0 1
Seq_Frame0000_StylusToReferenceTransformStatus = OK
Seq_Frame0000_Timestamp = 1634.275
Seq_Frame0000_UnfilteredTimestamp = 1634.281
Seq_Frame0001_FrameNumber = 12
Seq_Frame0001_ReferenceToTrackerTransform = 1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1
Seq_Frame0001_ReferenceToTrackerTransformStatus = OK
Seq_Frame0001_StylusToReferenceTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
Seq_Frame0001_StylusToReferenceTransformStatus = INVALID
Seq_Frame0001_Timestamp = 1634.325
Seq_Frame0001_UnfilteredTimestamp = 1634.331
Seq_Frame0002_FrameNumber = 13
Seq_Frame0002_ReferenceToTrackerTransform = nan nan nan nan nan nan nan nan nan nan nan nan nan nan nan nan
Seq_Frame0002_ReferenceToTrackerTransformStatus = OK
Seq_Frame0002_StylusToReferenceTransform = 0 -1 0 1.75 1 0 0 -2.5 0 0 1 -300.0 0 0 0 1
Seq_Frame0002_StylusToReferenceTransformStatus = OK
Seq_Frame0002_Timestamp = 1634.375
Seq_Frame0002_UnfilteredTimestamp = 1634.381
ElementDataFile = LOCAL
"""


def _plus_fixture(poses: dict[str, np.ndarray], statuses: dict[str, list[str]], times_s: list[str],
                  images: np.ndarray | None = None, nrrd: bool = False) -> bytes:
    """Independent writer following the PLUS sequence-file spec (not endoar's writer): alphabetical frame
    fields, '%.6f'-style numbers as PLUS prints them, images as (N, h, w) uint8 after the header."""
    n = len(times_s)
    h, w = (images.shape[1], images.shape[2]) if images is not None else (0, 0)
    sep = ":=" if nrrd else " = "
    frame = []
    for i in range(n):
        fields = {"FrameNumber": str(i), "Timestamp": times_s[i], "UnfilteredTimestamp": times_s[i]}
        if images is not None:
            fields["ImageStatus"] = "OK"
        for name, mats in poses.items():
            fields[f"{name}Transform"] = " ".join(f"{v:.6f}" for v in mats[i].ravel())
            fields[f"{name}TransformStatus"] = statuses[name][i]
        frame += [f"Seq_Frame{i:04d}_{k}{sep}{v}\n" for k, v in sorted(fields.items())]
    if nrrd:
        head = ["NRRD0004\n", "# Complete NRRD file format specification at:\n",
                "# http://teem.sourceforge.net/nrrd/format.html\n", "type: unsigned char\n", "dimension: 3\n",
                "space dimension: 2\n", f"sizes: {w} {h} {n}\n", "kinds: domain domain list\n", "endian: little\n",
                "encoding: raw\n", "space directions: (1,0) (0,1) none\n", "space origin: (0,0)\n"]
        text = "".join(head + frame) + "\n"
    else:
        head = ["ObjectType = Image\n", "NDims = 3\n", "BinaryData = True\n", "BinaryDataByteOrderMSB = False\n",
                "CompressedData = False\n", f"DimSize = {w} {h} {n}\n", "ElementType = MET_UCHAR\n",
                "Kinds = domain domain list\n", "UltrasoundImageOrientation = MF\n", "UltrasoundImageType = BRIGHTNESS\n"]
        text = "".join(head + frame) + "ElementDataFile = LOCAL\n"
    return text.encode() + (images.tobytes() if images is not None else b"")


def _random_poses(rng, n: int) -> np.ndarray:
    return np.stack([make_transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 150, 3))
                     for _ in range(n)])


def _samples(rng, n=7):
    statuses = [ToolStatus.OK, ToolStatus.MISSING, ToolStatus.OUT_OF_VOLUME, ToolStatus.DISTORTED]
    out = []
    for i in range(n):
        st = statuses[i % 4]
        stylus = ToolPose.missing() if st is ToolStatus.MISSING else ToolPose(_random_poses(rng, 1)[0], st,
                                                                               float(rng.uniform(0, 1)))
        tools = {"Stylus": stylus, "Reference": ToolPose(_random_poses(rng, 1)[0])}
        out.append(TrackingSample(1_234_567_890_123 + i * 25_000_001, 40 + i, tools, None if i % 2 else 0.1 * i))
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.t_ns, x.frame_number, x.device_time_s) == (y.t_ns, y.frame_number, y.device_time_s)
        assert list(x.tools) == list(y.tools)
        for k in x.tools:
            p, q = x.tools[k], y.tools[k]
            assert p.status is q.status
            np.testing.assert_allclose(q.tracker_from_tool, p.tracker_from_tool, rtol=0, atol=1e-12)
            assert (np.isnan(p.quality) and np.isnan(q.quality)) or p.quality == q.quality


# ---------------------------------------------------------------------------------------------------------------


def test_feature_reads_literal_plus_file(tmp_path):
    path = tmp_path / "TrackedStylus.igs.mha"
    path.write_text(PLUS_LITERAL)
    seq = read_plus(path)
    assert seq.tools == ("ReferenceToTracker", "StylusToReference")
    assert seq.images is None
    s0, s1, s2 = seq.samples
    assert [s.frame_number for s in seq.samples] == [11, 12, 13]
    assert [s.t_ns for s in seq.samples] == [1_634_275_000_000, 1_634_325_000_000, 1_634_375_000_000]
    reference_from_stylus = s0.tools["StylusToReference"].tracker_from_tool
    np.testing.assert_array_equal(reference_from_stylus[:3, 3], [1.5, -2.25, -300.125])
    np.testing.assert_array_equal(reference_from_stylus[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    # PLUS "AToB" maps A coordinates to B: the stylus x axis is the reference's y axis
    np.testing.assert_array_equal(reference_from_stylus @ [1, 0, 0, 1], [1.5, -1.25, -300.125, 1])
    assert s1.tools["StylusToReference"].status is ToolStatus.MISSING  # INVALID
    assert np.all(np.isnan(s1.tools["StylusToReference"].tracker_from_tool))
    assert s2.tools["ReferenceToTracker"].status is ToolStatus.MISSING  # NaN matrix with status OK
    assert s2.tools["StylusToReference"].ok
    assert seq.frame_fields[0]["UnfilteredTimestamp"] == "1634.281"
    assert seq.fields["UltrasoundImageOrientation"] == "MF"
    # with a reference: only <X>ToReference, tools named X
    only = read_plus_tracking(path, reference="Reference")
    assert list(only[0].tools) == ["Stylus"]
    np.testing.assert_array_equal(only[0].tools["Stylus"].tracker_from_tool, reference_from_stylus)
    assert list(read_plus_tracking(path, reference="Tracker")[0].tools) == ["Reference"]


@pytest.mark.parametrize("nrrd", [False, True])
def test_feature_fixture_generator_reads_and_round_trips(tmp_path, rng, nrrd):
    n = 6
    poses = {"StylusToReference": _random_poses(rng, n), "ProbeToReference": _random_poses(rng, n)}
    statuses = {"StylusToReference": ["OK", "OK", "INVALID", "OK", "OK", "OK"],
                "ProbeToReference": ["OK", "OUT_OF_VIEW", "OK", "MISSING", "OK", "OK"]}
    times = ["0.000000", "0.025000", "0.050000", "0.075000", "0.100000", "0.125000"]
    images = rng.integers(0, 256, (n, 12, 10), dtype=np.uint8)
    path = tmp_path / ("fixture.igs.nrrd" if nrrd else "fixture.igs.mha")
    path.write_bytes(_plus_fixture(poses, statuses, times, images, nrrd=nrrd))
    seq = read_plus(path)
    assert seq.tools == ("ProbeToReference", "StylusToReference")  # alphabetical, as in the file
    np.testing.assert_array_equal(seq.images, images)
    assert seq.image_ok.all()
    assert [s.t_ns for s in seq.samples] == [i * 25_000_000 for i in range(n)]
    for i, s in enumerate(seq.samples):
        for name in poses:
            st = statuses[name][i]
            pose = s.tools[name]
            if st == "OK":
                np.testing.assert_allclose(pose.tracker_from_tool, poses[name][i], atol=5e-7)  # 6 decimals
            elif st == "OUT_OF_VIEW":
                assert pose.status is ToolStatus.OUT_OF_VOLUME
            else:
                assert pose.status is ToolStatus.MISSING and np.all(np.isnan(pose.tracker_from_tool))
    out = tmp_path / ("again.igs.nrrd" if nrrd else "again.igs.mha")
    write_plus(out, seq.samples, images=seq.images)
    again = read_plus(out)
    _assert_same(seq.samples, again.samples)
    np.testing.assert_array_equal(again.images, images)


@pytest.mark.parametrize("suffix", [".igs.mha", ".igs.nrrd"])
@pytest.mark.parametrize("compress", [False, True])
def test_feature_write_read_round_trip_exact(tmp_path, rng, suffix, compress):
    samples = _samples(rng)
    rgb = rng.integers(0, 256, (len(samples), 9, 11, 3), dtype=np.uint8)
    path = write_plus(tmp_path / f"seq{suffix}", samples, images=rgb, reference="Tracker", compress=compress)
    seq = read_plus(path, reference="Tracker")
    _assert_same(samples, seq.samples)  # t_ns exact, poses 1e-12 (in fact bit-exact), statuses, quality
    np.testing.assert_array_equal(seq.images, rgb)
    assert read_plus(path).tools == ("StylusToTracker", "ReferenceToTracker")
    # grey images, one frame without an image
    grey = [rng.integers(0, 256, (5, 4), dtype=np.uint8) for _ in samples]
    grey[3] = None
    path = write_plus(tmp_path / f"grey{suffix}", samples, images=grey, compress=compress)
    seq = read_plus(path, reference="Tracker")
    assert seq.images.shape == (len(samples), 5, 4)
    assert seq.image_ok.tolist() == [True, True, True, False, True, True, True]
    assert len(seq.video_frames()) == 6
    np.testing.assert_array_equal(seq.images[0], grey[0])


def test_feature_real_laparoscope_nan_pose_flagged_missing(tmp_path, shared_data):
    files = sorted((shared_data / LAPAROSCOPE).glob("*/tracking_data.txt"))
    poses = read_pose_files(files, allow_nan=True)
    samples = [TrackingSample(i * 40_000_000, i, {"LaparoscopeToTracker": ToolPose(p)}) for i, p in enumerate(poses)]
    for suffix in (".igs.mha", ".igs.nrrd"):
        path = write_plus(tmp_path / f"lap{suffix}", samples)
        text = path.read_text()
        assert "Seq_Frame0004_LaparoscopeToTrackerTransformStatus" in text
        assert text.count("TransformStatus = INVALID" if suffix == ".igs.mha" else "TransformStatus:=INVALID") == 1
        back = read_plus_tracking(path)
        lost = [i for i, s in enumerate(back) if not s.tools["LaparoscopeToTracker"].ok]
        assert lost == [4]
        assert back[4].tools["LaparoscopeToTracker"].status is ToolStatus.MISSING
        for i, s in enumerate(back):
            if i != 4:
                np.testing.assert_allclose(s.tools["LaparoscopeToTracker"].tracker_from_tool, poses[i], rtol=0, atol=1e-12)


def test_feature_written_file_suits_plus_and_slicer_readers(tmp_path, rng):
    samples = _samples(rng, 3)
    mha = write_plus(tmp_path / "s.igs.mha", samples, reference="Reference")
    lines = mha.read_text().splitlines()
    assert lines[0] == "ObjectType = Image" and lines[1] == "NDims = 3" and lines[-1] == "ElementDataFile = LOCAL"
    fields = dict(ln.split(" = ", 1) for ln in lines)
    assert fields["DimSize"] == "0 0 3" and fields["Kinds"] == "domain domain list"
    assert fields["ElementType"] == "MET_UCHAR" and fields["UltrasoundImageOrientation"] == "MF"
    # 3D Slicer's reader: every frame field containing "Transform" but not "Status" must be 16 numbers
    for name, value in fields.items():
        if name.startswith("Seq_Frame") and "Transform" in name and "Status" not in name:
            assert len([float(v) for v in value.split()]) == 16
        if name.endswith("TransformStatus"):
            assert value in ("OK", "INVALID", "OUT_OF_VOLUME", "DISTORTED")
    assert "Seq_Frame0001_StylusToReferenceTransform" in fields and fields["Seq_Frame0001_StylusToReferenceTransformStatus"] == "INVALID"
    assert fields["Seq_Frame0001_StylusToReferenceTransform"] == "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
    nrrd = write_plus(tmp_path / "s.igs.nrrd", samples)
    header = nrrd.read_bytes().split(b"\n\n")[0].decode().splitlines()
    assert header[0] == "NRRD0004"
    assert all("#" not in ln for ln in header if not ln.startswith("#"))  # Slicer skips lines holding '#'
    assert any(ln.startswith("Seq_Frame0002_StylusToTrackerTransform:=") for ln in header)


def test_feature_slicer_file_without_final_newline_and_orientation_flip(tmp_path):
    path = tmp_path / "slicer.seq.mha"
    path.write_text(PLUS_LITERAL.rstrip("\n"))  # Slicer writes its ElementDataFile line without a newline
    assert len(read_plus_tracking(path)) == 3
    img = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    text = _plus_fixture({"AToB": np.stack([np.eye(4)] * 2)}, {"AToB": ["OK", "OK"]}, ["0", "1"], img)
    uf = tmp_path / "uf.igs.mha"
    uf.write_bytes(text.replace(b"UltrasoundImageOrientation = MF", b"UltrasoundImageOrientation = UF"))
    np.testing.assert_array_equal(read_plus(uf).images, img[:, :, ::-1])  # U(nmarked) F(ar) -> MF flips columns


def test_feature_split_transform_name():
    assert split_transform_name("StylusToReferenceTransform") == ("Stylus", "Reference")
    assert split_transform_name("ToolToTracker") == ("Tool", "Tracker")
    assert split_transform_name("StylusTipToStylus") == ("StylusTip", "Stylus")
    for bad in ("Stylus", "AToBToC", "Totem"):
        with pytest.raises(DataError, match="To"):
            split_transform_name(bad)


# ---------------------------------------------------------------------------------------------------------------
# bad files: a DataError naming the problem, or a flagged sample; never another exception
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.replace("ObjectType = Image", "ObjectType = Mesh"), "wrong header"),
        (lambda t: "garbage\n" + t, "wrong header"),
        (lambda t: t[: t.index("Seq_Frame0001_Timestamp") + 20], "truncated header"),
        (lambda t: t[: t.index("Seq_Frame0002_FrameNumber")], "Timestamp|missing fields"),
        (lambda t: t.replace("Seq_Frame0001_Timestamp = 1634.325\n", ""), "frame 1: missing field Timestamp"),
        (lambda t: t.replace("1634.325", "soon"), "Timestamp must be"),
        (lambda t: t.replace("0 -1 0 1.5 1 0 0 -2.25 0 0 1 -300.125 0 0 0 1", "0 -1 0 1.5 1 0 0"), "16 numbers"),
        (lambda t: t.replace("0 -1 0 1.5 1", "0 -1 0 abc 1"), "not a number"),
        (lambda t: t.replace("DimSize = 0 0                          3", "DimSize = 0 0 5"), "missing fields"),
        (lambda t: t.replace("DimSize = 0 0                          3", "DimSize = 0 0 2"), "beyond"),
        (lambda t: t.replace("DimSize = 0 0                          3", "DimSize = 0 x 3"), "DimSize"),
        (lambda t: t.replace("Kinds = domain domain                list", "Kinds = domain list"), "Kinds"),
        (lambda t: t.replace("Seq_Frame0001_FrameNumber = 12", "Seq_Frame0001_FrameNumber = twelve"), "FrameNumber"),
        (lambda t: t.replace("Seq_Frame", "Frame"), "no Seq_Frame fields"),
        (lambda t: "", "empty file"),
        (lambda t: t.replace("ElementNumberOfChannels = 1", "ElementNumberOfChannels = three"), "ElementNumberOfChannels"),
        (lambda t: t.replace("DimSize = 0 0                          3", "DimSize = 0 0 999999999999"), "missing fields"),
    ],
)
def test_exception_bad_mha_gives_data_error(tmp_path, edit, match):
    path = tmp_path / "bad.igs.mha"
    path.write_text(edit(PLUS_LITERAL))
    with pytest.raises(DataError, match=match):
        read_plus(path)


def test_exception_bad_pixels_and_arguments(tmp_path, rng):
    img = rng.integers(0, 256, (3, 6, 5), dtype=np.uint8)
    good = _plus_fixture({"AToB": np.stack([np.eye(4)] * 3)}, {"AToB": ["OK"] * 3}, ["0", "1", "2"], img)
    bad = tmp_path / "bad.igs.mha"
    bad.write_bytes(good[:-7])
    with pytest.raises(DataError, match="truncated pixel data"):
        read_plus(bad)
    bad.write_bytes(good.replace(b"ElementType = MET_UCHAR", b"ElementType = MET_QUATERNION"))
    with pytest.raises(DataError, match="ElementType"):
        read_plus(bad)
    head, _, pixels = good.partition(b"ElementDataFile = LOCAL\n")
    bad.write_bytes(head.replace(b"CompressedData = False", b"CompressedData = True") + b"ElementDataFile = LOCAL\n"
                    + zlib.compress(pixels)[:-10])
    with pytest.raises(DataError, match="compressed pixel data"):
        read_plus(bad)
    with pytest.raises(DataError, match="not found"):
        read_plus(tmp_path / "none.igs.mha")
    with pytest.raises(DataError, match="not a PLUS sequence"):
        read_plus(tmp_path / "x.csv")
    ok = tmp_path / "ok.igs.mha"
    ok.write_text(PLUS_LITERAL)
    with pytest.raises(DataError, match="no transform to reference 'World'"):
        read_plus(ok, reference="World")
    samples = _samples(rng, 3)
    with pytest.raises(DataError, match="at least one"):
        write_plus(tmp_path / "w.igs.mha", [])
    with pytest.raises(ShapeError, match="3 frames"):
        write_plus(tmp_path / "w.igs.mha", samples, images=img[:2])
    with pytest.raises(ShapeError, match="uint8"):
        write_plus(tmp_path / "w.igs.mha", samples, images=img.astype(np.float32))
    with pytest.raises(DataError, match="tool name"):
        write_plus(tmp_path / "w.igs.mha", [TrackingSample(0, 0, {"my tool": ToolPose(np.eye(4))})])
    with pytest.raises(DataError, match="detached"):
        write_plus(tmp_path / "w.mhd", samples)


def test_feature_old_status_words_and_windows_nan_are_flagged(tmp_path):
    text = (PLUS_LITERAL.replace("Seq_Frame0001_StylusToReferenceTransformStatus = INVALID",
                                 "Seq_Frame0001_StylusToReferenceTransformStatus = MISSING")
            .replace("nan nan nan nan", "-nan(ind) 1.#QNAN nan NaN")
            .replace("Seq_Frame0000_StylusToReferenceTransformStatus = OK\n", ""))  # no status: OK if finite
    path = tmp_path / "old.igs.mha"
    path.write_text(text)
    s0, s1, s2 = read_plus_tracking(path)
    assert s0.tools["StylusToReference"].ok
    assert s1.tools["StylusToReference"].status is ToolStatus.MISSING
    assert s2.tools["ReferenceToTracker"].status is ToolStatus.MISSING


def test_feature_every_truncation_and_random_corruption_never_crashes(tmp_path, rng):
    """reqs: no input file makes the reader raise anything but DataError."""
    img = rng.integers(0, 256, (3, 4, 4), dtype=np.uint8)
    poses = {"StylusToReference": _random_poses(rng, 3)}
    blobs = [PLUS_LITERAL.encode(),
             _plus_fixture(poses, {"StylusToReference": ["OK", "INVALID", "OK"]}, ["0", "0.5", "1"], img),
             _plus_fixture(poses, {"StylusToReference": ["OK", "INVALID", "OK"]}, ["0", "0.5", "1"], img, nrrd=True)]
    n_ok = n_err = 0
    for k, blob in enumerate(blobs):
        path = tmp_path / ("f.igs.nrrd" if k == 2 else "f.igs.mha")
        cases = [blob[:cut] for cut in range(0, len(blob), 7)]
        for _ in range(150):
            b = bytearray(blob)
            for pos in rng.integers(0, len(b), 3):
                b[pos] = int(rng.integers(0, 256))
            cases.append(bytes(b))
        for case in cases:
            path.write_bytes(case)
            try:
                seq = read_plus(path)
            except DataError:
                n_err += 1
                continue
            n_ok += 1
            for s in seq.samples:  # whatever is read is consistent: an OK pose is finite, a MISSING one all-NaN
                for pose in s.tools.values():
                    if pose.ok:
                        assert np.all(np.isfinite(pose.tracker_from_tool))
                    elif pose.status is ToolStatus.MISSING:
                        assert np.all(np.isnan(pose.tracker_from_tool))
    assert n_err > 100 and n_ok > 10
