"""The record every building reader returns, and that ``BuildingMap`` is built from."""

from __future__ import annotations

from dataclasses import dataclass

from shapely.geometry import Polygon


@dataclass
class Building:
    """One building: a footprint in geographic coordinates and its vertical extent.

    ``footprint_lonlat``: shapely Polygon with (lon [deg], lat [deg]) vertices, WGS84/JGD2011
    (both are ITRF-aligned to < 1 m; readers reproject other CRSs).
    ``top_m``: roof height [m] in the file's vertical datum *before* any datum offset;
    ``relative``: True when ``top_m`` is above local ground (e.g. PLATEAU ``measuredHeight``),
    False when it is an absolute height (e.g. GNSS_RUMS KML roof altitude above mean sea level).
    ``base_m``: the base in the same sense, or None (ground / unknown: the map extrudes from below).
    ``source``: "file:feature-index" for messages.
    """

    footprint_lonlat: Polygon
    top_m: float
    relative: bool
    base_m: float | None = None
    name: str = ""
    source: str = ""
