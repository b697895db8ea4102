"""Heterogeneous drivers and the demand of one log, as a SUMO route file.

Each vehicle gets its own ``vType``: a driver class (:data:`DRIVER_CLASSES`) sets SUMO's
car-following (Krauss: ``accel``, ``decel``, ``sigma`` imperfection, ``tau`` reaction time/desired
headway, ``minGap``, ``speedFactor``) and junction-model parameters (``impatience``, the accepted
gap ``jmTimegapMinor``, ``jmIgnoreFoeProb`` / ``jmIgnoreFoeSpeed``: ignore a foe that has the
right of way with this probability per step when it is slower than this, ``jmIgnoreJunctionFoeProb``:
ignore a foe already inside the junction, ``actionStepLength``: how often the driver decides, i.e. a
reaction delay), and every value but the action step is jittered by a uniform factor within
+-``JITTER`` so that no two drivers are alike. Sizes are drawn per vehicle. Departures are a Poisson
process per route. All randomness comes from the ``numpy.random.Generator`` passed in, so a seed
fixes the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from nabrt.services.scenarios.networks import Network

__all__ = ["DRIVER_CLASSES", "CLASS_MIX", "Vehicle", "draw_vehicles", "routes_xml", "JITTER"]

#: per class: SUMO vType attributes (car-following and junction model)
DRIVER_CLASSES: dict[str, dict[str, float]] = {
    "cautious": {
        "accel": 2.0,
        "decel": 4.0,
        "emergencyDecel": 8.0,
        "sigma": 0.2,
        "tau": 1.5,
        "minGap": 3.0,
        "speedFactor": 0.9,
        "impatience": 0.0,
        "jmTimegapMinor": 2.0,
        "jmIgnoreFoeProb": 0.0,
        "jmIgnoreFoeSpeed": 0.0,
        "jmIgnoreJunctionFoeProb": 0.0,
        "actionStepLength": 0.5,
    },
    "normal": {
        "accel": 2.6,
        "decel": 4.5,
        "emergencyDecel": 8.0,
        "sigma": 0.5,
        "tau": 1.0,
        "minGap": 2.5,
        "speedFactor": 1.0,
        "impatience": 0.3,
        "jmTimegapMinor": 1.0,
        "jmIgnoreFoeProb": 0.0,
        "jmIgnoreFoeSpeed": 0.0,
        "jmIgnoreJunctionFoeProb": 0.1,
        "actionStepLength": 0.8,
    },
    "assertive": {
        "accel": 3.0,
        "decel": 5.0,
        "emergencyDecel": 8.0,
        "sigma": 0.6,
        "tau": 1.0,
        "minGap": 2.0,
        "speedFactor": 1.1,
        "impatience": 0.7,
        "jmTimegapMinor": 0.5,
        "jmIgnoreFoeProb": 0.05,
        "jmIgnoreFoeSpeed": 5.0,
        "jmIgnoreJunctionFoeProb": 0.2,
        "actionStepLength": 1.0,
    },
    "reckless": {
        "accel": 3.5,
        "decel": 6.0,
        "emergencyDecel": 8.0,
        "sigma": 0.8,
        "tau": 1.0,
        "minGap": 1.0,
        "speedFactor": 1.2,
        "impatience": 1.0,
        "jmTimegapMinor": 0.2,
        "jmIgnoreFoeProb": 0.7,
        "jmIgnoreFoeSpeed": 20.0,
        "jmIgnoreJunctionFoeProb": 0.9,
        "actionStepLength": 1.0,
    },
}
#: share of each class among the drivers
CLASS_MIX: dict[str, float] = {"cautious": 0.2, "normal": 0.4, "assertive": 0.2, "reckless": 0.2}
JITTER = 0.15
_BOUNDED = {"sigma", "impatience", "jmIgnoreFoeProb", "jmIgnoreJunctionFoeProb"}  # in [0, 1]
_STEPPED = {"actionStepLength"}  # a multiple of the 0.1 s step, not jittered


@dataclass(frozen=True)
class Vehicle:
    id: str
    depart_s: float
    route: str
    driver: str
    params: dict[str, float]
    length_m: float
    width_m: float


def draw_vehicles(
    net: Network,
    seconds: float,
    rng: np.random.Generator,
    mix: dict[str, float] | None = None,
    demand_scale: float = 1.0,
) -> list[Vehicle]:
    """Every vehicle departing in [0, seconds), sorted by (departure, route), ids ``v0000``, ..."""
    if seconds <= 0 or demand_scale <= 0:
        raise ValueError("seconds and demand_scale must be > 0")
    mix = CLASS_MIX if mix is None else mix
    names = sorted(mix)
    if set(names) - set(DRIVER_CLASSES) or any(mix[n] < 0 for n in names) or sum(mix.values()) <= 0:
        raise ValueError(f"driver mix must give non-negative shares of {sorted(DRIVER_CLASSES)}")
    probs = np.array([mix[n] for n in names], dtype=np.float64)
    probs /= probs.sum()
    departs: list[tuple[float, str]] = []
    for route in sorted(net.routes):
        rate = net.demand_vph[route] * demand_scale / 3600.0
        t = 0.0
        while rate > 0:
            t += float(rng.exponential(1.0 / rate))
            if t >= seconds:
                break
            departs.append((round(t, 1), route))
    departs.sort()
    out = []
    for i, (t, route) in enumerate(departs):
        driver = names[int(rng.choice(len(names), p=probs))]
        params = {}
        for k, v in DRIVER_CLASSES[driver].items():
            if k in _STEPPED:
                params[k] = v
                continue
            val = v * float(rng.uniform(1.0 - JITTER, 1.0 + JITTER))
            params[k] = round(min(val, 1.0) if k in _BOUNDED else val, 3)
        length = round(float(rng.uniform(4.0, 5.2)), 2)
        width = round(float(rng.uniform(1.7, 2.0)), 2)
        out.append(Vehicle(f"v{i:04d}", t, route, driver, params, length, width))
    return out


def routes_xml(net: Network, vehicles: list[Vehicle]) -> str:
    """SUMO route file: one vType per vehicle, the routes, the vehicles in departure order."""
    rows = ["<routes>"]
    for v in vehicles:
        attrs = " ".join(f'{k}="{val:g}"' for k, val in sorted(v.params.items()))
        rows.append(
            f'    <vType id="t_{v.id}" vClass="passenger" length="{v.length_m:g}" width="{v.width_m:g}" '
            f'{attrs} carFollowModel="Krauss"/>'
        )
    for name in sorted(net.routes):
        rows.append(f'    <route id={quoteattr("r_" + name)} edges="{" ".join(net.routes[name])}"/>')
    for v in vehicles:
        rows.append(
            f'    <vehicle id="{v.id}" type="t_{v.id}" route={quoteattr("r_" + v.route)} '
            f'depart="{v.depart_s:.1f}" departLane="best" departSpeed="max"/>'
        )
    rows.append("</routes>")
    return "\n".join(rows) + "\n"
