"""3D Slicer markups: hand-written files in Slicer's exact formats (LPS and RAS), round trips and refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endoar.errors import DataError, ShapeError
from endoar.io.markups import Markup, read_markups, write_fcsv, write_markups_json

# the same two points known in both frames: LPS (x, y, z) is RAS (-x, -y, z)
POINTS_LPS_MM = np.array([[10.5, -20.25, 30.0], [-3.0, 4.0, -5.5]])
POINTS_RAS_MM = np.array([[-10.5, 20.25, 30.0], [3.0, -4.0, -5.5]])

SLICER_JSON = """{
    "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
    "markups": [
        {
            "type": "Fiducial",
            "coordinateSystem": "%(system)s",
            "coordinateUnits": "mm",
            "locked": false,
            "fixedNumberOfControlPoints": false,
            "labelFormat": "%%N-%%d",
            "lastUsedControlPointNumber": 3,
            "controlPoints": [
                {
                    "id": "1",
                    "label": "F-1",
                    "description": "nasion",
                    "associatedNodeID": "vtkMRMLScalarVolumeNode1",
                    "position": [%(p0)s],
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": true,
                    "locked": false,
                    "visibility": true,
                    "positionStatus": "defined"
                },
                {
                    "id": "2",
                    "label": "F-2",
                    "description": "",
                    "associatedNodeID": "",
                    "position": [0.0, 0.0, 0.0],
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": true,
                    "locked": false,
                    "visibility": true,
                    "positionStatus": "undefined"
                },
                {
                    "id": "3",
                    "label": "F-3",
                    "description": "",
                    "associatedNodeID": "",
                    "position": [%(p1)s],
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": false,
                    "locked": true,
                    "visibility": true,
                    "positionStatus": "defined"
                }
            ],
            "measurements": [],
            "display": {
                "visibility": true,
                "opacity": 1.0,
                "color": [0.4, 1.0, 1.0],
                "selectedColor": [1.0, 0.5, 0.5],
                "glyphType": "Sphere3D",
                "glyphScale": 1.0
            }
        }
    ]
}
"""


def slicer_json(system: str, points: np.ndarray) -> str:
    return SLICER_JSON % {"system": system, "p0": _csv(points[0], ", "), "p1": _csv(points[1], ", ")}


def _csv(values, sep: str = ",") -> str:
    return sep.join(repr(float(v)) for v in values)


FCSV_411_RAS = """# Markups fiducial file version = 4.11
# CoordinateSystem = RAS
# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID
1,-10.5,20.25,30,0,0,0,1,1,1,0,F-1,nasion,vtkMRMLScalarVolumeNode1
2,3,-4,-5.5,0,0,0,1,1,0,1,"tip, left",,
"""

FCSV_OLD_NUMERIC = """# Markups fiducial file version = 4.6
# CoordinateSystem = %s
# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID
vtkMRMLMarkupsFiducialNode_0,%s,0,0,0,1,1,1,0,F-1,,
vtkMRMLMarkupsFiducialNode_1,%s,0,0,0,1,1,1,0,F-2,,
"""


@pytest.mark.parametrize("system, points", [("LPS", POINTS_LPS_MM), ("RAS", POINTS_RAS_MM)])
def test_feature_slicer_json_reads_to_lps(tmp_path, system, points):
    path = tmp_path / "landmarks.mrk.json"
    path.write_text(slicer_json(system, points))
    (m,) = read_markups(path)
    assert m.name == "landmarks" and m.kind == "points"
    assert m.labels == ("F-1", "F-3") and m.descriptions == ("nasion", "")
    np.testing.assert_array_equal(m.points_lps_mm, POINTS_LPS_MM)
    assert m.n_skipped == 1  # the undefined F-2 is skipped, not read as (0, 0, 0)


# the minimal example of Slicer's markups JSON documentation (markups-schema-v1.0.0), coordinateSystem set to RAS and a
# first point at R 10 mm, A 20 mm, S 30 mm added before the documented ones
SLICER_SCHEMA_EXAMPLE_RAS = """{
    "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.0.json#",
    "markups": [
        {
            "type": "Fiducial",
            "coordinateSystem": "RAS",
            "controlPoints": [
                { "label": "R10", "position": [10.0, 20.0, 30.0] },
                { "label": "F-1", "position": [-53.388409961685827, -73.33572796934868, 0.0] },
                { "label": "F-2", "position": [49.8682950191571, -88.58955938697324, 0.0] },
                { "label": "F-3", "position": [-25.22749042145594, 59.255268199233726, 0.0] }
            ]
        }
    ]
}
"""


def test_feature_slicer_schema_example_ras_point_at_r10_is_at_l_minus_10(tmp_path):
    path = tmp_path / "example.mrk.json"
    path.write_text(SLICER_SCHEMA_EXAMPLE_RAS)
    (m,) = read_markups(path)
    assert m.kind == "points" and m.labels == ("R10", "F-1", "F-2", "F-3")
    # a point at R 10 mm is at L -10 mm; A 20 mm is P -20 mm; S unchanged
    np.testing.assert_array_equal(m.points_lps_mm[0], [-10.0, -20.0, 30.0])
    np.testing.assert_array_equal(m.points_lps_mm[1:], [[53.388409961685827, 73.33572796934868, 0.0],
                                                        [-49.8682950191571, 88.58955938697324, 0.0],
                                                        [25.22749042145594, -59.255268199233726, 0.0]])


def test_feature_fcsv_411_ras_reads_to_lps(tmp_path):
    path = tmp_path / "pts.fcsv"
    path.write_text(FCSV_411_RAS)
    (m,) = read_markups(path)
    assert m.name == "pts" and m.kind == "points"
    assert m.labels == ("F-1", "tip, left")
    np.testing.assert_array_equal(m.points_lps_mm, POINTS_LPS_MM)


@pytest.mark.parametrize("code, points", [("0", POINTS_RAS_MM), ("1", POINTS_LPS_MM)])
def test_feature_fcsv_old_numeric_coordinate_system(tmp_path, code, points):
    path = tmp_path / "old.fcsv"
    path.write_text(FCSV_OLD_NUMERIC % (code, _csv(points[0]), _csv(points[1])))
    (m,) = read_markups(path)
    np.testing.assert_array_equal(m.points_lps_mm, POINTS_LPS_MM)


def test_feature_fcsv_without_coordinate_header_is_ras(tmp_path):
    path = tmp_path / "legacy.fcsv"
    lines = [ln for ln in FCSV_411_RAS.splitlines() if "CoordinateSystem" not in ln]
    path.write_text("\n".join(lines) + "\n")
    np.testing.assert_array_equal(read_markups(path)[0].points_lps_mm, POINTS_LPS_MM)


def _random_markups(rng) -> list[Markup]:
    return [
        Markup("targets", "points", ("a", "b, c", "d"), rng.normal(0, 50, (3, 3)), ("x", "", "y")),
        Markup("path", "curve", tuple(f"C-{i}" for i in range(5)), rng.normal(0, 50, (5, 3))),
        Markup("rim", "closed_curve", ("r0", "r1", "r2", "r3"), rng.normal(0, 50, (4, 3))),
        Markup("ruler", "line", ("L-1", "L-2"), rng.normal(0, 50, (2, 3))),
        Markup("empty", "points", (), np.zeros((0, 3))),
    ]


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_feature_json_write_read_round_trip_is_exact(tmp_path, rng, system):
    markups = _random_markups(rng)
    path = write_markups_json(markups, tmp_path / "scene.mrk.json", coordinate_system=system)
    doc = json.loads(path.read_text())
    assert "markups-schema-v1.0.3" in doc["@schema"]
    assert [e["coordinateSystem"] for e in doc["markups"]] == [system] * 5
    assert doc["markups"][1]["type"] == "Curve" and doc["markups"][0]["controlPoints"][0]["positionStatus"] == "defined"
    first_written = np.array(doc["markups"][0]["controlPoints"][0]["position"])
    sign = np.array([-1.0, -1.0, 1.0]) if system == "RAS" else np.ones(3)
    np.testing.assert_array_equal(first_written, sign * markups[0].points_lps_mm[0])
    back = read_markups(path)
    assert [b.name for b in back] == [m.name for m in markups]
    for b, m in zip(back, markups):
        assert (b.kind, b.labels, b.descriptions, b.n_skipped) == (m.kind, m.labels, m.descriptions, 0)
        np.testing.assert_array_equal(b.points_lps_mm, m.points_lps_mm)


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_feature_fcsv_write_read_round_trip_is_exact(tmp_path, rng, system):
    m = _random_markups(rng)[0]
    path = write_fcsv(m, tmp_path / "targets.fcsv", coordinate_system=system)
    assert f"# CoordinateSystem = {system}\n" in path.read_text()
    (back,) = read_markups(path)
    assert back.labels == m.labels and back.descriptions == m.descriptions and back.name == "targets"
    np.testing.assert_array_equal(back.points_lps_mm, m.points_lps_mm)


def test_exception_fcsv_writes_point_lists_only(tmp_path, rng):
    with pytest.raises(ValueError, match="point lists only"):
        write_fcsv(_random_markups(rng)[1], tmp_path / "curve.fcsv")
    with pytest.raises(ValueError, match="coordinate_system"):
        write_markups_json(_random_markups(rng), tmp_path / "x.mrk.json", coordinate_system="IJK")


def _entry(**overrides) -> dict:
    entry = json.loads(slicer_json("LPS", POINTS_LPS_MM))["markups"][0]
    entry.update(overrides)
    return entry


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not JSON"),
        (json.dumps({"@schema": "x", "points": []}), "no 'markups' list"),
        (
            json.dumps({"markups": [{k: v for k, v in _entry().items() if k != "controlPoints"}]}),
            "missing controlPoints",
        ),
        (json.dumps({"markups": [_entry(coordinateSystem="IJK")]}), "unknown coordinate system 'IJK'"),
        (json.dumps({"markups": [_entry(coordinateUnits="um")]}), "coordinateUnits 'um'"),
        (json.dumps({"markups": [_entry(type="ROI")]}), "markup type 'ROI' is not supported"),
        (
            json.dumps({"markups": [_entry(controlPoints=[{"label": "F-1", "position": [1.0, 2.0]}])]}),
            r"controlPoints\[0\]: position must be 3 numbers",
        ),
        (
            '{"markups": [{"type": "Fiducial", "controlPoints": [{"position": [1.0, NaN, 3.0]}]}]}',
            r"controlPoints\[0\]: position is not finite",
        ),
        (
            json.dumps({"markups": [_entry(controlPoints=[{"position": [1, "a", 2]}])]}),
            "position is not numeric",
        ),
        (
            json.dumps({"markups": [_entry(controlPoints=[{"position": [1, 2, 3], "positionStatus": "maybe"}])]}),
            "unknown positionStatus",
        ),
    ],
)
def test_exception_malformed_json_names_file_and_problem(tmp_path, content, message):
    path = tmp_path / "bad.mrk.json"
    path.write_text(content)
    with pytest.raises(DataError, match=message) as info:
        read_markups(path)
    assert "bad.mrk.json" in str(info.value)


@pytest.mark.parametrize(
    "content, message",
    [
        ("# CoordinateSystem = 2\n1,0,0,0,0,0,0,1,1,1,0,F-1,,\n", "unknown coordinate system '2'"),
        ("# CoordinateSystem = LPS\n1,0,inf,0,0,0,0,1,1,1,0,F-1,,\n", "line 2: position is not finite"),
        ("# CoordinateSystem = LPS\n1,0,abc,0,0,0,0,1,1,1,0,F-1,,\n", "line 2: position is not numeric"),
        ("# CoordinateSystem = LPS\n1,0,0\n", "line 2: expected 14 comma-separated columns"),
    ],
)
def test_exception_malformed_fcsv_names_file_and_problem(tmp_path, content, message):
    path = tmp_path / "bad.fcsv"
    path.write_text(content)
    with pytest.raises(DataError, match=message) as info:
        read_markups(path)
    assert "bad.fcsv" in str(info.value)


def test_exception_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(DataError, match="nothing.mrk.json: file not found"):
        read_markups(tmp_path / "nothing.mrk.json")
    (tmp_path / "pts.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match="unknown markups format"):
        read_markups(tmp_path / "pts.txt")


def test_exception_markup_refuses_bad_values():
    with pytest.raises(ShapeError, match="points_lps_mm"):
        Markup("m", "points", ("a",), np.array([[1.0, np.nan, 2.0]]))
    with pytest.raises(ShapeError, match="labels"):
        Markup("m", "points", ("a", "b"), np.zeros((1, 3)))
    with pytest.raises(ShapeError, match="kind"):
        Markup("m", "roi", ("a",), np.zeros((1, 3)))  # type: ignore[arg-type]
