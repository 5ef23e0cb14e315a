"""A road network as one pair of tables: nodes and directed edges with their shapes.

Every reader (:mod:`cabbie.roads.readers`) returns a :class:`RoadNetwork`; the network is cut to
its largest strongly connected component (a car can reach every kept edge from every other; the
rest is counted, never silently dropped) and written to RUN/roads/nodes.parquet and
edges.parquet. Edge ids are the source's own, as strings: the SUMO edge id, OSM ``u-v-key``
(OSM node ids, ``key`` numbering parallel edges), Beijing ``src-dst`` (the graph's vertex ids).
Shapes are lists of [lon, lat] from the edge's start node to its end node.

Turns: a source that records which turns a junction allows (SUMO's connections) gives them as
``RoadNetwork.turns`` (edge in, edge out), written to RUN/roads/turns.parquet beside the edges
(the same fingerprint); a source without (OSM, Beijing) has none, and every turn at a junction
is allowed (``graph.line_graph``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from cabbie.errors import CabbieError
from cabbie.run import damaged, made_with, read_parquet, write_parquet

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
EARTH_M_PER_DEG = 6_371_000.0 * math.pi / 180.0
MADE_BY = "cabbie roads"

NODES_SCHEMA = pa.schema(
    [
        ("node", pa.int32()),  # row index, what edges' u and v refer to
        ("node_id", pa.string()),  # the source's own id (OSM node, SUMO junction, Beijing vertex)
        ("lon", pa.float64()),
        ("lat", pa.float64()),
    ]
)
EDGES_SCHEMA = pa.schema(
    [
        ("edge", pa.int32()),  # row index, what traversals and edge maps refer to
        ("edge_id", pa.string()),  # the source's own id (see the module)
        ("u", pa.int32()),  # start node (row of nodes.parquet)
        ("v", pa.int32()),  # end node
        ("length_m", pa.float64()),
        ("speed_mps", pa.float64()),  # speed limit (a default of its class where unmapped)
        ("speed_source", pa.string()),  # "tagged" or "default"
        ("road_class", pa.string()),  # OSM highway value / SUMO edge type / Beijing way type
        ("oneway", pa.bool_()),  # no edge runs the other way between the same nodes
        ("lanes", pa.int16()),
        ("name", pa.string()),
        ("shape", pa.list_(pa.list_(pa.float64(), 2))),  # [[lon, lat], ...]
    ]
)


class NetworkError(CabbieError):
    """A road network that cannot be used (unreadable, empty, or nowhere near the fixes)."""


@dataclass(frozen=True)
class RoadNetwork:
    """Nodes and directed edges; shape points of edge k are ``shape_*[offset[k]:offset[k+1]]``."""

    node_id: npt.NDArray[np.str_]
    node_lon: FloatArray
    node_lat: FloatArray
    edge_id: npt.NDArray[np.str_]
    u: IntArray
    v: IntArray
    length: FloatArray  # m
    speed: FloatArray  # m/s
    speed_source: npt.NDArray[np.str_]
    road_class: npt.NDArray[np.str_]
    lanes: IntArray
    name: npt.NDArray[np.str_]
    offset: IntArray  # [n_edges + 1]
    shape_lon: FloatArray
    shape_lat: FloatArray
    #: [T, 2] the turns the source allows (edge in, edge out; rows of the edges), sorted; None:
    #: the source records none (every turn at a junction allowed).
    turns: IntArray | None = None

    @property
    def n_nodes(self) -> int:
        """Return the number of nodes."""
        return len(self.node_id)

    @property
    def n_edges(self) -> int:
        """Return the number of edges."""
        return len(self.edge_id)

    @property
    def oneway(self) -> npt.NDArray[np.bool_]:
        """Return, per edge, whether no edge runs from its end node back to its start node."""
        pair = self.u * self.n_nodes + self.v
        back = self.v * self.n_nodes + self.u
        return ~np.isin(back, pair)

    @property
    def free_time(self) -> FloatArray:
        """Return each edge's free-flow time (length / speed limit), s."""
        return self.length / self.speed

    def bounds(self) -> tuple[float, float, float, float]:
        """Return (min lon, min lat, max lon, max lat) of the shapes."""
        return (
            float(self.shape_lon.min()),
            float(self.shape_lat.min()),
            float(self.shape_lon.max()),
            float(self.shape_lat.max()),
        )

    def edge_links(self) -> IntArray:
        """Return [2, L]: the pairs (a, b) of edges where b starts at a's end node (a car on a can
        drive on to b), U-turns (b back along a) left out: the line graph a graph forecaster
        diffuses traffic over."""
        order = np.argsort(self.u, kind="stable")
        starts = np.searchsorted(self.u[order], np.arange(self.n_nodes + 1))
        n_out = np.diff(starts)[self.v]  # edges leaving each edge's end node
        a = np.repeat(np.arange(self.n_edges), n_out)
        first = np.repeat(starts[self.v], n_out)
        b = order[first + np.arange(len(a)) - np.repeat(np.cumsum(n_out) - n_out, n_out)]
        keep = self.v[b] != self.u[a]
        return np.stack([a[keep], b[keep]]).astype(np.int64)

    def edges_subset(self, keep: npt.NDArray[np.bool_]) -> RoadNetwork:
        """Return the network of the edges ``keep`` and the nodes they touch (renumbered)."""
        used = np.zeros(self.n_nodes, dtype=bool)
        used[self.u[keep]] = used[self.v[keep]] = True
        renumber = np.cumsum(used) - 1
        counts = np.diff(self.offset)[keep]
        point_edge = np.repeat(np.arange(self.n_edges), np.diff(self.offset))
        point_keep = keep[point_edge]
        turns = None
        if self.turns is not None:
            new = np.cumsum(keep) - 1
            both = keep[self.turns[:, 0]] & keep[self.turns[:, 1]]
            turns = new[self.turns[both]].astype(np.int64).reshape(-1, 2)
        return replace(
            self,
            node_id=self.node_id[used],
            node_lon=self.node_lon[used],
            node_lat=self.node_lat[used],
            edge_id=self.edge_id[keep],
            u=renumber[self.u[keep]],
            v=renumber[self.v[keep]],
            length=self.length[keep],
            speed=self.speed[keep],
            speed_source=self.speed_source[keep],
            road_class=self.road_class[keep],
            lanes=self.lanes[keep],
            name=self.name[keep],
            offset=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            shape_lon=self.shape_lon[point_keep],
            shape_lat=self.shape_lat[point_keep],
            turns=turns,
        )


def shape_lengths(offset: IntArray, lon: FloatArray, lat: FloatArray) -> FloatArray:
    """Return the length (m) of each shape (local equirectangular: < 0.5% off at city scale)."""
    x, y = project(lon, lat, float(np.mean(lat)) if len(lat) else 0.0)
    seg = np.hypot(np.diff(x), np.diff(y))
    edge_of_point = np.repeat(np.arange(len(offset) - 1), np.diff(offset))
    same = edge_of_point[1:] == edge_of_point[:-1]
    return np.bincount(
        edge_of_point[1:][same], weights=seg[same], minlength=len(offset) - 1
    ).astype(np.float64)


def project(lon: FloatArray, lat: FloatArray, lat0: float) -> tuple[FloatArray, FloatArray]:
    """Return (x, y) in metres east and north of (0, lat0), equirectangular at ``lat0``."""
    k = math.cos(math.radians(lat0))
    return (
        np.asarray(lon, dtype=np.float64) * EARTH_M_PER_DEG * k,
        (np.asarray(lat, dtype=np.float64) - lat0) * EARTH_M_PER_DEG,
    )


@dataclass(frozen=True)
class Components:
    """What cutting a network to its largest strongly connected component removed."""

    components: int
    nodes_dropped: int
    edges_dropped: int
    length_dropped_m: float


def largest_component(net: RoadNetwork) -> tuple[RoadNetwork, Components]:
    """Return the network cut to its largest strongly connected component and what went."""
    if net.n_edges == 0:
        raise NetworkError("the network has no drivable edge")
    graph = csr_matrix((np.ones(net.n_edges), (net.u, net.v)), shape=(net.n_nodes, net.n_nodes))
    n, label = connected_components(graph, directed=True, connection="strong")
    sizes = np.bincount(label[net.u][label[net.u] == label[net.v]], minlength=n)
    best = int(np.argmax(sizes))
    keep = (label[net.u] == best) & (label[net.v] == best)
    if not keep.any():
        raise NetworkError("the network has no two-way connected part (no cycle of edges)")
    out = net.edges_subset(keep)
    return out, Components(
        components=int(n),
        nodes_dropped=net.n_nodes - out.n_nodes,
        edges_dropped=int((~keep).sum()),
        length_dropped_m=float(net.length[~keep].sum()),
    )


TURNS_SCHEMA = pa.schema([("edge_in", pa.int32()), ("edge_out", pa.int32())])


def write_network(
    net: RoadNetwork, nodes: Path, edges: Path, *, fingerprint: str, turns: Path | None = None
) -> None:
    """Write the network's two tables (atomically, each recording ``fingerprint``) and, at
    ``turns``, its turns (a stale turns file removed when the network has none)."""
    nodes.parent.mkdir(parents=True, exist_ok=True)
    node_table = pa.table(
        {
            "node": pa.array(np.arange(net.n_nodes), pa.int32()),
            "node_id": pa.array(net.node_id.astype(str), pa.string()),
            "lon": net.node_lon,
            "lat": net.node_lat,
        },
        schema=NODES_SCHEMA,
    )
    coords = pa.FixedSizeListArray.from_arrays(
        np.column_stack([net.shape_lon, net.shape_lat]).ravel(), 2
    )
    shape = pa.ListArray.from_arrays(pa.array(net.offset, pa.int32()), coords)
    edge_table = pa.table(
        {
            "edge": pa.array(np.arange(net.n_edges), pa.int32()),
            "edge_id": pa.array(net.edge_id.astype(str), pa.string()),
            "u": pa.array(net.u, pa.int32()),
            "v": pa.array(net.v, pa.int32()),
            "length_m": net.length,
            "speed_mps": net.speed,
            "speed_source": pa.array(net.speed_source.astype(str), pa.string()),
            "road_class": pa.array(net.road_class.astype(str), pa.string()),
            "oneway": net.oneway,
            "lanes": pa.array(net.lanes, pa.int16()),
            "name": pa.array(net.name.astype(str), pa.string()),
            "shape": shape.cast(EDGES_SCHEMA.field("shape").type),
        },
        schema=EDGES_SCHEMA,
    )
    write_parquet(node_table, nodes, fingerprint=fingerprint)
    write_parquet(edge_table, edges, fingerprint=fingerprint)
    if turns is not None:
        write_turns(net, turns, fingerprint=fingerprint)


def write_turns(net: RoadNetwork, path: Path, *, fingerprint: str) -> None:
    """Write the network's turns to ``path`` (remove ``path`` if it has none)."""
    if net.turns is None:
        path.unlink(missing_ok=True)
        return
    t = net.turns.astype(np.int32)
    table = pa.table({"edge_in": t[:, 0], "edge_out": t[:, 1]}, schema=TURNS_SCHEMA)
    write_parquet(table, path, fingerprint=fingerprint)


def read_network(nodes: Path, edges: Path, turns: Path | None = None) -> RoadNetwork:
    """Return the network written by :func:`write_network` (ArtifactError naming a bad file),
    with the turns at ``turns`` if that file exists."""
    n = read_parquet(nodes, NODES_SCHEMA.names, made_by=MADE_BY)
    e = read_parquet(edges, EDGES_SCHEMA.names, made_by=MADE_BY)
    shape = e.column("shape").combine_chunks()
    flat = pc.list_flatten(pc.list_flatten(shape)).to_numpy(zero_copy_only=False)
    offset = shape.offsets.to_numpy().astype(np.int64) - int(shape.offsets[0].as_py())
    return RoadNetwork(
        node_id=n.column("node_id").to_numpy(zero_copy_only=False).astype(str),
        node_lon=n.column("lon").to_numpy(),
        node_lat=n.column("lat").to_numpy(),
        edge_id=e.column("edge_id").to_numpy(zero_copy_only=False).astype(str),
        u=e.column("u").to_numpy().astype(np.int64),
        v=e.column("v").to_numpy().astype(np.int64),
        length=e.column("length_m").to_numpy(),
        speed=e.column("speed_mps").to_numpy(),
        speed_source=e.column("speed_source").to_numpy(zero_copy_only=False).astype(str),
        road_class=e.column("road_class").to_numpy(zero_copy_only=False).astype(str),
        lanes=e.column("lanes").to_numpy().astype(np.int64),
        name=e.column("name").to_numpy(zero_copy_only=False).astype(str),
        offset=offset,
        shape_lon=flat[0::2].astype(np.float64),
        shape_lat=flat[1::2].astype(np.float64),
        turns=None if turns is None or not turns.exists() else read_turns(turns, edges, e.num_rows),
    )


def read_turns(path: Path, edges: Path, n_edges: int) -> IntArray:
    """Return the turns of ``path`` ([T, 2]); ArtifactError if they are not ``edges``' (another
    fingerprint) or name an edge it does not have."""
    t = read_parquet(path, TURNS_SCHEMA.names, made_by=MADE_BY)
    out = np.stack([t["edge_in"].to_numpy(), t["edge_out"].to_numpy()], axis=1).astype(np.int64)
    if made_with(path) != made_with(edges):
        raise damaged(path, ValueError(f"made with another network than {edges}"), MADE_BY)
    if len(out) and (out.min() < 0 or out.max() >= n_edges):
        raise damaged(path, ValueError(f"a turn names an edge outside 0 .. {n_edges - 1}"), MADE_BY)
    return out
