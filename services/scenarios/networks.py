"""The four scenario networks as SUMO plain-XML inputs (nodes, edges) for ``netconvert``.

Pure: every function returns text or data; :mod:`nabrt.services.scenarios.sumo` runs the tools.
Coordinates are metres in the map frame (``netconvert --offset.disable-normalization`` keeps
them), the junction at the origin. Right-hand traffic, one lane per direction unless stated.

- ``intersection``: an unsignalised four-arm priority junction; the east-west road has priority,
  north and south are minor roads (SUMO's right-of-way: minor links yield, major lefts yield to
  oncoming traffic).
- ``t-junction``: the same with the north arm removed (a minor stem from the south).
- ``roundabout``: a four-arm roundabout (ring radius 20 m, counter-clockwise), the ring has
  priority, the entries yield.
- ``merge``: an on-ramp joining a one-lane road at a priority junction, a lane drop (the ramp yields).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

__all__ = ["KINDS", "Network", "network", "nodes_xml", "edges_xml"]

KINDS = ("roundabout", "intersection", "t-junction", "merge")


@dataclass(frozen=True)
class Node:
    id: str
    x: float
    y: float
    type: str = "priority"


@dataclass(frozen=True)
class Edge:
    id: str
    src: str
    dst: str
    priority: int
    speed_mps: float
    lanes: int = 1
    shape: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Network:
    """A scenario's plain network and its demand: ``routes`` maps a route name to its edge list,
    ``demand_vph`` gives each route's mean flow (vehicles per hour)."""

    kind: str
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    routes: dict[str, tuple[str, ...]]
    demand_vph: dict[str, float]
    roundabout: tuple[tuple[str, ...], tuple[str, ...]] | None = None  # (nodes, edges)


def _cross(kind: str, arms: tuple[str, ...], arm_m: float, major_vph: float, minor_vph: float) -> Network:
    pos = {"E": (1.0, 0.0), "N": (0.0, 1.0), "W": (-1.0, 0.0), "S": (0.0, -1.0)}
    major = {"E", "W"}
    nodes = [Node("C", 0.0, 0.0)] + [Node(a, pos[a][0] * arm_m, pos[a][1] * arm_m, "dead_end") for a in arms]
    edges = []
    for a in arms:
        prio, speed = (3, 13.89) if a in major else (1, 11.11)
        edges.append(Edge(f"{a}_in", a, "C", prio, speed))
        edges.append(Edge(f"{a}_out", "C", a, prio, speed))
    routes: dict[str, tuple[str, ...]] = {}
    demand: dict[str, float] = {}
    for a in arms:
        flow = major_vph if a in major else minor_vph
        dests = [b for b in arms if b != a]
        straight = [b for b in dests if pos[a][0] == -pos[b][0] and pos[a][1] == -pos[b][1]]
        for b in dests:
            routes[f"{a}{b}"] = (f"{a}_in", f"{b}_out")
            # 60 % straight on where there is a straight, the turns share the rest
            share = (0.6 if b in straight else 0.4 / (len(dests) - 1)) if straight else 1.0 / len(dests)
            demand[f"{a}{b}"] = flow * share
    return Network(kind, tuple(nodes), tuple(edges), routes, demand)


def _roundabout(radius_m: float = 20.0, arm_m: float = 40.0, entry_vph: float = 700.0) -> Network:
    names = ("E", "N", "W", "S")
    angles = [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi]
    ring = [Node(f"R{n}", radius_m * math.cos(a), radius_m * math.sin(a)) for n, a in zip(names, angles)]
    outer = [
        Node(n, (radius_m + arm_m) * math.cos(a), (radius_m + arm_m) * math.sin(a), "dead_end")
        for n, a in zip(names, angles)
    ]
    edges = []
    ring_edges = []
    for k in range(4):
        a0, a1 = angles[k], angles[k] + 0.5 * math.pi
        arc = tuple(
            (radius_m * math.cos(a0 + (a1 - a0) * i / 12), radius_m * math.sin(a0 + (a1 - a0) * i / 12))
            for i in range(13)
        )
        eid = f"ring_{names[k]}{names[(k + 1) % 4]}"
        ring_edges.append(eid)
        edges.append(Edge(eid, ring[k].id, ring[(k + 1) % 4].id, 3, 8.33, 1, arc))
    for n in names:
        edges.append(Edge(f"{n}_in", n, f"R{n}", 1, 13.89))
        edges.append(Edge(f"{n}_out", f"R{n}", n, 1, 13.89))
    routes, demand = {}, {}
    for i, a in enumerate(names):
        for j in range(1, 4):  # exits 1, 2, 3 quarters round
            b = names[(i + j) % 4]
            routes[f"{a}{b}"] = (f"{a}_in", *(ring_edges[(i + k) % 4] for k in range(j)), f"{b}_out")
            demand[f"{a}{b}"] = entry_vph * (0.3, 0.45, 0.25)[j - 1]
    return Network(
        "roundabout",
        tuple(ring + outer),
        tuple(edges),
        routes,
        demand,
        (tuple(r.id for r in ring), tuple(ring_edges)),
    )


def _merge(main_vph: float = 560.0, ramp_vph: float = 360.0) -> Network:
    # main road along +x; the ramp comes in from the south-west at 15 degrees and joins at M (0, 0)
    ang = math.radians(15.0)
    nodes = (
        Node("A", -90.0, 0.0, "dead_end"),
        Node("M", 0.0, 0.0),
        Node("B", 60.0, 0.0, "dead_end"),
        Node("R", -90.0 * math.cos(ang), -90.0 * math.sin(ang), "dead_end"),
    )
    edges = (
        Edge("main_in", "A", "M", 3, 16.67),
        Edge("ramp_in", "R", "M", 1, 13.89),
        Edge("main_out", "M", "B", 3, 16.67),
    )
    routes: dict[str, tuple[str, ...]] = {"main": ("main_in", "main_out"), "ramp": ("ramp_in", "main_out")}
    return Network("merge", nodes, edges, routes, {"main": main_vph, "ramp": ramp_vph})


def network(kind: str) -> Network:
    """The plain network and demand of a scenario kind (one of :data:`KINDS`)."""
    if kind == "intersection":
        return _cross(kind, ("E", "N", "W", "S"), 40.0, 690.0, 380.0)
    if kind == "t-junction":
        return _cross(kind, ("E", "W", "S"), 40.0, 780.0, 420.0)
    if kind == "roundabout":
        return _roundabout()
    if kind == "merge":
        return _merge()
    raise ValueError(f"unknown scenario kind {kind!r}; expected one of {', '.join(KINDS)}")


def nodes_xml(net: Network) -> str:
    rows = [
        f'    <node id={quoteattr(n.id)} x="{n.x:.3f}" y="{n.y:.3f}" type={quoteattr(n.type)}/>'
        for n in net.nodes
    ]
    return "<nodes>\n" + "\n".join(rows) + "\n</nodes>\n"


def edges_xml(net: Network) -> str:
    rows = []
    for e in net.edges:
        shape = ""
        if e.shape:
            shape = ' shape="' + " ".join(f"{x:.3f},{y:.3f}" for x, y in e.shape) + '"'
        rows.append(
            f"    <edge id={quoteattr(e.id)} from={quoteattr(e.src)} to={quoteattr(e.dst)} "
            f'priority="{e.priority}" numLanes="{e.lanes}" speed="{e.speed_mps:.2f}"{shape}/>'
        )
    if net.roundabout:
        nodes, edges = net.roundabout
        rows.append(f'    <roundabout nodes="{" ".join(nodes)}" edges="{" ".join(edges)}"/>')
    return "<edges>\n" + "\n".join(rows) + "\n</edges>\n"
