"""Search areas: a polygon (concave allowed) with no-fly zones, held in local ENU metres around a
home point (services.common.frames: x east, y north), read from GeoJSON or a QGroundControl
`.plan` file, written back as GeoJSON.

Geodesy is pymap3d's (WGS-84 geodetic <-> local ENU tangent plane); geometry is shapely's.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d
from shapely import Polygon, MultiPolygon, Point
from shapely.geometry import mapping, shape
from shapely.ops import unary_union
from shapely.validation import explain_validity

# The flat local-tangent-plane model is good to well under a metre over this extent.
MAX_EXTENT_M = 50_000.0


@dataclass(frozen=True)
class GeoPoint:
    lat: float
    lon: float
    alt: float = 0.0


def _check_latlon(lat: float, lon: float, what: str) -> None:
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise ValueError(f"{what}: coordinate is not a finite number (lat={lat}, lon={lon})")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"{what}: latitude {lat} outside [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"{what}: longitude {lon} outside [-180, 180]")


def _check_enu(x: float, y: float, what: str) -> None:
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{what}: coordinate is not a finite number (x={x}, y={y})")
    if abs(x) > MAX_EXTENT_M or abs(y) > MAX_EXTENT_M:
        raise ValueError(f"{what}: point ({x:.0f}, {y:.0f}) m is more than {MAX_EXTENT_M:.0f} m "
                         "from home")


def _ring_xy(coords, what: str) -> list[tuple[float, float]]:
    try:
        pts = [(float(c[0]), float(c[1])) for c in coords]
    except (TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"{what}: coordinates must be [x, y] number pairs ({exc})") from None
    return pts


def make_polygon(shell, holes=(), what: str = "polygon") -> Polygon:
    """A validated shapely polygon from ENU rings. Raises ValueError naming the problem."""
    shell = _ring_xy(shell, what)
    holes = [_ring_xy(h, f"{what} hole {i}") for i, h in enumerate(holes)]
    for ring in [shell, *holes]:
        for x, y in ring:
            _check_enu(x, y, what)
    distinct = {p for p in shell}
    if len(distinct) < 3:
        raise ValueError(f"{what} is empty: it needs at least 3 distinct vertices, got "
                         f"{len(distinct)}")
    poly = Polygon(shell, holes)
    if Polygon(shell).convex_hull.area <= 1e-6:
        raise ValueError(f"{what} is empty (zero area)")
    if not poly.is_valid:
        raise ValueError(f"{what} is invalid ({explain_validity(poly)}); self-intersecting "
                         "outlines are not accepted")
    return poly


@dataclass
class SearchArea:
    """polygon: the area to search, ENU metres (its holes are no-fly zones too);
    no_fly: further no-fly zones (they may reach outside the area); home: ENU origin
    (None when the area was given in ENU without a geodetic anchor)."""
    polygon: Polygon
    no_fly: list[Polygon] = field(default_factory=list)
    home: GeoPoint | None = None
    name: str = "area"
    altitude_hint_m: float | None = None  # e.g. a .plan survey's altitude

    def __post_init__(self):
        if not isinstance(self.polygon, Polygon) or self.polygon.is_empty:
            raise ValueError(f"{self.name}: search area polygon is empty")
        if not self.polygon.is_valid:
            raise ValueError(f"{self.name}: search area is invalid "
                             f"({explain_validity(self.polygon)})")
        for i, z in enumerate(self.no_fly):
            if not z.is_valid or z.area <= 0:
                raise ValueError(f"{self.name}: no-fly zone {i} is invalid or empty")
        if self.region.area <= 1e-6:
            raise ValueError(f"{self.name}: no-fly zones cover the whole search area")

    # --- derived geometry -------------------------------------------------------------------
    @property
    def no_fly_zones(self) -> list[Polygon]:
        """Every no-fly zone: the explicit ones and the polygon's holes."""
        return list(self.no_fly) + [Polygon(h) for h in self.polygon.interiors]

    @property
    def no_fly_union(self):
        zones = self.no_fly_zones
        return unary_union(zones) if zones else Polygon()

    @property
    def region(self):
        """What must be imaged: the polygon minus every no-fly zone (may be a MultiPolygon)."""
        return self.polygon.difference(self.no_fly_union) if self.no_fly else self.polygon

    @property
    def outline(self) -> Polygon:
        return Polygon(self.polygon.exterior)

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def from_enu(cls, shell, holes=(), no_fly=(), home: GeoPoint | None = None,
                 name: str = "area") -> "SearchArea":
        poly = make_polygon(shell, holes, f"{name} polygon")
        zones = [make_polygon(z, (), f"{name} no-fly zone {i}") for i, z in enumerate(no_fly)]
        return cls(poly, zones, home, name)

    @classmethod
    def from_latlon(cls, shell, holes=(), no_fly=(), home: GeoPoint | None = None,
                    name: str = "area") -> "SearchArea":
        """Rings of (lat, lon) pairs. home defaults to the first shell vertex."""
        shell = list(shell)
        if not shell:
            raise ValueError(f"{name} polygon is empty")
        if home is None:
            lat0, lon0 = float(shell[0][0]), float(shell[0][1])
            _check_latlon(lat0, lon0, f"{name} polygon")
            home = GeoPoint(lat0, lon0, 0.0)
        _check_latlon(home.lat, home.lon, f"{name} home")
        conv = lambda ring, what: [latlon_to_enu(p[0], p[1], home, what) for p in ring]  # noqa: E731
        area = cls.from_enu(conv(shell, f"{name} polygon"),
                            [conv(h, f"{name} hole") for h in holes],
                            [conv(z, f"{name} no-fly zone") for z in no_fly], home, name)
        return area

    # --- GeoJSON ----------------------------------------------------------------------------------
    @classmethod
    def from_geojson(cls, source, home: GeoPoint | None = None, name: str | None = None):
        """GeoJSON (path, text or dict): a Polygon / Feature / FeatureCollection. Features with
        property role = "search_area" (or the first polygon) give the area, role = "no_fly" (or
        any further polygon) no-fly zones, a Point with role = "home" the ENU origin; polygon
        holes are no-fly zones. Coordinates are [lon, lat] (RFC 7946) unless the top level has
        "frame": "enu", in which case they are [x, y] metres around home."""
        data, label = _load_json(source)
        name = name or data.get("name") or label
        frame = data.get("frame", "wgs84")
        if frame not in ("wgs84", "enu"):
            raise ValueError(f"{name}: unknown frame {frame!r} (wgs84 or enu)")
        if data.get("type") == "FeatureCollection":
            feats = data.get("features") or []
        elif data.get("type") == "Feature":
            feats = [data]
        elif data.get("type") in ("Polygon", "MultiPolygon"):
            feats = [{"type": "Feature", "geometry": data, "properties": {}}]
        else:
            raise ValueError(f"{name}: not a GeoJSON Polygon, Feature or FeatureCollection")
        area_rings, no_fly = None, []
        for feat in feats:
            geom = feat.get("geometry") or {}
            role = (feat.get("properties") or {}).get("role")
            if geom.get("type") == "Point":
                if role == "home" and home is None:
                    c = geom["coordinates"]
                    if frame == "wgs84":
                        _check_latlon(float(c[1]), float(c[0]), f"{name} home")
                        home = GeoPoint(float(c[1]), float(c[0]),
                                        float(c[2]) if len(c) > 2 else 0.0)
                continue
            if geom.get("type") == "Polygon":
                polys = [geom.get("coordinates") or []]
            elif geom.get("type") == "MultiPolygon":
                polys = geom.get("coordinates") or []
            else:
                raise ValueError(f"{name}: unsupported geometry {geom.get('type')!r}")
            for rings in polys:
                if not rings:
                    raise ValueError(f"{name}: empty polygon")
                if role == "no_fly" or (role is None and area_rings is not None):
                    no_fly.append(rings[0])
                    no_fly.extend(rings[1:])  # holes of a no-fly zone: ignore, stay out of all
                elif area_rings is None:
                    area_rings = rings
                else:
                    raise ValueError(f"{name}: more than one search_area polygon")
        if area_rings is None:
            raise ValueError(f"{name}: no search area polygon found")
        shell, holes = area_rings[0], area_rings[1:]
        if frame == "enu":
            return cls.from_enu(shell, holes, no_fly, home, name)
        swap = lambda ring: [(p[1], p[0]) for p in ring]  # noqa: E731  GeoJSON is lon, lat
        return cls.from_latlon(swap(shell), [swap(h) for h in holes], [swap(z) for z in no_fly],
                               home, name)

    def to_geojson(self, frame: str = "auto", extra_features: list | None = None) -> dict:
        """FeatureCollection: the area, its no-fly zones, home. frame auto = wgs84 when the area
        has a geodetic home, else enu."""
        if frame == "auto":
            frame = "wgs84" if self.home is not None else "enu"
        if frame == "wgs84" and self.home is None:
            raise ValueError(f"{self.name}: no geodetic home, cannot write WGS-84 GeoJSON")
        tx = (lambda g: self.geometry_to_lonlat(g)) if frame == "wgs84" else (lambda g: g)
        feats = [{"type": "Feature", "properties": {"role": "search_area"},
                  "geometry": mapping(tx(self.polygon))}]
        feats += [{"type": "Feature", "properties": {"role": "no_fly"}, "geometry": mapping(tx(z))}
                  for z in self.no_fly]
        if self.home is not None:
            hc = [self.home.lon, self.home.lat, self.home.alt] if frame == "wgs84" else [0.0, 0.0]
            feats.append({"type": "Feature", "properties": {"role": "home"},
                          "geometry": {"type": "Point", "coordinates": hc}})
        feats += [dict(f, geometry=mapping(tx(shape(f["geometry"])))) if frame == "wgs84" else f
                  for f in (extra_features or [])]
        out = {"type": "FeatureCollection", "name": self.name, "features": feats}
        if frame == "enu":
            out["frame"] = "enu"
        return _plain(out)

    def geometry_to_lonlat(self, geom):
        """A shapely ENU geometry -> the same geometry in (lon, lat) degrees."""
        import shapely
        h = self.home

        def f(xy):
            lat, lon, _ = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], 0.0, h.lat, h.lon, h.alt)
            return np.column_stack([lon, lat])
        return shapely.transform(geom, f)

    def enu_to_latlon(self, x: float, y: float) -> tuple[float, float]:
        if self.home is None:
            raise ValueError(f"{self.name}: no geodetic home")
        lat, lon, _ = pymap3d.enu2geodetic(x, y, 0.0, self.home.lat, self.home.lon, self.home.alt)
        return float(lat), float(lon)

    # --- QGroundControl .plan -------------------------------------------------------------------
    @classmethod
    def from_plan(cls, source, name: str | None = None) -> "SearchArea":
        """A QGroundControl .plan (JSON, fileType "Plan"): the polygon of its survey complex
        item(s) (complexItemType "survey") is the area; mission.plannedHomePosition the home;
        geoFence polygons/circles with inclusion false are no-fly zones, inclusion true ones
        clip the area."""
        data, label = _load_json(source)
        name = name or label
        if data.get("fileType") != "Plan":
            raise ValueError(f"{name}: not a QGroundControl plan (fileType must be \"Plan\")")
        mission = data.get("mission") or {}
        surveys = [it for it in mission.get("items") or []
                   if it.get("type") == "ComplexItem" and it.get("complexItemType") == "survey"]
        if not surveys:
            raise ValueError(f"{name}: the plan has no survey item (complexItemType \"survey\")")
        home = None
        hp = mission.get("plannedHomePosition")
        if hp:
            _check_latlon(float(hp[0]), float(hp[1]), f"{name} plannedHomePosition")
            home = GeoPoint(float(hp[0]), float(hp[1]), float(hp[2]) if len(hp) > 2 else 0.0)
        polys = [cls.from_latlon(s.get("polygon") or [], home=home, name=f"{name} survey {i}")
                 for i, s in enumerate(surveys)]
        home = polys[0].home
        area_poly = unary_union([p.polygon for p in polys])
        fence = data.get("geoFence") or {}
        no_fly, clips = [], []
        for i, fp in enumerate(fence.get("polygons") or []):
            ring = [latlon_to_enu(p[0], p[1], home, f"{name} fence polygon {i}")
                    for p in fp.get("polygon") or []]
            poly = make_polygon(ring, (), f"{name} fence polygon {i}")
            (clips if fp.get("inclusion", True) else no_fly).append(poly)
        for i, fc in enumerate(fence.get("circles") or []):
            circ = fc.get("circle") or {}
            c, r = circ.get("center") or [], float(circ.get("radius", 0.0))
            if len(c) < 2 or not (math.isfinite(r) and r > 0):
                raise ValueError(f"{name}: fence circle {i} needs a center and a radius > 0")
            x, y = latlon_to_enu(c[0], c[1], home, f"{name} fence circle {i}")
            disk = Point(x, y).buffer(r, quad_segs=16)
            (clips if fc.get("inclusion", True) else no_fly).append(disk)
        for clip in clips:
            area_poly = area_poly.intersection(clip)
        if not isinstance(area_poly, Polygon) or area_poly.is_empty:
            raise ValueError(f"{name}: the survey polygons (clipped to the inclusion fences) do "
                             "not form one polygon")
        alt = None
        tsc = surveys[0].get("TransectStyleComplexItem") or {}
        cc = tsc.get("CameraCalc") or {}
        if "DistanceToSurface" in cc:
            alt = float(cc["DistanceToSurface"])
        area = cls(area_poly, no_fly, home, name)
        area.altitude_hint_m = alt
        return area

    @classmethod
    def load(cls, path) -> "SearchArea":
        """By extension: .plan -> from_plan, anything else -> from_geojson."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"area file not found: {p}")
        return cls.from_plan(p) if p.suffix.lower() == ".plan" else cls.from_geojson(p)


def latlon_to_enu(lat, lon, home: GeoPoint, what: str = "point") -> tuple[float, float]:
    lat, lon = float(lat), float(lon)
    _check_latlon(lat, lon, what)
    x, y, _ = pymap3d.geodetic2enu(lat, lon, home.alt, home.lat, home.lon, home.alt)
    x, y = float(x), float(y)
    _check_enu(x, y, what)
    return x, y


def _load_json(source) -> tuple[dict, str]:
    if isinstance(source, dict):
        return source, "area"
    if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("{")):
        p = Path(source)
        if not p.is_file():
            raise ValueError(f"area file not found: {p}")
        text, label = p.read_text(), p.stem
    else:
        text, label = source, "area"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{label}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{label}: top level must be a JSON object")
    return data, label


def _plain(obj):
    """shapely's mapping() returns tuples; make it JSON-plain lists."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.floating,)):
        return float(obj)
    return obj


def as_polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
