"""Safe readers for 3D building files: KML/KMZ, GeoJSON and GeoPackage -> ``list[Building]``.

Frames and units of every result (see :class:`~urbannav_gtsam.maps.building.Building`):
footprints are shapely Polygons of (lon [deg], lat [deg]) on WGS84 (JGD2011 and other
ITRF-aligned geographic CRSs are passed through pyproj to EPSG:4326, which is a no-op for
them); projected CRSs are reprojected. ``top_m`` is a roof height in metres, either above
local ground (``relative=True``) or in the file's absolute vertical datum (``relative=False``,
e.g. Hong Kong mean-sea-level for the GNSS_RUMS KML); no datum offset is applied here.

Safety and hygiene rules, common to all formats:

* Input is never evaluated or unpickled. XML goes through ``defusedxml`` with DTDs forbidden
  (billion-laughs, entity expansion and external entities are refused); KML/KMZ/GeoJSON files
  larger than :data:`MAX_FILE_BYTES` are refused.
* Any unreadable or malformed file raises :class:`BuildingFileError`, which names the file and,
  where known, the line/column or the feature.
* Invalid polygons (self-intersections, bowties) are repaired with ``shapely.make_valid``; each
  polygonal part becomes its own Building (a warning names the source). Degenerate geometry
  (NaN/out-of-range coordinates, fewer than 3 distinct vertices, area ~0) and unusable heights
  (missing, non-finite, negative, > :data:`MAX_HEIGHT_M`, or relative height 0) are skipped
  with a warning on the ``urbannav_gtsam.maps`` logger.
* A file yielding no usable building raises :class:`BuildingFileError`.

``Building.source`` is ``f"{path.name}:{index}"`` with ``index`` the 0-based position of the
feature (KML Placemark, GeoJSON Feature, GeoPackage row) in file order; parts of one
multi-part feature share that source.
"""

from __future__ import annotations

import json
import logging
import math
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, ParseError

import defusedxml
import defusedxml.ElementTree as DET
import numpy as np
import shapely
import shapely.errors
from pyproj import CRS, Transformer
from shapely.geometry import Polygon, shape

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.maps.building import Building

logger = logging.getLogger("urbannav_gtsam.maps")

MAX_FILE_BYTES = 200 * 1024 * 1024
"""Largest KML/KMZ-member/GeoJSON file accepted [bytes]."""
MAX_HEIGHT_M = 1000.0
"""Heights above this [m] are treated as absurd (sentinels, unit errors) and skipped."""
MIN_AREA_DEG2 = 1e-12
"""Footprints smaller than this [deg^2] (about 0.01 m^2) count as zero-area."""
CLOSE_TOL_DEG = 1e-5
"""A KML LineString whose ends are this close [deg] (about 1 m) is a closed outline."""
ABSOLUTE_HEIGHT_FIELDS: tuple[str, ...] = ("roof_altitude", "absolute_height")
"""Property names (case-insensitive) whose value is an absolute height (``relative=False``);
every other height field is taken as above ground (``relative=True``)."""
HEIGHT_FIELDS: tuple[str, ...] = (
    "height",
    "measuredHeight",
    "building:height",
    "HEIGHT",
    "h",
    *ABSOLUTE_HEIGHT_FIELDS,
)
"""Property names tried, in order, when no ``height_field`` is given."""
BASE_FIELDS: tuple[str, ...] = ("min_height", "base_height")
"""GeoJSON property names of a raised structure's underside [m], in the height's sense (OSM's
``min_height``); absent: the building stands on the ground."""

_SQLITE_MAGIC = b"SQLite format 3\x00"


class BuildingFileError(UrbanNavError):
    """A building file could not be read; the message names the file (and line/feature)."""

    def __init__(self, path: Path | str, message: str, where: str | None = None) -> None:
        self.where = where
        text = f"{Path(path)}: {where}: {message}" if where else f"{Path(path)}: {message}"
        super().__init__(text, path=path)


def read_buildings(
    path: Path | str, *, height_field: str | None = None, layer: str | None = None
) -> list[Building]:
    """Read buildings from ``path``, dispatching on its suffix.

    ``.kml``/``.kmz``: GNSS_RUMS-style Placemarks (heights from coordinate altitudes [m]).
    ``.geojson``/``.json``: a FeatureCollection of (Multi)Polygons with a height property [m].
    ``.gpkg``: a GeoPackage layer (``layer`` or the first one) with a height field [m].
    ``height_field`` overrides the height property/field name (GeoJSON, GeoPackage, and the
    KML ``ExtendedData`` fallback). Raises :class:`BuildingFileError` on any failure.
    """
    path = Path(path)
    if not path.is_file():
        raise BuildingFileError(path, "file not found (or not a regular file)")
    suffix = path.suffix.lower()
    if suffix == ".kml":
        buildings = _read_kml_bytes(path, _read_limited(path), height_field)
    elif suffix == ".kmz":
        buildings = _read_kml_bytes(path, _read_kmz(path), height_field)
    elif suffix in (".geojson", ".json"):
        buildings = _read_geojson(path, height_field)
    elif suffix == ".gpkg":
        buildings = _read_gpkg(path, height_field, layer)
    else:
        raise BuildingFileError(
            path, f"unsupported suffix {suffix!r} (use .kml, .kmz, .geojson, .json, .gpkg)"
        )
    if not buildings:
        raise BuildingFileError(
            path, "no usable building in file (all features skipped, see warnings)"
        )
    return buildings


# --------------------------------------------------------------------------- shared hygiene


def _read_limited(path: Path) -> bytes:
    """The file's bytes, refusing files larger than :data:`MAX_FILE_BYTES`."""
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise BuildingFileError(
            path, f"file is {size} bytes, above the {MAX_FILE_BYTES}-byte limit"
        )
    return path.read_bytes()


def _check_height(value: Any, relative: bool, source: str) -> float | None:
    """``value`` as a finite height [m] within [0, MAX_HEIGHT_M], or None (with a warning)."""
    height: float | None = None
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        height = float(value)
    elif isinstance(value, str):
        text = value.strip().removesuffix("m").strip()
        try:
            height = float(text)
        except ValueError:
            height = None
    if height is None or not math.isfinite(height):
        logger.warning("%s: skipped, height %r is missing or not a finite number", source, value)
        return None
    if height < 0.0 or height > MAX_HEIGHT_M or (relative and height == 0.0):
        logger.warning(
            "%s: skipped, height %r m is outside (0, %g] m", source, height, MAX_HEIGHT_M
        )
        return None
    return height


def _clean_polygons(geom: shapely.Geometry, source: str) -> list[Polygon]:
    """Usable 2D lon/lat polygons of ``geom`` (Polygon or MultiPolygon, any z dropped).

    Each part is checked: finite coordinates within lon [-180, 180], lat [-90, 90] [deg], at
    least 3 distinct vertices, validity (repaired by ``make_valid`` with a warning, keeping
    only polygonal pieces) and area >= :data:`MIN_AREA_DEG2` [deg^2]. Bad parts are skipped
    with a warning.
    """
    out: list[Polygon] = []
    geom = shapely.force_2d(geom)
    for part in shapely.get_parts(geom):
        if not isinstance(part, Polygon):
            logger.warning(
                "%s: skipped a %s part (only polygons are buildings)", source, part.geom_type
            )
            continue
        xy = shapely.get_coordinates(part)
        if len(xy) == 0 or not np.all(np.isfinite(xy)):
            logger.warning("%s: skipped, polygon has NaN/inf or no coordinates", source)
            continue
        if np.any(np.abs(xy[:, 0]) > 180.0) or np.any(np.abs(xy[:, 1]) > 90.0):
            logger.warning("%s: skipped, coordinates are not lon/lat degrees", source)
            continue
        if len(np.unique(np.asarray(part.exterior.coords), axis=0)) < 3:
            logger.warning("%s: skipped, outer ring has fewer than 3 distinct vertices", source)
            continue
        pieces = [part]
        if not part.is_valid:
            reason = shapely.is_valid_reason(part)
            repaired = shapely.make_valid(part)
            pieces = [p for p in shapely.get_parts(repaired) if isinstance(p, Polygon)]
            # a GeometryCollection may nest MultiPolygons
            for p in shapely.get_parts(repaired):
                if p.geom_type == "MultiPolygon":
                    pieces.extend(shapely.get_parts(p))
            if not pieces:
                logger.warning("%s: skipped, degenerate polygon (area ~0, %s)", source, reason)
                continue
            logger.warning(
                "%s: repaired invalid polygon (%s) with make_valid -> %d polygon(s)",
                source,
                reason,
                len(pieces),
            )
        for piece in pieces:
            if piece.area < MIN_AREA_DEG2:
                logger.warning("%s: skipped, polygon area ~0 (%.3g deg^2)", source, piece.area)
                continue
            out.append(piece)
    return out


def _buildings(
    geom: shapely.Geometry,
    height: Any,
    relative: bool,
    name: str,
    source: str,
    label: str | None = None,
    base: Any = None,
) -> list[Building]:
    """One Building per usable polygon of ``geom``, all with roof ``height`` [m], or [].

    ``base`` [m] (same sense as ``height``; None: from the ground) is the underside of raised
    structures (decks, bridges); a base that is not a finite number in [0, height) is ignored
    with a warning. ``label`` (default ``source``) names the feature in warnings.
    """
    label = label or source
    top = _check_height(height, relative, label)
    if top is None:
        return []
    base_m: float | None = None
    if base is not None:
        try:
            base_m = float(base)
        except (TypeError, ValueError):
            base_m = math.nan
        if not (math.isfinite(base_m) and 0.0 <= base_m < top):
            logger.warning(
                "%s: base height %r ignored (not a number in [0, %.1f) m)", label, base, top
            )
            base_m = None
        elif base_m == 0.0:
            base_m = None  # on the ground: extruded from below ground like any other building
    return [
        Building(
            footprint_lonlat=poly,
            top_m=top,
            relative=relative,
            base_m=base_m,
            name=name,
            source=source,
        )
        for poly in _clean_polygons(geom, label)
    ]


def _to_lonlat(geoms: np.ndarray, crs: CRS | None, path: Path) -> np.ndarray:
    """``geoms`` reprojected to EPSG:4326 (lon, lat) [deg]; None CRS is taken as lon/lat.

    Input coordinates are in GDAL/GeoJSON traditional GIS order (x = easting/lon,
    y = northing/lat) even for CRSs whose EPSG axis order is lat/lon (EPSG:6668, 4326), hence
    ``always_xy=True``.
    """
    if crs is None:
        logger.warning("%s: no CRS given, assuming lon/lat degrees", path.name)
        return geoms
    if crs.equals(CRS.from_epsg(4326)) or crs.equals(CRS.from_user_input("OGC:CRS84")):
        return geoms
    if crs.is_geocentric:
        raise BuildingFileError(path, f"geocentric CRS {crs.to_string()} is not supported")
    transformer = Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True)

    def _fn(xy: np.ndarray) -> np.ndarray:
        lon, lat = transformer.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    try:
        out = shapely.transform(shapely.force_2d(geoms), _fn)
    except shapely.errors.GEOSException as exc:
        raise BuildingFileError(
            path, f"coordinates do not reproject from {crs.to_string()} to WGS84 ({exc})"
        ) from exc
    return out


# --------------------------------------------------------------------------- KML / KMZ


def _read_kmz(path: Path) -> bytes:
    """The first ``.kml`` member of a KMZ zip, size-limited (zip bombs are refused)."""
    try:
        with zipfile.ZipFile(path) as zf:
            members = [i for i in zf.infolist() if i.filename.lower().endswith(".kml")]
            if not members:
                raise BuildingFileError(path, "KMZ holds no .kml member")
            info = next((i for i in members if i.filename.lower() == "doc.kml"), members[0])
            if info.file_size > MAX_FILE_BYTES:
                raise BuildingFileError(
                    path, f"KMZ member {info.filename} is too large ({info.file_size} bytes)"
                )
            with zf.open(info) as fh:
                data = fh.read(MAX_FILE_BYTES + 1)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise BuildingFileError(path, f"not a readable KMZ (zip) file: {exc}") from exc
    if len(data) > MAX_FILE_BYTES:
        raise BuildingFileError(path, "KMZ member exceeds the size limit")
    return data


def _local(tag: Any) -> str:
    """Element tag without its XML namespace."""
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _child(elem: Element, name: str) -> Element | None:
    return next((c for c in elem if _local(c.tag) == name), None)


def _descendants(elem: Element, name: str) -> Iterator[Element]:
    return (e for e in elem.iter() if _local(e.tag) == name)


def _parse_coords(text: str | None) -> np.ndarray:
    """KML ``<coordinates>`` text -> (N, 3) array lon [deg], lat [deg], alt [m] (NaN if absent)."""
    rows = []
    for token in (text or "").split():
        values = [float(v) for v in token.split(",") if v != ""]
        if len(values) == 2:
            values.append(math.nan)
        if len(values) != 3:
            raise ValueError(f"coordinate tuple {token!r} is not lon,lat[,alt]")
        rows.append(values)
    return np.asarray(rows, dtype=float).reshape(-1, 3)


def _kml_geometries(elem: Element) -> Iterator[Element]:
    """Polygon / LineString / LinearRing elements directly under ``elem`` or its MultiGeometry."""
    for child in elem:
        kind = _local(child.tag)
        if kind == "MultiGeometry":
            yield from _kml_geometries(child)
        elif kind in ("Polygon", "LineString", "LinearRing"):
            yield child


def _altitude_mode(geom: Element) -> str:
    """KML altitudeMode of a geometry (``clampToGround``, the KML default, when absent)."""
    node = _child(geom, "altitudeMode")
    return (node.text or "").strip() if node is not None else "clampToGround"


def _kml_part(geom: Element) -> tuple[Polygon, float, str]:
    """(lon/lat polygon with holes, max altitude [m] or NaN, altitudeMode) of one geometry."""
    kind = _local(geom.tag)
    mode = _altitude_mode(geom)
    if kind == "Polygon":
        boundary = _child(geom, "outerBoundaryIs")
        outer_el = (
            next(_descendants(boundary, "coordinates"), None) if boundary is not None else None
        )
        if outer_el is None:
            raise ValueError("Polygon has no outerBoundaryIs coordinates")
        outer = _parse_coords(outer_el.text)
        holes = [
            _parse_coords(c.text)
            for inner in geom
            if _local(inner.tag) == "innerBoundaryIs"
            for c in _descendants(inner, "coordinates")
        ]
    else:
        coords_el = _child(geom, "coordinates")
        outer = _parse_coords(coords_el.text if coords_el is not None else "")
        holes = []
        if kind == "LineString" and len(outer) > 0:
            gap = float(np.max(np.abs(outer[0, :2] - outer[-1, :2])))
            if gap > CLOSE_TOL_DEG:
                raise ValueError(
                    f"LineString is open (end gap {gap:.2e} deg), so it is not a building outline"
                )
    if len(outer) < 3:
        raise ValueError(f"outline has only {len(outer)} vertices")
    alts = outer[:, 2]
    top = float(np.max(alts)) if np.all(np.isfinite(alts)) else math.nan
    ring_ok = [h for h in holes if len(h) >= 3]
    polygon = Polygon(outer[:, :2], [h[:, :2] for h in ring_ok])
    return polygon, top, mode


def _extended_height(placemark: Element, height_field: str | None) -> str | None:
    """A height value from the Placemark's ExtendedData (Data/value or SchemaData/SimpleData)."""
    names = (height_field,) if height_field else HEIGHT_FIELDS
    ext = _child(placemark, "ExtendedData")
    if ext is None:
        return None
    found: dict[str, str] = {}
    for node in ext.iter():
        key = node.get("name")
        if key is None:
            continue
        if _local(node.tag) == "Data":
            value = _child(node, "value")
            found.setdefault(key, (value.text or "") if value is not None else "")
        elif _local(node.tag) == "SimpleData":
            found.setdefault(key, node.text or "")
    return next((found[n] for n in names if n in found), None)


def _read_kml_bytes(path: Path, data: bytes, height_field: str | None) -> list[Building]:
    """Buildings of a KML document (bytes), parsed with defusedxml.

    Per Placemark, each Polygon (outer + inner boundaries) or closed LineString/LinearRing
    (GNSS_RUMS style: ``extrude=1`` roof outline) is a candidate part; its roof altitude is
    the max coordinate altitude [m]. ``altitudeMode`` absolute -> ``relative=False``,
    relativeToGround -> ``relative=True``; clampToGround (the default) or missing altitudes use
    an ExtendedData height (relative) if present, else the part is skipped. Vertical walls
    (zero horizontal area) are dropped, and so is a part covered by a higher part of the same
    Placemark (a floor below its roof); every other part becomes a Building.
    """
    try:
        root = DET.fromstring(data, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except defusedxml.DefusedXmlException as exc:
        raise BuildingFileError(
            path, f"refused for safety: XML uses a DTD/entities/external references ({exc!r})"
        ) from exc
    except (ParseError, DET.ParseError) as exc:  # defusedxml 0.7.0 raises its own copy's class
        line, col = exc.position
        raise BuildingFileError(
            path, f"malformed XML: {exc}", where=f"line {line}, column {col}"
        ) from exc
    except (LookupError, ValueError) as exc:  # e.g. an unknown encoding in the XML declaration
        raise BuildingFileError(path, f"malformed XML: {exc}") from exc
    if _local(root.tag) != "kml":
        raise BuildingFileError(path, f"root element is <{_local(root.tag)}>, not <kml>")

    buildings: list[Building] = []
    for index, placemark in enumerate(_descendants(root, "Placemark")):
        source = f"{path.name}:{index}"
        name_el = _child(placemark, "name")
        name = (name_el.text or "").strip() if name_el is not None else ""
        label = f"{source} ({name})" if name else source
        parts: list[tuple[Polygon, float, bool]] = []
        for geom in _kml_geometries(placemark):
            try:
                polygon, top, mode = _kml_part(geom)
            except (ValueError, shapely.errors.GEOSException) as exc:
                logger.warning("%s: skipped a %s: %s", label, _local(geom.tag), exc)
                continue
            if mode in ("absolute", "relativeToGround") and math.isfinite(top):
                parts.append((polygon, top, mode == "relativeToGround"))
                continue
            fallback = _extended_height(placemark, height_field)
            if fallback is None:
                logger.warning(
                    "%s: skipped, altitudeMode %s without altitudes or ExtendedData height: no height known",
                    label,
                    mode,
                )
                continue
            value = _check_height(fallback, True, label)
            if value is not None:
                parts.append((polygon, value, True))
        if not parts:
            continue
        # vertical walls have ~0 horizontal area: drop them quietly when a horizontal part exists
        horizontal = [p for p in parts if abs(p[0].area) >= MIN_AREA_DEG2]
        if horizontal and len(horizontal) < len(parts):
            logger.debug(
                "%s: dropped %d vertical wall part(s)", label, len(parts) - len(horizontal)
            )
            parts = horizontal
        kept = [
            p
            for p in parts
            if not any(
                q[1] > p[1]
                and q[2] == p[2]
                and q[0].is_valid
                and p[0].is_valid
                and Polygon(q[0].exterior).buffer(1e-9).covers(p[0])
                for q in parts
            )
        ]
        for polygon, top, relative in kept:
            buildings.extend(_buildings(polygon, top, relative, name, source, label))
    return buildings


# --------------------------------------------------------------------------- GeoJSON


def _pick_height(props: dict[str, Any], height_field: str | None) -> tuple[str | None, Any]:
    """(field name, value) of the height property, or (None, None)."""
    if height_field is not None:
        return (height_field, props.get(height_field)) if height_field in props else (None, None)
    for key in HEIGHT_FIELDS:
        if key in props:
            return key, props[key]
    return None, None


def _is_relative(field: str) -> bool:
    """Height fields are above ground unless named in :data:`ABSOLUTE_HEIGHT_FIELDS`."""
    return field.lower() not in ABSOLUTE_HEIGHT_FIELDS  # names there are lower-case


def _geojson_crs(doc: dict[str, Any], path: Path) -> CRS | None:
    """CRS of a legacy GeoJSON ``crs`` member (RFC 7946 files have none: lon/lat WGS84)."""
    crs_member = doc.get("crs")
    if crs_member is None:
        return CRS.from_epsg(4326)
    try:
        return CRS.from_user_input(crs_member["properties"]["name"])
    except Exception as exc:
        raise BuildingFileError(path, f"unreadable 'crs' member {crs_member!r}: {exc}") from exc


def _read_geojson(path: Path, height_field: str | None) -> list[Building]:
    """Buildings of a GeoJSON FeatureCollection (or single Feature) of (Multi)Polygons.

    Height [m] from ``height_field`` or the first of :data:`HEIGHT_FIELDS`; ``relative`` per
    :func:`_is_relative`. Coordinates are (lon, lat) [deg] per RFC 7946; a legacy ``crs``
    member other than WGS84 is reprojected.
    """
    data = _read_limited(path)
    try:
        doc = json.loads(data)
    except json.JSONDecodeError as exc:
        raise BuildingFileError(
            path, f"malformed JSON: {exc.msg}", where=f"line {exc.lineno}, column {exc.colno}"
        ) from exc
    except UnicodeDecodeError as exc:
        raise BuildingFileError(path, f"not UTF-8 text: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("type") not in ("FeatureCollection", "Feature"):
        raise BuildingFileError(path, "not a GeoJSON FeatureCollection or Feature")
    features = doc.get("features") if doc["type"] == "FeatureCollection" else [doc]
    if not isinstance(features, list):
        raise BuildingFileError(path, "'features' is not a list")
    crs = _geojson_crs(doc, path)

    buildings: list[Building] = []
    for index, feature in enumerate(features):
        source = f"{path.name}:{index}"
        if not isinstance(feature, dict) or not isinstance(feature.get("geometry"), dict):
            logger.warning("%s: skipped, feature is not an object with a geometry", source)
            continue
        gj = feature["geometry"]
        if gj.get("type") not in ("Polygon", "MultiPolygon"):
            logger.warning(
                "%s: skipped, geometry type %r is not (Multi)Polygon", source, gj.get("type")
            )
            continue
        try:
            with warnings.catch_warnings():  # NaN coordinates: reported below, not by shapely
                warnings.simplefilter("ignore", RuntimeWarning)
                geom = shape(gj)
        except Exception as exc:
            logger.warning("%s: skipped, malformed coordinates: %s", source, exc)
            continue
        props = feature.get("properties") or {}
        if not isinstance(props, dict):
            logger.warning("%s: skipped, 'properties' is not an object", source)
            continue
        field, value = _pick_height(props, height_field)
        if field is None:
            logger.warning(
                "%s: skipped, no height property (%s)",
                source,
                height_field or ", ".join(HEIGHT_FIELDS),
            )
            continue
        if crs is not None and not crs.equals(CRS.from_epsg(4326)):
            geom = _to_lonlat(np.array([geom]), crs, path)[0]
        name = str(props.get("name", "") or "")
        base = next((props[k] for k in BASE_FIELDS if props.get(k) is not None), None)
        buildings.extend(_buildings(geom, value, _is_relative(field), name, source, base=base))
    return buildings


# --------------------------------------------------------------------------- GeoPackage


def _read_gpkg(path: Path, height_field: str | None, layer: str | None) -> list[Building]:
    """Buildings of a GeoPackage layer (``layer`` or the first), read with pyogrio.

    Height [m] from ``height_field`` or the first of :data:`HEIGHT_FIELDS` present (PLATEAU:
    ``measuredHeight`` above ground); ``relative`` per :func:`_is_relative`. Geometries come
    in GDAL's traditional x=lon, y=lat order (also for EPSG:6668, whose EPSG axis order is
    lat/lon) and are transformed to EPSG:4326; z (PLATEAU: ground elevation) is dropped.
    Each MultiPolygon part becomes its own Building.
    """

    with path.open("rb") as fh:
        if fh.read(len(_SQLITE_MAGIC)) != _SQLITE_MAGIC:
            raise BuildingFileError(path, "not a GeoPackage (no SQLite header)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _read_gpkg_raw(path, height_field, layer)
    for w in caught:  # GDAL's own complaints, re-logged with the file name
        logger.warning("%s: GDAL: %s", path.name, w.message)
    return result


def _read_gpkg_raw(path: Path, height_field: str | None, layer: str | None) -> list[Building]:
    """Body of :func:`_read_gpkg` (GDAL warnings are collected by the caller)."""
    import pyogrio
    import pyogrio.errors

    try:
        layers = pyogrio.list_layers(path)
        names = [str(row[0]) for row in layers]
        if not names:
            raise BuildingFileError(path, "GeoPackage has no layers")
        chosen = layer if layer is not None else names[0]
        if chosen not in names:
            raise BuildingFileError(path, f"layer {chosen!r} not found; layers: {names}")
        info = pyogrio.read_info(path, layer=chosen)
        fields = [str(f) for f in info["fields"]]
        candidates = (height_field,) if height_field else HEIGHT_FIELDS
        field = next((f for f in candidates if f in fields), None)
        if field is None:
            raise BuildingFileError(
                path, f"no height field {list(candidates)} in layer {chosen!r}; fields: {fields}"
            )
        name_field = "name" if "name" in fields else None
        columns = [field] + ([name_field] if name_field else [])
        meta, _fids, wkb, values = pyogrio.raw.read(path, layer=chosen, columns=columns)
    except BuildingFileError:
        raise
    except (
        pyogrio.errors.DataSourceError,
        pyogrio.errors.DataLayerError,
        pyogrio.errors.FieldError,
        pyogrio.errors.GeometryError,
        pyogrio.errors.CRSError,
        OSError,
    ) as exc:
        raise BuildingFileError(path, f"unreadable GeoPackage: {exc}") from exc
    if wkb is None:
        raise BuildingFileError(path, f"layer {chosen!r} has no geometry column")
    crs = CRS.from_user_input(meta["crs"]) if meta.get("crs") else None
    geoms = _to_lonlat(shapely.from_wkb(wkb, on_invalid="ignore"), crs, path)
    by_name = dict(zip((str(f) for f in meta["fields"]), values))  # pyogrio keeps file order
    heights = by_name[field]
    labels = by_name[name_field] if name_field else [None] * len(heights)
    relative = _is_relative(field)

    buildings: list[Building] = []
    for index, (geom, height, label) in enumerate(zip(geoms, heights, labels)):
        source = f"{path.name}:{index}"
        if geom is None or geom.geom_type not in ("Polygon", "MultiPolygon"):
            logger.warning(
                "%s: skipped, geometry %s is not (Multi)Polygon",
                source,
                None if geom is None else geom.geom_type,
            )
            continue
        buildings.extend(_buildings(geom, height, relative, str(label or ""), source))
    return buildings


__all__ = ["HEIGHT_FIELDS", "MAX_HEIGHT_M", "Building", "BuildingFileError", "read_buildings"]
