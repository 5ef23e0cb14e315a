"""The road network: SUMO's spider (ring-and-radial) city or a user's net, placed on the grid.

The default net is made by ``netgenerate --spider`` (``cfg.spider_arms`` arms, ``spider_rings``
rings ``spider_spacing_m`` apart, no centre node); every 3rd arm and rings 3 and 6 become
arterials (2 lanes, 70 km/h, higher priority), the rest local streets (1 lane, 40 km/h), and
``netconvert`` rebuilds it with traffic lights where it guesses them. A net without a
geo-projection (the spider, or a user's plain .net.xml) is *placed*: its centre on the centre of
``cfg.bbox`` with a transverse Mercator projection there, so SUMO's own conversion gives lon/lat.
A user's ``.osm`` goes through ``netconvert`` (its UTM projection); a ``.net.xml`` with a
projection is used as it is.
"""

from __future__ import annotations

import itertools
import math
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import libsumo
import numpy as np

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.simulate.sumo.config import SPIDER, SumoConfig
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.tools import run_tool

ARTERIAL = {"numLanes": "2", "speed": "19.44", "priority": "3", "type": "arterial"}
LOCAL = {"numLanes": "1", "speed": "11.11", "priority": "1", "type": "local"}
#: Edge geometry is cut into pieces of at most this length (m) to be put into grid cells.
PIECE_M = 50.0
_EARTH_M_PER_DEG = 6_371_000.0 * math.pi / 180.0


def build_net(cfg: SumoConfig, folder: Path) -> Path:
    """Write the scenario's net into ``folder`` (net.net.xml) and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "net.net.xml"
    if cfg.net == SPIDER:
        _spider(cfg, folder, out)
        place(out, Grid.from_spec(cfg.bbox, "2x2"))
        return out
    src = Path(cfg.net)
    if not src.is_file():
        raise CabbieError(f"--net {cfg.net}: neither 'spider' nor an existing file")
    if src.name.endswith(".osm") or src.name.endswith(".osm.xml"):
        run_tool(
            "netconvert",
            "--osm-files",
            str(src),
            "-o",
            str(out),
            "--geometry.remove",
            "--tls.guess",
            "--junctions.join",
            "--remove-edges.isolated",
            "--keep-edges.by-vclass",
            "passenger",
            "--keep-edges.components",
            "1",
            *([f"--keep-edges.in-geo-boundary={cfg.cut}"] if cfg.cut else []),
            "--no-warnings",
        )
    elif src.name.endswith(".net.xml"):
        shutil.copyfile(src, out)
        if not has_projection(out):
            place(out, Grid.from_spec(cfg.bbox, "2x2"))
    else:
        raise CabbieError(f"--net {cfg.net}: need a .net.xml or .osm file")
    return out


def grid_bbox(cfg: SumoConfig, net: Network) -> str:
    """Return the grid's bbox: ``cfg.bbox`` where the net was placed there (the spider, a
    .net.xml without projection), else the lon/lat bounds of a net with its own projection."""
    src = Path(cfg.net)
    if cfg.net == SPIDER or (src.name.endswith(".net.xml") and not has_projection(src)):
        return cfg.bbox
    pad = 1e-4
    return (
        f"{net.piece_lon.min() - pad:.6f},{net.piece_lat.min() - pad:.6f},"
        f"{net.piece_lon.max() + pad:.6f},{net.piece_lat.max() + pad:.6f}"
    )


def _spider(cfg: SumoConfig, folder: Path, out: Path) -> None:
    plain = folder / "plain"
    run_tool(
        "netgenerate",
        "--spider",
        "--spider.arm-number",
        str(cfg.spider_arms),
        "--spider.circle-number",
        str(cfg.spider_rings),
        "--spider.space-radius",
        str(cfg.spider_spacing_m),
        "--spider.omit-center",
        "--plain-output-prefix",
        str(plain),
        "-o",
        str(folder / "generated.net.xml"),
        "--no-warnings",
    )
    edges = Path(f"{plain}.edg.xml")
    tree = ET.parse(edges)
    for e in tree.getroot().iter("edge"):
        kind = ARTERIAL if is_arterial(e.get("from", ""), e.get("to", "")) else LOCAL
        for k, v in kind.items():
            e.set(k, v)
    tree.write(folder / "typed.edg.xml")
    run_tool(
        "netconvert",
        "-n",
        f"{plain}.nod.xml",
        "-e",
        str(folder / "typed.edg.xml"),
        "--tls.guess",
        "--no-turnarounds.except-deadend",
        "-o",
        str(out),
        "--no-warnings",
    )


def is_arterial(a: str, b: str) -> bool:
    """Return whether the spider edge between nodes ``a`` and ``b`` is an arterial.

    netgenerate names a spider node by its ring (A = the innermost) and arm (1, 2, ...): an edge
    between two rings on one arm is radial. Radials of arms 1, 4, 7, ... and rings C and F (the
    3rd and 6th) are arterials.
    """
    ring_a, arm_a, ring_b, arm_b = a[0], int(a[1:]), b[0], int(b[1:])
    if arm_a == arm_b:
        return arm_a % 3 == 1
    return ring_a == ring_b and ring_a in "CF"


def has_projection(net: Path) -> bool:
    """Return whether the net file's ``<location>`` has a geo-projection."""
    return _location(net.read_text())[1] != "!"


def _location(text: str) -> tuple[re.Match[str], str]:
    m = re.search(r"<location\b[^>]*/>", text)
    if m is None:
        raise CabbieError("the net has no <location> element (not a SUMO net?)")
    proj = re.search(r'projParameter="([^"]*)"', m.group(0))
    return m, proj.group(1) if proj else "!"


def place(net: Path, grid: Grid) -> None:
    """Give the net in ``net`` a transverse Mercator projection centred on ``grid``'s box, the
    net's centre (of its ``convBoundary``) on the box's centre; rewrite the file."""
    text = net.read_text()
    m, _ = _location(text)
    bounds = re.search(r'convBoundary="([^"]*)"', m.group(0))
    if bounds is None:
        raise CabbieError(f"{net}: <location> has no convBoundary")
    x0, y0, x1, y1 = (float(v) for v in bounds.group(1).split(","))
    lon0 = (grid.min_lon + grid.max_lon) / 2
    lat0 = (grid.min_lat + grid.max_lat) / 2
    proj = (
        f"+proj=tmerc +lat_0={lat0:.6f} +lon_0={lon0:.6f} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 "
        "+units=m +no_defs"
    )
    half_lon = (x1 - x0) / 2 / (_EARTH_M_PER_DEG * math.cos(math.radians(lat0)))
    half_lat = (y1 - y0) / 2 / _EARTH_M_PER_DEG
    loc = (
        f'<location netOffset="{(x0 + x1) / 2:.2f},{(y0 + y1) / 2:.2f}" '
        f'convBoundary="{x0:.2f},{y0:.2f},{x1:.2f},{y1:.2f}" '
        f'origBoundary="{lon0 - half_lon:.6f},{lat0 - half_lat:.6f},'
        f'{lon0 + half_lon:.6f},{lat0 + half_lat:.6f}" projParameter="{proj}"/>'
    )
    net.write_text(text[: m.start()] + loc + text[m.end() :])


#: What libsumo raises for a net it cannot load (a truncated or foreign file).
SUMO_ERRORS = (libsumo.TraCIException, libsumo.FatalTraCIError)


def read_network(net: Path) -> Network:
    """Return the drivable (passenger) edges of ``net`` with their geometry in lon/lat, read
    through libsumo (SUMO's own projection)."""
    libsumo.start(["sumo", "-n", str(net), "--no-step-log", "--no-warnings", "--end", "1"])
    try:
        return _read_edges()
    finally:
        libsumo.close()


def _drivable(lane: str) -> bool:
    allowed = libsumo.lane.getAllowed(lane)
    return (
        ("passenger" in allowed) if allowed else "passenger" not in libsumo.lane.getDisallowed(lane)
    )


def _read_edges() -> Network:
    ids: list[str] = []
    lanes: list[int] = []
    p_edge: list[int] = []
    length: list[float] = []
    speed: list[float] = []
    mx: list[float] = []
    my: list[float] = []
    elon: list[float] = []
    elat: list[float] = []
    p_lon: list[float] = []
    p_lat: list[float] = []
    p_e: list[float] = []
    p_n: list[float] = []
    p_len: list[float] = []
    for e in libsumo.edge.getIDList():
        if e.startswith(":"):
            continue
        n = libsumo.edge.getLaneNumber(e)
        lane = f"{e}_{n // 2}"
        if not _drivable(lane):
            continue
        shape = [libsumo.simulation.convertGeo(x, y) for x, y in libsumo.lane.getShape(lane)]
        xy = libsumo.lane.getShape(lane)
        i = len(ids)
        ids.append(e)
        length.append(libsumo.lane.getLength(lane))
        speed.append(libsumo.lane.getMaxSpeed(lane))
        lanes.append(n)
        mx.append((xy[0][0] + xy[-1][0]) / 2)
        my.append((xy[0][1] + xy[-1][1]) / 2)
        elon.append(shape[-1][0])
        elat.append(shape[-1][1])
        for (lon_a, lat_a), (lon_b, lat_b) in itertools.pairwise(shape):
            coslat = math.cos(math.radians((lat_a + lat_b) / 2))
            east = (lon_b - lon_a) * _EARTH_M_PER_DEG * coslat
            north = (lat_b - lat_a) * _EARTH_M_PER_DEG
            seg = math.hypot(east, north)
            if seg <= 0:
                continue
            k = max(1, math.ceil(seg / PIECE_M))
            f = (np.arange(k) + 0.5) / k
            p_edge += [i] * k
            p_lon += list(lon_a + f * (lon_b - lon_a))
            p_lat += list(lat_a + f * (lat_b - lat_a))
            p_e += [east / seg] * k
            p_n += [north / seg] * k
            p_len += [seg / k] * k
    if not ids:
        raise CabbieError("the net has no edge a passenger car may drive")
    x, y = np.array(mx), np.array(my)
    cx, cy = (x.min() + x.max()) / 2, (y.min() + y.max()) / 2
    return Network(
        edges=tuple(ids),
        length=np.array(length),
        speed=np.array(speed),
        lanes=np.array(lanes, dtype=np.int64),
        radius=np.hypot(x - cx, y - cy),
        end_lon=np.array(elon),
        end_lat=np.array(elat),
        piece_edge=np.array(p_edge, dtype=np.int64),
        piece_lon=np.array(p_lon),
        piece_lat=np.array(p_lat),
        piece_east=np.array(p_e),
        piece_north=np.array(p_n),
        piece_len=np.array(p_len),
    )
