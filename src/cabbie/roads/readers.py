"""Road network readers: OpenStreetMap (pyosmium), SUMO .net.xml (sumolib) and the Beijing graph
of Li et al. (plain text), each into a :class:`RoadNetwork`.

OSM follows osmnx's ``drive`` network: ways tagged ``highway`` with a drivable value, not
``area=yes``, ``access=private``, ``motor_vehicle=no`` or ``motorcar=no``; a way is cut into edges
at every node another drivable way shares (and at its ends); ``oneway=yes|true|1`` and
roundabouts run forward only, ``oneway=-1`` backward only, motorways forward unless
``oneway=no``. ``maxspeed`` (km/h, or ``mph``) where tagged, else a default of the class.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import osmium
import sumolib

from cabbie.roads.network import NetworkError, RoadNetwork, shape_lengths

KMH = 1 / 3.6
#: osmnx's drivable highway values (``network_type="drive"``).
DRIVABLE = frozenset(
    {
        *("motorway", "trunk", "primary", "secondary", "tertiary", "unclassified"),
        *("residential", "living_street", "road", "motorway_link", "trunk_link"),
        *("primary_link", "secondary_link", "tertiary_link"),
    }
)
#: Speed limit (km/h) of a class where no ``maxspeed`` is tagged.
DEFAULT_KMH = {
    "motorway": 100.0,
    "trunk": 80.0,
    "primary": 60.0,
    "secondary": 50.0,
    "tertiary": 40.0,
    "unclassified": 40.0,
    "residential": 30.0,
    "living_street": 10.0,
    "road": 40.0,
}
_SPEED = re.compile(r"\s*(\d+(?:\.\d+)?)\s*(mph|km/h|kmh|kph)?\s*$")


def default_speed(road_class: str) -> float:
    """Return the default speed limit (m/s) of an OSM highway class (a link: its road's)."""
    return DEFAULT_KMH.get(road_class.removesuffix("_link"), 40.0) * KMH


def parse_maxspeed(text: str | None) -> float | None:
    """Return an OSM ``maxspeed`` in m/s (the first of ``a;b``), None if it is not a number."""
    if not text:
        return None
    m = _SPEED.match(text.split(";")[0])
    if m is None or float(m.group(1)) <= 0:
        return None
    value = float(m.group(1))
    return value * 0.44704 if m.group(2) == "mph" else value * KMH


def _drivable(tags: dict[str, str]) -> bool:
    return (
        tags.get("highway") in DRIVABLE
        and tags.get("area") != "yes"
        and tags.get("access") != "private"
        and tags.get("motor_vehicle") != "no"
        and tags.get("motorcar") != "no"
    )


def _direction(tags: dict[str, str]) -> tuple[bool, bool]:
    """Return (forward, backward): the directions a car may drive the way."""
    oneway = tags.get("oneway", "")
    if oneway in ("-1", "reverse"):
        return False, True
    if oneway in ("yes", "true", "1"):
        return True, False
    if oneway == "no":
        return True, True
    implied = (
        tags.get("junction") in ("roundabout", "circular") or tags.get("highway") == "motorway"
    )
    return True, not implied


def _lanes(tags: dict[str, str], both: bool) -> int:
    try:
        n = int(float(tags.get("lanes", "").split(";")[0]))
    except ValueError:
        return 1
    return max(1, n // 2 if both else n)


class _Edges:
    """Directed edges as they are read (lists, turned into arrays once)."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, str, str, float | None, str, int, str]] = []
        self.lon: list[list[float]] = []
        self.lat: list[list[float]] = []

    def add(
        self,
        u: str,
        v: str,
        edge_id: str,
        speed: float | None,
        road_class: str,
        lanes: int,
        name: str,
        lon: list[float],
        lat: list[float],
    ) -> None:
        self.rows.append((u, v, edge_id, speed, road_class, lanes, name))
        self.lon.append(lon)
        self.lat.append(lat)

    def network(self, node_lonlat: dict[str, tuple[float, float]], default: Callable[[str], float],
                length: np.ndarray | None = None) -> RoadNetwork:  # fmt: skip
        """Return the network of the edges added, nodes numbered in order of first use."""
        if not self.rows:
            raise NetworkError("the network has no drivable edge")
        index: dict[str, int] = {}
        for u, v, *_ in self.rows:
            index.setdefault(u, len(index))
            index.setdefault(v, len(index))
        ids = np.array(list(index), dtype=str)
        counts = np.array([len(x) for x in self.lon], dtype=np.int64)
        offset = np.concatenate([[0], np.cumsum(counts)])
        shape_lon = np.array([x for xs in self.lon for x in xs], dtype=np.float64)
        shape_lat = np.array([x for xs in self.lat for x in xs], dtype=np.float64)
        tagged = np.array([r[3] is not None for r in self.rows])
        return RoadNetwork(
            node_id=ids,
            node_lon=np.array([node_lonlat[i][0] for i in ids]),
            node_lat=np.array([node_lonlat[i][1] for i in ids]),
            edge_id=np.array([r[2] for r in self.rows], dtype=str),
            u=np.array([index[r[0]] for r in self.rows], dtype=np.int64),
            v=np.array([index[r[1]] for r in self.rows], dtype=np.int64),
            length=shape_lengths(offset, shape_lon, shape_lat) if length is None else length,
            speed=np.array([r[3] if r[3] is not None else default(r[4]) for r in self.rows]),
            speed_source=np.where(tagged, "tagged", "default"),
            road_class=np.array([r[4] for r in self.rows], dtype=str),
            lanes=np.array([r[5] for r in self.rows], dtype=np.int64),
            name=np.array([r[6] for r in self.rows], dtype=str),
            offset=offset,
            shape_lon=shape_lon,
            shape_lat=shape_lat,
        )


def read_osm(path: Path) -> RoadNetwork:
    """Return the drivable network of an OSM XML / PBF file (see the module for the rules)."""
    ways: list[tuple[int, list[int], list[float], list[float], dict[str, str]]] = []
    try:
        for obj in osmium.FileProcessor(str(path)).with_locations():
            if not isinstance(obj, osmium.osm.Way):
                continue
            tags = {t.k: t.v for t in obj.tags}
            if not _drivable(tags):
                continue
            refs, lon, lat = [], [], []
            for n in obj.nodes:
                if n.location.valid():
                    refs.append(n.ref)
                    lon.append(n.lon)
                    lat.append(n.lat)
            if len(refs) >= 2:
                ways.append((obj.id, refs, lon, lat, tags))
    except RuntimeError as exc:
        raise NetworkError(f"{path}: not a readable OSM file ({str(exc)[:160]})") from None
    uses: dict[int, int] = defaultdict(int)
    for _, refs, *_ in ways:
        for r in refs:
            uses[r] += 1
        uses[refs[0]] += 1
        uses[refs[-1]] += 1
    edges, coords = _Edges(), {}
    keys: dict[tuple[int, int], int] = defaultdict(int)
    for _way_id, refs, lon, lat, tags in ways:
        forward, backward = _direction(tags)
        speed = parse_maxspeed(tags.get("maxspeed"))
        cls, name = tags["highway"], tags.get("name", "")
        lanes = _lanes(tags, forward and backward)
        start = 0
        for i in range(1, len(refs)):
            if uses[refs[i]] < 2 and i < len(refs) - 1:
                continue
            a, b = refs[start], refs[i]
            piece_lon, piece_lat = lon[start : i + 1], lat[start : i + 1]
            coords[str(a)], coords[str(b)] = (lon[start], lat[start]), (lon[i], lat[i])
            for go, (u, v), plon, plat in (
                (forward, (a, b), piece_lon, piece_lat),
                (backward, (b, a), piece_lon[::-1], piece_lat[::-1]),
            ):
                if go and u != v:
                    key = keys[u, v]
                    keys[u, v] += 1
                    edges.add(str(u), str(v), f"{u}-{v}-{key}", speed, cls, lanes, name, plon, plat)
            start = i
    return edges.network(coords, default_speed)


def read_sumo(path: Path) -> RoadNetwork:
    """Return the passenger-car edges of a SUMO .net.xml (sumolib), shapes in lon/lat through the
    net's own projection."""
    try:
        net = sumolib.net.readNet(str(path), withInternal=False)
    except Exception as exc:  # sumolib raises whatever its XML parser does
        why = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise NetworkError(f"{path}: not a readable SUMO net ({why})") from None
    if not net.hasGeoProj():
        raise NetworkError(f"{path}: the net has no geo-projection (no lon/lat to match GPS on)")
    proj = net.getGeoProj()
    ox, oy = net.getLocationOffset()
    edges, coords = _Edges(), {}
    lengths: list[float] = []
    pairs: list[tuple[str, str]] = []
    for e in net.getEdges(withInternal=False):
        if e.getFunction() == "internal" or not e.allows("passenger"):
            continue
        pairs += [(e.getID(), o.getID()) for o, conns in e.getOutgoing().items()
                  if any(c.getFromLane().allows("passenger") and c.getToLane().allows("passenger")
                         for c in conns)]  # fmt: skip
        xy = np.array(e.getShape(), dtype=np.float64)
        lon, lat = proj(xy[:, 0] - ox, xy[:, 1] - oy, inverse=True)
        u, v = e.getFromNode(), e.getToNode()
        for node in (u, v):
            nx, ny = node.getCoord()[:2]
            coords[node.getID()] = tuple(proj(nx - ox, ny - oy, inverse=True))
        edges.add(u.getID(), v.getID(), e.getID(), e.getSpeed(), e.getType() or "edge",
                  e.getLaneNumber(), e.getName() or "", list(lon), list(lat))  # fmt: skip
        lengths.append(e.getLength())
    out = edges.network(coords, lambda _c: 13.89, np.array(lengths))
    index = {e: i for i, e in enumerate(out.edge_id.tolist())}
    turns = [(index[a], index[b]) for a, b in pairs if a in index and b in index]
    # SUMO's connections: the turns a car may take (a line graph of every turn would allow
    # ones SUMO does not drive).
    return replace(out, turns=np.unique(np.array(turns, dtype=np.int64).reshape(-1, 2), axis=0))


def read_beijing(path: Path) -> RoadNetwork:
    """Return the Beijing graph of ``path`` (the beijing-roads folder): directed edges of
    map/adjacentList.txt between the vertices of derived_lonlat/nodes_lonlat.csv (straight
    shapes), class, name and speed limit of the OSM way (map/osm_data) holding both ends."""
    root = Path(path)
    adjacency = root / "map" / "adjacentList.txt"
    lonlat = root / "derived_lonlat" / "nodes_lonlat.csv"
    for f in (adjacency, lonlat):
        if not f.is_file():
            raise NetworkError(
                f"--net {path}: no {f.relative_to(root)} (not the beijing-roads folder)"
            )
    try:
        nodes = np.loadtxt(lonlat, delimiter=",", skiprows=1, ndmin=2)
        adj = np.loadtxt(adjacency, skiprows=1, ndmin=2)
    except ValueError as exc:
        raise NetworkError(f"{path}: unreadable graph file ({str(exc)[:160]})") from None
    if adj.shape[0] == 0 or adj.shape[1] < 2 or nodes.shape[1] < 4:
        raise NetworkError(f"{adjacency}: no edges")
    vid = nodes[:, 0].astype(np.int64)
    osm = dict(zip(vid.tolist(), nodes[:, 1].astype(np.int64).tolist(), strict=True))
    where = {
        int(v): (float(x), float(y)) for v, x, y in zip(vid, nodes[:, 2], nodes[:, 3], strict=True)
    }
    way_of, meta = _beijing_ways(root / "map" / "osm_data")
    edges = _Edges()
    for src, dst in adj[:, :2].astype(np.int64).tolist():
        if src not in where or dst not in where:
            raise NetworkError(f"{adjacency}: edge {src}-{dst} names a vertex not in {lonlat.name}")
        ways = way_of.get(osm[src], set()) & way_of.get(osm[dst], set())
        cls, _oneway, name, kmh = meta[min(ways)] if ways else ("unknown", "0", "", 0.0)
        speed = kmh * KMH if kmh > 0 else None
        (x0, y0), (x1, y1) = where[src], where[dst]
        edges.add(str(src), str(dst), f"{src}-{dst}", speed, cls, 1, name, [x0, x1], [y0, y1])
    return edges.network({str(k): v for k, v in where.items()}, default_speed)


def _beijing_ways(folder: Path) -> tuple[dict[int, set[int]], list[tuple[str, str, str, float]]]:
    """Return, per OSM node, the ways holding it, and each way's (class, oneway, name, km/h)."""
    way_of: dict[int, set[int]] = defaultdict(set)
    meta: list[tuple[str, str, str, float]] = []
    highway, waynodes = folder / "beijing.highway.txt", folder / "beijing.waynodes.txt"
    if not (highway.is_file() and waynodes.is_file()):
        return way_of, meta
    for i, line in enumerate(waynodes.read_text().splitlines()):
        for ref in line.split():
            way_of[int(ref)].add(i)
    for line in highway.read_text(encoding="utf-8").splitlines():
        f = line.split("\t")
        f += [""] * (5 - len(f))
        try:
            kmh = float(f[4])
        except ValueError:
            kmh = 0.0
        meta.append((f[1] or "unknown", f[2], f[3], kmh))
    return way_of, meta


READERS: dict[str, Callable[[Path], RoadNetwork]] = {
    "osm": read_osm,
    "sumo": read_sumo,
    "beijing": read_beijing,
}


def guess_format(path: Path) -> str:
    """Return the format of a network path: sumo (.net.xml), osm (.osm, .pbf), beijing (folder)."""
    name = Path(path).name
    if name.endswith(".net.xml") or name.endswith(".net.xml.gz"):
        return "sumo"
    if name.endswith((".osm", ".osm.xml", ".pbf", ".osm.pbf", ".osm.gz", ".osm.bz2")):
        return "osm"
    if Path(path).is_dir():
        return "beijing"
    raise NetworkError(f"--net {path}: cannot tell its format; give --format osm|sumo|beijing")


def read_any(path: Path, fmt: str | None) -> RoadNetwork:
    """Return the network at ``path`` read as ``fmt`` (guessed from the name if None)."""
    if not Path(path).exists():
        raise NetworkError(f"--net {path}: no such file or folder")
    fmt = fmt or guess_format(path)
    if fmt not in READERS:
        raise NetworkError(f"--format {fmt}: use one of {', '.join(READERS)}")
    return READERS[fmt](Path(path))
