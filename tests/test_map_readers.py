"""Tests of the safe building-file readers (KML/KMZ, GeoJSON, GeoPackage)."""

from __future__ import annotations

import json
import logging
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.maps.readers import BuildingFileError, read_buildings

LOGGER = "urbannav_gtsam.maps"

KML_HEAD = '<?xml version="1.0" encoding="UTF-8"?>\n'
KML_OPEN = '<kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
KML_CLOSE = "</Document></kml>"

# one GNSS_RUMS-style extruded roof outline (absolute altitude 58 m) near TST
RUMS_PLACEMARK = """
<Placemark><name>b1</name><LineString><extrude>1</extrude><altitudeMode>absolute</altitudeMode>
<coordinates>114.1772,22.2984,58 114.1775,22.2981,58 114.1779,22.2985,58 114.1777,22.2988,58 114.1772,22.2984,58
</coordinates></LineString></Placemark>"""

# walls + roof drawn as separate polygons, plus a floor with the same outline; holes in the roof
POLYGON_PLACEMARK = """
<Placemark><name>tower</name><MultiGeometry>
 <Polygon><altitudeMode>absolute</altitudeMode><outerBoundaryIs><LinearRing><coordinates>
  0.0,0.0,10 0.001,0.0,10 0.001,0.0,90 0.0,0.0,90 0.0,0.0,10</coordinates></LinearRing></outerBoundaryIs></Polygon>
 <Polygon><altitudeMode>absolute</altitudeMode><outerBoundaryIs><LinearRing><coordinates>
  0.0,0.0,10 0.001,0.0,10 0.001,0.001,10 0.0,0.001,10 0.0,0.0,10</coordinates></LinearRing></outerBoundaryIs></Polygon>
 <Polygon><altitudeMode>absolute</altitudeMode>
  <outerBoundaryIs><LinearRing><coordinates>
  0.0,0.0,90 0.001,0.0,90 0.001,0.001,90.5 0.0,0.001,90 0.0,0.0,90</coordinates></LinearRing></outerBoundaryIs>
  <innerBoundaryIs><LinearRing><coordinates>
  0.0004,0.0004,90 0.0006,0.0004,90 0.0006,0.0006,90 0.0004,0.0006,90 0.0004,0.0004,90</coordinates></LinearRing></innerBoundaryIs>
 </Polygon>
</MultiGeometry></Placemark>"""


def _kml(tmp_path: Path, body: str, name: str = "t.kml") -> Path:
    path = tmp_path / name
    path.write_text(KML_HEAD + KML_OPEN + body + KML_CLOSE, encoding="utf-8")
    return path


def _square(x0: float, y0: float, d: float = 0.0005) -> list[list[float]]:
    return [[x0, y0], [x0 + d, y0], [x0 + d, y0 + d], [x0, y0 + d], [x0, y0]]


def _geojson(tmp_path: Path, features: list[dict], name: str = "b.geojson") -> Path:
    path = tmp_path / name
    path.write_text(
        json.dumps({"type": "FeatureCollection", "features": features}), encoding="utf-8"
    )
    return path


def _feature(coords: list, props: dict, kind: str = "Polygon") -> dict:
    return {
        "type": "Feature",
        "geometry": {"type": kind, "coordinates": coords},
        "properties": props,
    }


# --------------------------------------------------------------------------- real data


def test_real_tst_kml(shared_data: Path) -> None:
    path = shared_data / "urbannav_hk_tst_20190428" / "buildings" / "tst_buildings.kml"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    buildings = read_buildings(path)
    assert len(buildings) == 39  # every Placemark (one ring each); b7a's ring is closed within 3 cm
    tops = np.array([b.top_m for b in buildings])
    assert np.all(np.isfinite(tops)) and tops.min() > 10.0 and tops.max() < 250.0
    assert all(
        not b.relative for b in buildings
    )  # altitudeMode absolute: HK mean-sea-level heights
    centroids = np.array([b.footprint_lonlat.centroid.coords[0] for b in buildings])
    assert np.allclose(centroids.mean(axis=0), [114.17, 22.30], atol=0.02)
    assert all(b.footprint_lonlat.is_valid and b.footprint_lonlat.area > 0 for b in buildings)
    assert buildings[0].source == "tst_buildings.kml:0" and buildings[0].name == "b17"


def test_real_shibuya_gpkg(shared_data: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = shared_data / "plateau_shibuya" / "shibuya_buildings.gpkg"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        buildings = read_buildings(path)
    # 802 features; 9 carry the PLATEAU sentinel measuredHeight -9999 and are skipped
    assert 780 <= len(buildings) <= 802
    assert sum("-9999" in r.getMessage() for r in caplog.records) == 802 - len(buildings)
    assert all(b.relative for b in buildings)
    tops = np.array([b.top_m for b in buildings])
    assert np.all(np.isfinite(tops)) and tops.min() > 0 and tops.max() < 400
    # GDAL traditional GIS order: x = lon, y = lat, although EPSG:6668 declares lat/lon
    centroids = np.array([b.footprint_lonlat.centroid.coords[0] for b in buildings])
    assert np.allclose(centroids.mean(axis=0), [139.70, 35.66], atol=0.01)
    assert not buildings[0].footprint_lonlat.has_z


# --------------------------------------------------------------------------- good synthetic input


def test_kml_linestring_roof(tmp_path: Path) -> None:
    (b,) = read_buildings(_kml(tmp_path, RUMS_PLACEMARK))
    assert b.top_m == 58.0 and b.relative is False and b.name == "b1" and b.source == "t.kml:0"
    assert b.footprint_lonlat.bounds[0] == pytest.approx(114.1772)


def test_kml_polygons_walls_floor_roof_and_holes(tmp_path: Path) -> None:
    buildings = read_buildings(_kml(tmp_path, POLYGON_PLACEMARK))
    assert len(buildings) == 1  # wall (zero area) and floor (covered by the roof) dropped
    (b,) = buildings
    assert b.top_m == 90.5 and not b.relative
    assert len(b.footprint_lonlat.interiors) == 1


def test_kml_relative_and_clamped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rel = RUMS_PLACEMARK.replace("absolute", "relativeToGround")
    clamped = RUMS_PLACEMARK.replace("<altitudeMode>absolute</altitudeMode>", "")
    with_data = clamped.replace(
        "<name>b1</name>",
        '<name>b3</name><ExtendedData><Data name="height"><value>12.5</value></Data></ExtendedData>',
    )
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        buildings = read_buildings(_kml(tmp_path, rel + clamped + with_data))
    assert [(b.top_m, b.relative, b.source) for b in buildings] == [
        (58.0, True, "t.kml:0"),
        (12.5, True, "t.kml:2"),
    ]
    assert any(
        "t.kml:1" in r.getMessage() and "no height known" in r.getMessage() for r in caplog.records
    )


def test_kmz(tmp_path: Path) -> None:
    path = tmp_path / "b.kmz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("doc.kml", KML_HEAD + KML_OPEN + RUMS_PLACEMARK + KML_CLOSE)
    (b,) = read_buildings(path)
    assert b.top_m == 58.0 and b.source == "b.kmz:0"


def test_geojson_roundtrip(tmp_path: Path) -> None:
    features = [
        _feature([_square(139.70, 35.66)], {"height": 30.0, "name": "a"}),
        _feature(
            [[_square(139.71, 35.66)], [_square(139.72, 35.66)]],
            {"measuredHeight": "12 m"},
            "MultiPolygon",
        ),
        _feature([_square(139.73, 35.66)], {"roof_altitude": 75.0}),
    ]
    buildings = read_buildings(_geojson(tmp_path, features))
    assert [(b.top_m, b.relative, b.source) for b in buildings] == [
        (30.0, True, "b.geojson:0"),
        (12.0, True, "b.geojson:1"),
        (12.0, True, "b.geojson:1"),
        (75.0, False, "b.geojson:2"),
    ]
    assert buildings[0].name == "a"
    assert buildings[0].footprint_lonlat.bounds == pytest.approx((139.70, 35.66, 139.7005, 35.6605))
    only = read_buildings(_geojson(tmp_path, features), height_field="roof_altitude")
    assert len(only) == 1 and only[0].top_m == 75.0


def test_geojson_projected_crs_is_reprojected(tmp_path: Path) -> None:
    x, y = 12_557_000.0, 2_547_000.0  # EPSG:3857 near TST (114.80 E, 22.30 N)
    ring = [[x, y], [x + 50, y], [x + 50, y + 50], [x, y + 50], [x, y]]
    path = tmp_path / "m.geojson"
    doc = {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "EPSG:3857"}},
        "features": [_feature([ring], {"height": 20})],
    }
    path.write_text(json.dumps(doc), encoding="utf-8")
    (b,) = read_buildings(path)
    lon, lat = b.footprint_lonlat.centroid.coords[0]
    assert 112 < lon < 116 and 21 < lat < 24


# --------------------------------------------------------------------------- hostile / malformed input


def test_missing_file_and_bad_suffix(tmp_path: Path) -> None:
    with pytest.raises(BuildingFileError, match="nope.kml"):
        read_buildings(tmp_path / "nope.kml")
    other = tmp_path / "b.shp"
    other.write_bytes(b"x")
    with pytest.raises(BuildingFileError, match="unsupported suffix"):
        read_buildings(other)


def test_truncated_kml(tmp_path: Path) -> None:
    text = KML_HEAD + KML_OPEN + RUMS_PLACEMARK + KML_CLOSE
    path = tmp_path / "trunc.kml"
    path.write_text(text[: len(text) // 2], encoding="utf-8")
    with pytest.raises(BuildingFileError, match=r"trunc\.kml: line \d+, column \d+: malformed XML"):
        read_buildings(path)
    path.write_text("this is not xml", encoding="utf-8")
    with pytest.raises(BuildingFileError, match="malformed XML"):
        read_buildings(path)


_BILLION_LAUGHS = '<!ENTITY lol "lol">' + "".join(
    f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">' for i in range(1, 10)
)


@pytest.mark.parametrize(
    ("name", "entities", "use"),
    [
        ("bomb", _BILLION_LAUGHS, "&lol9;"),
        ("xxe", '<!ENTITY xxe SYSTEM "file:///etc/passwd">', "&xxe;"),
    ],
    ids=["billion_laughs", "external_entity"],
)
def test_dtd_attacks_refused(tmp_path: Path, name: str, entities: str, use: str) -> None:
    """An XML bomb and an external entity are both refused before any expansion."""
    path = tmp_path / f"{name}.kml"
    path.write_text(
        KML_HEAD
        + f"<!DOCTYPE kml [{entities}]>"
        + KML_OPEN
        + f"<name>{use}</name>"
        + RUMS_PLACEMARK
        + KML_CLOSE,
        encoding="utf-8",
    )
    with pytest.raises(BuildingFileError, match=rf"{name}\.kml.*refused for safety"):
        read_buildings(path)


def test_malformed_geojson(tmp_path: Path) -> None:
    path = tmp_path / "bad.geojson"
    path.write_text('{"type": "FeatureCollection",\n "features": [', encoding="utf-8")
    with pytest.raises(
        BuildingFileError, match=r"bad\.geojson: line 2, column \d+: malformed JSON"
    ):
        read_buildings(path)
    path.write_text("[1, 2, 3]", encoding="utf-8")
    with pytest.raises(BuildingFileError, match="not a GeoJSON FeatureCollection"):
        read_buildings(path)
    path.write_text('{"type": "FeatureCollection", "features": {"a": 1}}', encoding="utf-8")
    with pytest.raises(BuildingFileError, match="'features' is not a list"):
        read_buildings(path)


def test_random_bytes_gpkg(tmp_path: Path) -> None:
    path = tmp_path / "noise.gpkg"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(BuildingFileError, match=r"noise\.gpkg.*not a GeoPackage"):
        read_buildings(path)
    path.write_bytes(b"SQLite format 3\x00" + np.random.default_rng(1).bytes(4096))
    with pytest.raises(BuildingFileError, match=r"noise\.gpkg"):
        read_buildings(path)


def test_bowtie_repaired_with_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bowtie = [[0.0, 0.0], [0.001, 0.001], [0.001, 0.0], [0.0, 0.001], [0.0, 0.0]]
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        buildings = read_buildings(_geojson(tmp_path, [_feature([bowtie], {"height": 10})]))
    assert len(buildings) == 2  # the two triangles of the bowtie
    assert all(b.footprint_lonlat.is_valid and b.source == "b.geojson:0" for b in buildings)
    assert sum(b.footprint_lonlat.area for b in buildings) == pytest.approx(0.5e-6)
    assert any(
        "b.geojson:0" in r.getMessage() and "repaired" in r.getMessage() for r in caplog.records
    )


def test_bad_features_skipped_with_warnings(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    good = _feature([_square(0.0, 0.0)], {"height": 10})
    zero_area = _feature([[[0.0, 0.0], [0.001, 0.0], [0.002, 0.0], [0.0, 0.0]]], {"height": 10})
    two_vertices = _feature([[[0.0, 0.0], [0.001, 0.0], [0.0, 0.0], [0.0, 0.0]]], {"height": 10})
    nan_height = _feature([_square(0.01, 0.0)], {"height": math.nan})
    absurd = _feature([_square(0.02, 0.0)], {"height": 5000})
    negative = _feature([_square(0.03, 0.0)], {"height": -9999})
    no_height = _feature([_square(0.04, 0.0)], {"storeys": 3})
    nan_coord = _feature(
        [[[0.0, 0.0], [math.nan, 0.0], [0.001, 0.001], [0.0, 0.0]]], {"height": 10}
    )
    point = {
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": [0, 0]},
        "properties": {"height": 1},
    }
    feats = [
        good,
        zero_area,
        two_vertices,
        nan_height,
        absurd,
        negative,
        no_height,
        nan_coord,
        point,
    ]
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        buildings = read_buildings(_geojson(tmp_path, feats))  # json.dumps writes NaN literals
    assert [b.source for b in buildings] == ["b.geojson:0"]
    messages = " | ".join(r.getMessage() for r in caplog.records)
    for i, needle in [
        (1, "area ~0"),
        (2, "fewer than 3 distinct"),
        (3, "not a finite"),
        (4, "outside"),
        (5, "outside"),
        (6, "no height property"),
        (7, "NaN"),
        (8, "Point"),
    ]:
        assert f"b.geojson:{i}: skipped" in messages and needle in messages, (i, needle)


def test_all_bad_file_raises(tmp_path: Path) -> None:
    feats = [
        _feature([_square(0.0, 0.0)], {"height": math.nan}),
        _feature([[[0.0, 0.0], [0.001, 0.0], [0.002, 0.0], [0.0, 0.0]]], {"height": 10}),
    ]
    with pytest.raises(BuildingFileError, match=r"allbad\.geojson: no usable building"):
        read_buildings(_geojson(tmp_path, feats, "allbad.geojson"))
    with pytest.raises(BuildingFileError, match="no usable building"):
        read_buildings(
            _kml(tmp_path, RUMS_PLACEMARK.replace("absolute", "clampToGround"), "clamped.kml")
        )


def test_oversized_geojson_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from urbannav_gtsam.maps import readers

    monkeypatch.setattr(readers, "MAX_FILE_BYTES", 100)
    path = _geojson(tmp_path, [_feature([_square(0.0, 0.0)], {"height": 10})] * 5, "big.geojson")
    with pytest.raises(BuildingFileError, match=r"big\.geojson.*limit"):
        read_buildings(path)


def test_projected_multipolygon_gpkg(tmp_path: Path) -> None:
    import pyogrio.raw
    import shapely
    from pyproj import Transformer

    x, y = Transformer.from_crs(4326, 32654, always_xy=True).transform(139.70, 35.66)  # UTM 54N [m]
    a = shapely.box(x, y, x + 20, y + 20)
    b = shapely.box(x + 50, y, x + 70, y + 30)
    geoms = np.array(
        [
            shapely.to_wkb(shapely.MultiPolygon([a, b])),
            shapely.to_wkb(shapely.box(x, y + 60, x + 9, y + 69)),
        ],
        dtype=object,
    )
    path = tmp_path / "utm.gpkg"
    pyogrio.raw.write(
        path,
        geoms,
        [np.array([25.0, 8.0]), np.array([1, 2])],
        ["bldg_h", "id"],
        geometry_type="MultiPolygon",
        crs="EPSG:32654",
        layer="blds",
        driver="GPKG",
    )
    with pytest.raises(BuildingFileError, match="no height field"):
        read_buildings(path)
    with pytest.raises(BuildingFileError, match="layer 'nope' not found"):
        read_buildings(path, height_field="bldg_h", layer="nope")
    buildings = read_buildings(path, height_field="bldg_h", layer="blds")
    assert [(bl.top_m, bl.relative, bl.source) for bl in buildings] == [
        (25.0, True, "utm.gpkg:0"),
        (25.0, True, "utm.gpkg:0"),
        (8.0, True, "utm.gpkg:1"),
    ]
    lon, lat = buildings[0].footprint_lonlat.bounds[:2]  # the box's (x, y) corner, back in lon/lat
    assert lon == pytest.approx(139.70, abs=1e-5) and lat == pytest.approx(35.66, abs=1e-5)
