"""Seeded procedural worlds (DESIGN.md section 7, "Generated worlds").

A generated world is a pure function of ``(family, seed, params)``: the same arguments give the same
:class:`~services.sim.world.World` in any process (a ``numpy.random.Generator`` seeded from a fixed
family code and the seed; no global RNG, no ``hash()``). Every world is valid: its start has at
least ``START_CLEARANCE`` to every static shape, and the cells reachable from it on the 0.05 m
occupancy grid inflated by the robot radius plus ``VALID_MARGIN`` make up at least
``MIN_REACHABLE`` of the free space, so random goals drawn from them (``valid_goals``) are
reachable. Worlds are built from the same primitives a TOML world has and validated by the same
parser (``world.parse_world``), so ``world_to_toml(generate_info(...))`` written and loaded again
gives an equal world.

Names: wherever a world is named (``agv sim --world``, a scenario file's ``world``, ``agv train
local|global --world``, ``agv plan``, ``agv demo``), ``gen:FAMILY[:seed=N][:key=value...]`` names a
generated one, e.g. ``gen:warehouse:seed=12:aisle=1.0`` (``world.load_world`` resolves it). A
parameter left out is drawn from the seed; ``movers`` defaults to 0.

Families and their parameters (ranges inclusive; see ``param_specs(family)``):

- ``warehouse``: rack rows with aisles ``aisle`` 0.8-1.6 m wide, rows ``length`` 3-8 m long, ``rows``
  2-6 racks of ``depth`` 0.5-1.2 m, ``cross`` 0-2 cross aisles, end caps on a fraction ``endcaps``
  of the rack ends, ``pallets`` 0-6 pallets on a dock (a wide side aisle that keeps a 1.1 m passage);
- ``clutter``: a walled square room of ``size`` 6-10 m with ``n`` 5-20 boxes and cylinders of random
  size and yaw (or ``density`` per m^2, which sets ``n``);
- ``corridor``: a ``size`` 8-12 m block of corridors ``width`` 0.8-1.5 m wide on a jittered lattice:
  a random spanning tree (turns, junctions, dead ends) plus ``loops`` 0-3 extra links;
- ``office``: a ``size`` 8-14 m floor split into rooms (sides >= ``room`` 2.5-4 m) joined by doorways
  ``door`` 0.8-1.0 m wide (drawn per door unless given), ``furniture`` 0-3 desks per room;
- ``mixed``: one of the four, chosen by the seed (the world is then that family's world for the
  same seed); it takes only the mover parameters;
- every family: ``movers`` 0-4 cylinders on waypoints through the reachable free space, each at
  ``speed`` 0.2-0.6 m/s (drawn per mover unless given), pingpong or loop. Movers use their own
  random stream, so ``gen:warehouse:seed=3:movers=2`` has the static layout of ``gen:warehouse:seed=3``.

API (used by ``agv world gen``, the env, and the benchmark):

- ``generate(family, seed=0, **params) -> World`` and ``generate_info(...) -> Generated`` (the
  world, the family that built it, its resolved parameters, its TOML tables and family features
  such as racks, doors or corridor nodes);
- ``parse_gen_name(name) -> GenSpec`` and ``gen_name(family, seed, **params)``: the canonical name;
  ``load_gen(name) -> World`` (cached);
- ``valid_goals(world, n, rng, start=None, min_distance=1.0, margin=VALID_MARGIN)`` -> [n, 2] and
  ``valid_starts(world, n, rng, margin=..., clearance=START_CLEARANCE)`` -> [n, 3]: random cell
  centres reachable from the world's start (any world, TOML ones too; deterministic per rng state);
  ``reachable_points(world, margin)``: all of them; ``reach(world, margin) -> Reach`` (the cost map
  and the reachable mask; cached per world and margin). ``margin=0.15`` is the planner's inflation;
- ``world_to_toml(generated) -> str``; ``param_specs(family) -> {name: Spec}`` (ranges, help);
- benchmark seeds: ``BENCHMARK_SEED_MIN`` and up are reserved for ``agv bench nav``;
  ``is_benchmark_seed(seed)``, ``check_training_seed(seed)`` and ``check_training_world(name)``
  raise for them, so training never sees a benchmark world.

Bad input (an unknown family or parameter, a value out of range) raises :class:`GenError`, a
``WorldError`` whose message is one line.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.grid import CostMap, GridMap
from services.sim.world import (
    GEN_PREFIX,
    PERIMETER_THICKNESS,
    ROBOT_RADIUS,
    BoxShape,
    CylinderShape,
    Shape,
    World,
    WorldError,
    parse_world,
    point_distance,
    rasterize,
)

FAMILIES = ("warehouse", "clutter", "corridor", "office", "mixed")
BASE_FAMILIES = FAMILIES[:4]
# fixed codes, never hash(): Python salts string hashes per process, and worlds must not change
_CODES = {"warehouse": 1, "clutter": 2, "corridor": 3, "office": 4, "mixed": 5}
_MOVER_STREAM = 1  # second key word of the movers' generator (the layout's stream is untouched by them)

BENCHMARK_SEED_MIN = 1_000_000  # seeds >= this are the benchmark's; training refuses them
MAX_SEED = 2**63 - 1

RES = 0.05  # m: the sim's map resolution, also the grid the validity check runs on
VALID_MARGIN = 0.1  # m beyond the robot radius: the env's goal-sampler margin (GoalSamplerConfig)
START_CLEARANCE = ROBOT_RADIUS + 0.2  # exact clearance of every start to every static shape
START_KEEP = ROBOT_RADIUS + 0.5  # nothing generated (clutter, pallets, mover paths) comes nearer the start
MIN_REACHABLE = 0.85  # share of the inflated free space the start must reach, else redraw
ATTEMPTS = 8  # redraws of a family's random furniture before the best attempt is kept
WALL = PERIMETER_THICKNESS  # internal walls have the perimeter's thickness
DOCK_PASSAGE = 1.1  # m kept free between a warehouse's pallets and its first rack row


class GenError(WorldError):
    """A bad generated-world request: unknown family or parameter, a value outside its range."""


# ---------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Spec:
    """One parameter: its allowed range, and how it is drawn when not given.

    ``draw`` narrows the default draw (a warehouse draws at most one cross aisle so that a default
    world stays about 10 x 10 m, but two may be asked for); ``fixed`` is a default that is not
    drawn (movers: 0); ``optional`` means None is drawn and the builder draws per item (a door
    width per door, a speed per mover)."""

    lo: float
    hi: float
    help: str
    integer: bool = False
    draw: tuple[float, float] | None = None
    fixed: float | None = None
    optional: bool = False


def _spec(lo: float, hi: float, help: str, **kw: Any) -> Any:
    return field(metadata={"spec": Spec(lo, hi, help, **kw)})


def specs_of(cls: type) -> dict[str, Spec]:
    return {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)}


def _check_ranges(obj: Any) -> None:
    """Constructing a parameter set out of range is an error, so a resolved set is always valid."""
    for name, spec in specs_of(type(obj)).items():
        v = getattr(obj, name)
        if v is None and spec.optional:
            continue
        if not spec.lo - 1e-9 <= v <= spec.hi + 1e-9:
            raise GenError(f"{name}={v!r} is outside {spec.lo:g}..{spec.hi:g} ({spec.help})")


@dataclass(frozen=True)
class WarehouseParams:
    aisle: float = _spec(0.8, 1.6, "m, aisle width between rack rows")
    length: float = _spec(3.0, 8.0, "m, length of one rack row segment")
    rows: int = _spec(2, 6, "rack rows", integer=True, draw=(2, 5))
    depth: float = _spec(0.5, 1.2, "m, depth of a rack")
    cross: int = _spec(0, 2, "cross aisles cutting every row", integer=True, draw=(0, 1))
    endcaps: float = _spec(0.0, 1.0, "share of outer rack ends with an end cap")
    pallets: int = _spec(0, 6, "pallets in the open aisles", integer=True)

    def __post_init__(self) -> None:
        _check_ranges(self)


@dataclass(frozen=True)
class ClutterParams:
    size: float = _spec(6.0, 10.0, "m, side of the square room")
    n: int = _spec(5, 20, "boxes and cylinders", integer=True)
    density: float | None = _spec(0.05, 0.5, "obstacles per m^2 (sets n, clipped to 5..20)", optional=True)

    def __post_init__(self) -> None:
        _check_ranges(self)


@dataclass(frozen=True)
class CorridorParams:
    size: float = _spec(8.0, 12.0, "m, side of the square block")
    width: float = _spec(0.8, 1.5, "m, corridor width")
    loops: int = _spec(0, 3, "links beyond the spanning tree (junctions that close loops)", integer=True)

    def __post_init__(self) -> None:
        _check_ranges(self)


@dataclass(frozen=True)
class OfficeParams:
    size: float = _spec(8.0, 14.0, "m, side of the square floor")
    room: float = _spec(2.5, 4.0, "m, smallest room side")
    door: float | None = _spec(0.8, 1.0, "m, doorway width (drawn per door if not given)", optional=True)
    furniture: int = _spec(0, 3, "desks per room", integer=True)

    def __post_init__(self) -> None:
        _check_ranges(self)


@dataclass(frozen=True)
class MixedParams:
    """mixed has no parameters of its own: the family it picks draws its own."""

    def __post_init__(self) -> None:
        _check_ranges(self)


@dataclass(frozen=True)
class MoverParams:
    movers: int = _spec(0, 4, "moving obstacles", integer=True, fixed=0)
    speed: float | None = _spec(0.2, 0.6, "m/s, mover speed (drawn per mover if not given)", optional=True)

    def __post_init__(self) -> None:
        _check_ranges(self)


_PARAMS: dict[str, type] = {"warehouse": WarehouseParams, "clutter": ClutterParams, "corridor": CorridorParams,
                            "office": OfficeParams, "mixed": MixedParams}


def param_specs(family: str) -> dict[str, Spec]:
    """Every parameter a family takes (its own, then the movers'), with ranges and help."""
    _check_family(family)
    return {**specs_of(_PARAMS[family]), **specs_of(MoverParams)}


def _check_family(family: str) -> None:
    if family not in _PARAMS:
        raise GenError(f"{GEN_PREFIX}{family}: unknown family {family!r} (families: {', '.join(FAMILIES)})")


def _coerce(family: str, name: str, value: Any, spec: Spec) -> float | int:
    """A given value, checked against its spec (an integer parameter takes 2 or 2.0, not 2.5)."""
    where = f"{GEN_PREFIX}{family}: {name}"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise GenError(f"{where} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise GenError(f"{where} must be finite, got {value!r}")
    if spec.integer:
        if v != round(v):
            raise GenError(f"{where} must be a whole number, got {value!r}")
        v = int(round(v))
    if not spec.lo - 1e-9 <= v <= spec.hi + 1e-9:
        raise GenError(f"{where}={value!r} is outside {spec.lo:g}..{spec.hi:g} ({spec.help})")
    return v


def _resolve(family: str, cls: type, given: Mapping[str, Any], rng: np.random.Generator) -> Any:
    """Every drawn parameter is drawn, given or not, in field order, so a given value never shifts
    the stream the layout is drawn from (seed 3 with aisle=1.0 is seed 3's layout with 1.0 m aisles)."""
    values: dict[str, Any] = {}
    for name, spec in specs_of(cls).items():
        if spec.fixed is not None:
            v: Any = int(spec.fixed) if spec.integer else float(spec.fixed)
        elif spec.optional:
            v = None
        else:
            lo, hi = spec.draw or (spec.lo, spec.hi)
            # floats on a 1 cm lattice: readable names and TOML, and still inside the range
            v = int(rng.integers(int(lo), int(hi) + 1)) if spec.integer else round(float(rng.uniform(lo, hi)), 2)
        if name in given:
            v = _coerce(family, name, given[name], spec)
        values[name] = v
    try:
        return cls(**values)
    except GenError as e:
        raise GenError(f"{GEN_PREFIX}{family}: {e}") from None


def _split_params(family: str, params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(family parameters, mover parameters); an unknown name is an error that lists the known ones."""
    own, mov = specs_of(_PARAMS[family]), specs_of(MoverParams)
    for k in params:
        if k not in own and k not in mov:
            known = ", ".join([*own, *mov])
            raise GenError(f"{GEN_PREFIX}{family}: unknown parameter {k!r} (known: {known})")
    if family == "clutter" and "n" in params and "density" in params:
        raise GenError(f"{GEN_PREFIX}clutter: give n or density, not both")
    return ({k: v for k, v in params.items() if k in own}, {k: v for k, v in params.items() if k in mov})


# ---------------------------------------------------------------------------- names


@dataclass(frozen=True)
class GenSpec:
    """A parsed ``gen:`` name: family, seed and the given parameters (in the family's order)."""

    family: str
    seed: int
    params: tuple[tuple[str, float | int], ...] = ()

    @property
    def name(self) -> str:
        return gen_name(self.family, self.seed, **dict(self.params))


_NUM = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def is_gen_name(name: object) -> bool:
    return isinstance(name, str) and name.startswith(GEN_PREFIX)


def _fmt(v: float | int) -> str:
    return str(v) if isinstance(v, int) else repr(float(v))


def _check_seed(family: str, seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= MAX_SEED:
        raise GenError(f"{GEN_PREFIX}{family}: seed must be a whole number in 0..{MAX_SEED}, got {seed!r}")
    return int(seed)


def _canonical(family: str, seed: Any, params: Mapping[str, Any]) -> GenSpec:
    """Checked, coerced, ordered: equal requests get equal specs (and one cache entry)."""
    _check_family(family)
    seed = _check_seed(family, seed)
    _split_params(family, params)
    specs = param_specs(family)
    out = tuple((k, _coerce(family, k, params[k], specs[k])) for k in specs if k in params)
    return GenSpec(family, seed, out)


def gen_name(family: str, seed: int = 0, **params: Any) -> str:
    """The canonical name: ``gen:FAMILY:seed=N`` and the given parameters in the family's order."""
    spec = _canonical(family, seed, params)
    return ":".join([f"{GEN_PREFIX}{spec.family}", f"seed={spec.seed}", *(f"{k}={_fmt(v)}" for k, v in spec.params)])


def parse_gen_name(name: str) -> GenSpec:
    """``gen:FAMILY[:seed=N][:key=value...]`` -> GenSpec; GenError (one line) on anything else."""
    if not is_gen_name(name):
        raise GenError(f"{name!r}: a generated world's name starts with {GEN_PREFIX!r}")
    parts = name[len(GEN_PREFIX):].split(":")
    family = parts[0].strip()
    if not family:
        raise GenError(f"{name}: no family (families: {', '.join(FAMILIES)})")
    _check_family(family)
    seed: Any = 0
    params: dict[str, Any] = {}
    seen: set[str] = set()
    for part in parts[1:]:
        key, eq, value = (s.strip() for s in part.partition("="))
        if not eq or not key or not value:
            raise GenError(f"{name}: {part!r} is not key=value (e.g. {GEN_PREFIX}warehouse:seed=12:aisle=1.0)")
        if key in seen:
            raise GenError(f"{name}: {key!r} given twice")
        seen.add(key)
        if not _NUM.match(value):
            raise GenError(f"{name}: {key}={value!r} is not a number")
        num: float | int = int(value) if re.fullmatch(r"[+-]?\d+", value) else float(value)
        if key == "seed":
            if isinstance(num, float):
                raise GenError(f"{name}: seed must be a whole number, got {value!r}")
            seed = num
        else:
            params[key] = num
    return _canonical(family, seed, params)


# ---------------------------------------------------------------------------- benchmark seeds


def is_benchmark_seed(seed: int) -> bool:
    return int(seed) >= BENCHMARK_SEED_MIN


def check_training_seed(seed: int) -> None:
    """Training must never see a benchmark world: raise for a seed in the reserved range."""
    if is_benchmark_seed(seed):
        raise GenError(f"seed {seed} is reserved for the benchmark (seeds >= {BENCHMARK_SEED_MIN:,}); "
                       f"train on seeds below {BENCHMARK_SEED_MIN:,}")


def check_training_world(name: str) -> None:
    """Raise GenError for a gen: name that is malformed or uses a benchmark seed; other names pass."""
    if is_gen_name(name):
        spec = parse_gen_name(name)
        try:
            check_training_seed(spec.seed)
        except GenError as e:
            raise GenError(f"{name}: {e}") from None


# ---------------------------------------------------------------------------- layout


@dataclass
class _Layout:
    """What a family builder returns: the TOML tables of its statics, its start, and features."""

    bounds: tuple[float, float, float, float]
    start: tuple[float, float, float]
    boxes: list[dict[str, Any]] = field(default_factory=list)
    cylinders: list[dict[str, Any]] = field(default_factory=list)
    features: dict[str, Any] = field(default_factory=dict)

    def box(self, cx: float, cy: float, sx: float, sy: float, yaw: float = 0.0) -> dict[str, Any]:
        t = {"center": [_um(cx), _um(cy)], "size": [_um(sx), _um(sy)], "yaw": _um(yaw)}
        self.boxes.append(t)
        return t

    def cylinder(self, cx: float, cy: float, r: float) -> dict[str, Any]:
        t = {"center": [_um(cx), _um(cy)], "radius": _um(r)}
        self.cylinders.append(t)
        return t


def _um(v: float) -> float:
    """To the micrometre: sums like 0.1 + 0.2 read 0.3 in the TOML, not 0.30000000000000004, and
    -0.0 reads 0.0. Builders round their own feature lists the same way, so features match shapes."""
    return round(float(v), 6) + 0.0


def _aabb_half(sx: float, sy: float, yaw: float) -> tuple[float, float]:
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return (sx * c + sy * s) / 2, (sx * s + sy * c) / 2


def _dist_to(shape: Shape, x: float, y: float) -> float:
    return point_distance(shape, x, y)


def _inner(bounds: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """The free rectangle inside the perimeter walls."""
    xmin, ymin, xmax, ymax = bounds
    return xmin + WALL, ymin + WALL, xmax - WALL, ymax - WALL


def _square(side: float) -> tuple[float, float, float, float]:
    h = _um(side / 2)
    return -h, -h, h, h


# --- warehouse --------------------------------------------------------------------------------
def _warehouse(p: WarehouseParams, rng: np.random.Generator) -> Callable[[np.random.Generator], _Layout]:
    """Rack rows along x, ``aisle`` apart; end aisles at both ends, side aisles along the walls,
    ``cross`` cross aisles; with pallets, the bottom side aisle is a dock where they stand, leaving
    a passage of ``DOCK_PASSAGE`` before the racks (a pallet in a rack or end aisle would close it).
    The structure is drawn once; pallets are redrawn per attempt."""
    end = round(float(rng.uniform(1.4, 2.0)), 2)  # room for an end cap (<= 0.4) and a 1 m passage
    cross_w = round(float(rng.uniform(1.2, 2.0)), 2)
    side = round(float(rng.uniform(1.0, 1.6)), 2)
    dock = round(float(rng.uniform(2.4, 3.0)), 2) if p.pallets else side
    segs = p.cross + 1
    W = 2 * WALL + 2 * end + segs * p.length + p.cross * cross_w
    H = 2 * WALL + side + dock + p.rows * p.depth + (p.rows - 1) * p.aisle
    bounds = (_um(-W / 2), _um(-H / 2), _um(W / 2), _um(H / 2))
    x0, y0, x1, y1 = _inner(bounds)
    racks, caps = [], []
    for r in range(p.rows):
        cy = y0 + dock + r * (p.depth + p.aisle) + p.depth / 2
        for s in range(segs):
            lo = x0 + end + s * (p.length + cross_w)
            racks.append((_um(lo + p.length / 2), _um(cy), p.length, p.depth))
        for at_left in (True, False):  # end caps only on the outer ends, facing the end aisles
            if rng.random() < p.endcaps:
                d = round(float(rng.uniform(0.3, 0.4)), 2)
                edge = x0 + end if at_left else x1 - end
                caps.append((_um(edge - d / 2 if at_left else edge + d / 2), _um(cy), d, p.depth))
    left = bool(rng.random() < 0.5)
    sx = _um(x0 + (end - 0.4) / 2 if left else x1 - (end - 0.4) / 2)
    start = (sx, round(float(rng.uniform(y0 + 0.6, y1 - 0.6)), 2), 0.0 if left else math.pi)
    zone = (x0, y0, x1, y0 + dock - DOCK_PASSAGE)  # where a pallet may stand
    features = {"racks": racks, "endcaps": caps, "aisle": p.aisle, "end_aisle": end, "side_aisle": side,
                "dock": dock if p.pallets else None, "cross_aisle": cross_w if p.cross else None}

    def attempt(rng_a: np.random.Generator) -> _Layout:
        lay = _Layout(bounds, start, features=dict(features))
        for cx, cy, sx_, sy_ in racks + caps:
            lay.box(cx, cy, sx_, sy_)
        pallets = []
        zx0, zy0, zx1, zy1 = zone
        for _ in range(p.pallets):
            for _try in range(30):
                dims = (1.2, 0.8) if rng_a.random() < 0.5 else (1.2, 1.0)
                yaw = round(float(rng_a.choice([0.0, math.pi / 2]) + rng_a.uniform(-0.15, 0.15)), 3)
                hx, hy = _aabb_half(*dims, yaw)
                if zx1 - zx0 < 2 * hx or zy1 - zy0 < 2 * hy:
                    continue
                cx = round(float(rng_a.uniform(zx0 + hx, zx1 - hx)), 2)
                cy = round(float(rng_a.uniform(zy0 + hy, zy1 - hy)), 2)
                if _dist_to(BoxShape(cx, cy, dims[0] / 2, dims[1] / 2, yaw), start[0], start[1]) < START_KEEP:
                    continue
                pallets.append(lay.box(cx, cy, *dims, yaw))
                break
        lay.features["pallets"] = pallets
        return lay

    return attempt


# --- clutter ----------------------------------------------------------------------------------
def _clutter(p: ClutterParams, rng: np.random.Generator) -> Callable[[np.random.Generator], _Layout]:
    bounds = _square(p.size)
    x0, y0, x1, y1 = _inner(bounds)
    start = (round(float(rng.uniform(x0 + 1.0, x1 - 1.0)), 2), round(float(rng.uniform(y0 + 1.0, y1 - 1.0)), 2),
             round(float(rng.uniform(-math.pi, math.pi)), 3))
    n = p.n if p.density is None else int(np.clip(round(p.density * p.size * p.size), 5, 20))

    def attempt(rng_a: np.random.Generator) -> _Layout:
        lay = _Layout(bounds, start, features={"n": n})
        placed = 0
        while placed < n:
            if rng_a.random() < 0.4:
                r = round(float(rng_a.uniform(0.1, 0.35)), 2)
                cx = round(float(rng_a.uniform(x0 + r, x1 - r)), 2)
                cy = round(float(rng_a.uniform(y0 + r, y1 - r)), 2)
                if _dist_to(CylinderShape(cx, cy, r), start[0], start[1]) < START_KEEP:
                    continue
                lay.cylinder(cx, cy, r)
            else:
                sx, sy = (round(float(v), 2) for v in rng_a.uniform(0.2, 1.0, 2))
                yaw = round(float(rng_a.uniform(0.0, math.pi)), 3)
                hx, hy = _aabb_half(sx, sy, yaw)
                cx = round(float(rng_a.uniform(x0 + hx, x1 - hx)), 2)
                cy = round(float(rng_a.uniform(y0 + hy, y1 - hy)), 2)
                if _dist_to(BoxShape(cx, cy, sx / 2, sy / 2, yaw), start[0], start[1]) < START_KEEP:
                    continue
                lay.box(cx, cy, sx, sy, yaw)
            placed += 1
        return lay

    return attempt


# --- corridor ---------------------------------------------------------------------------------
def _lattice(span: float, first: float, rng: np.random.Generator) -> list[float]:
    """Node centres along one axis: gaps of about 2.3-3.5 m, jittered by +-15%, filling ``span``."""
    n = max(2, int(span // 2.3))
    gaps = rng.uniform(0.85, 1.15, n)
    gaps *= span / gaps.sum()
    return [round(first + float(v), 3) for v in np.concatenate([[0.0], np.cumsum(gaps)])]


def _corridor(p: CorridorParams, rng: np.random.Generator) -> Callable[[np.random.Generator], _Layout]:
    """Corridors on a jittered lattice: a random depth-first spanning tree (long winding runs, dead
    ends at its leaves) plus ``loops`` extra links; everything that is not corridor is solid, as
    boxes merged into rectangles."""
    bounds = _square(p.size)
    ix0, iy0, ix1, iy1 = _inner(bounds)
    border = 0.3  # solid between the outer corridors and the perimeter
    w = p.width
    first = ix0 + border + w / 2
    span = (ix1 - border - w / 2) - first
    xs, ys = _lattice(span, first, rng), _lattice(span, iy0 + border + w / 2, rng)
    nx, ny = len(xs), len(ys)
    nodes = [(i, j) for i in range(nx) for j in range(ny)]

    def neighbours(n: tuple[int, int]) -> list[tuple[int, int]]:
        i, j = n
        return [(a, b) for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)) if 0 <= a < nx and 0 <= b < ny]

    edges: set[frozenset[tuple[int, int]]] = set()
    root = nodes[int(rng.integers(len(nodes)))]
    seen, stack = {root}, [root]
    while stack:  # randomised depth-first search: long corridors that turn, branch and end
        cur = stack[-1]
        todo = [n for n in neighbours(cur) if n not in seen]
        if not todo:
            stack.pop()
            continue
        nxt = todo[int(rng.integers(len(todo)))]
        edges.add(frozenset((cur, nxt)))
        seen.add(nxt)
        stack.append(nxt)
    # the start is a dead end of the tree, and no extra link touches it: every world keeps one
    leaves = [n for n in nodes if sum(frozenset((n, m)) in edges for m in neighbours(n)) == 1]
    start_node = leaves[int(rng.integers(len(leaves)))]
    spare = sorted({frozenset((a, b)) for a in nodes for b in neighbours(a)} - edges, key=sorted)
    spare = [e for e in spare if start_node not in e]
    for k in rng.permutation(len(spare))[:p.loops]:
        edges.add(spare[int(k)])

    # the plane cut into intervals: even index = solid band (border or gap), odd = a node column/row
    def intervals(c: list[float], lo: float, hi: float) -> list[tuple[float, float]]:
        out = [(lo, c[0] - w / 2)]
        for a, b in zip(c, c[1:]):
            out += [(a - w / 2, a + w / 2), (a + w / 2, b - w / 2)]
        return out + [(c[-1] - w / 2, c[-1] + w / 2), (c[-1] + w / 2, hi)]

    bx, by = intervals(xs, ix0, ix1), intervals(ys, iy0, iy1)

    def free(kx: int, ky: int) -> bool:
        if kx % 2 and ky % 2:
            return True  # a node
        if kx % 2 and 0 < ky < len(by) - 1:  # between rows j and j+1 in column i
            return frozenset(((kx // 2, ky // 2 - 1), (kx // 2, ky // 2))) in edges
        if ky % 2 and 0 < kx < len(bx) - 1:
            return frozenset(((kx // 2 - 1, ky // 2), (kx // 2, ky // 2))) in edges
        return False

    def attempt(rng_a: np.random.Generator) -> _Layout:
        deg = {n: sum(frozenset((n, m)) in edges for m in neighbours(n)) for n in nodes}
        ends = [n for n in nodes if deg[n] == 1]
        sn = start_node
        nb = next(m for m in neighbours(sn) if frozenset((sn, m)) in edges)
        heading = math.atan2(ys[nb[1]] - ys[sn[1]], xs[nb[0]] - xs[sn[0]])
        lay = _Layout(bounds, (xs[sn[0]], ys[sn[1]], round(heading, 6)),
                      features={"width": w, "xs": xs, "ys": ys, "edges": sorted(sorted(e) for e in edges),
                                "dead_ends": ends, "junctions": [n for n in nodes if deg[n] >= 3]})
        # merge solid cells into rectangles: runs along x per band, extended up while identical
        open_: dict[tuple[int, int], tuple[int, int]] = {}  # (kx0, kx1) -> (ky0, ky1)
        rects = []
        for ky in range(len(by) + 1):
            runs = set()
            if ky < len(by):
                kx = 0
                while kx < len(bx):
                    if free(kx, ky):
                        kx += 1
                        continue
                    k0 = kx
                    while kx < len(bx) and not free(kx, ky):
                        kx += 1
                    runs.add((k0, kx - 1))
            for run in list(open_):
                if run not in runs:
                    rects.append((run, open_.pop(run)))
            for run in sorted(runs):
                if run in open_:
                    open_[run] = (open_[run][0], ky)
                else:
                    open_[run] = (ky, ky)
        for (k0, k1), (j0, j1) in sorted(rects):
            xa, xb, ya, yb = bx[k0][0], bx[k1][1], by[j0][0], by[j1][1]
            lay.box((xa + xb) / 2, (ya + yb) / 2, xb - xa, yb - ya)
        return lay

    return attempt


# --- office -----------------------------------------------------------------------------------
def _office(p: OfficeParams, rng: np.random.Generator) -> Callable[[np.random.Generator], _Layout]:
    """Binary space partition of the floor: every split wall gets one doorway, which joins the two
    halves, so all rooms are connected by construction. A split never lands next to a doorway on
    the walls it meets, so no doorway is cut or pushed into a corner."""
    bounds = _square(p.size)
    fx0, fy0, fx1, fy1 = _inner(bounds)
    doors: list[tuple[float, float, str, float]] = []  # (x, y, "x"|"y" = the axis the wall runs along, width)
    walls: list[tuple[float, float, float, float]] = []  # boxes (cx, cy, sx, sy)
    rooms: list[tuple[float, float, float, float]] = []
    todo = [(fx0, fy0, fx1, fy1)]
    keep = 0.6  # m between a doorway's edge and a wall that meets its wall
    while todo:
        x0, y0, x1, y1 = todo.pop()
        rw, rh = x1 - x0, y1 - y0
        axes = [a for a, size in (("v", rw), ("h", rh)) if size >= 2 * p.room]
        big = max(rw, rh) >= 3 * p.room
        if not axes or (not big and rng.random() < 0.4):
            rooms.append((x0, y0, x1, y1))
            continue
        axis = "v" if rw >= rh and "v" in axes else ("h" if "h" in axes else "v")
        lo, hi = (x0, x1) if axis == "v" else (y0, y1)
        cut = None
        for _ in range(20):
            c = round(float(rng.uniform(lo + p.room, hi - p.room)), 2)
            # doorways on the two walls this one would meet: the walls at y0, y1 (a vertical cut) or x0, x1
            near = [d for d in doors if (axis == "v" and d[2] == "x" and d[1] in (y0, y1) and x0 <= d[0] <= x1
                                         and abs(d[0] - c) < d[3] / 2 + keep)
                    or (axis == "h" and d[2] == "y" and d[0] in (x0, x1) and y0 <= d[1] <= y1
                        and abs(d[1] - c) < d[3] / 2 + keep)]
            if not near:
                cut = c
                break
        if cut is None:
            rooms.append((x0, y0, x1, y1))
            continue
        dw = p.door if p.door is not None else round(float(rng.uniform(0.8, 1.0)), 2)
        a, b = (y0, y1) if axis == "v" else (x0, x1)
        dc = round(float(rng.uniform(a + dw / 2 + 0.35, b - dw / 2 - 0.35)), 2)
        for s0, s1 in ((a, dc - dw / 2), (dc + dw / 2, b)):
            if axis == "v":
                walls.append((cut, _um((s0 + s1) / 2), WALL, _um(s1 - s0)))
            else:
                walls.append((_um((s0 + s1) / 2), cut, _um(s1 - s0), WALL))
        doors.append((cut, dc, "y", dw) if axis == "v" else (dc, cut, "x", dw))
        todo += [(x0, y0, cut, y1), (cut, y0, x1, y1)] if axis == "v" else [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    rooms.sort()
    sr = rooms[int(rng.integers(len(rooms)))]
    start = (round((sr[0] + sr[2]) / 2, 2), round((sr[1] + sr[3]) / 2, 2), round(float(rng.uniform(-math.pi, math.pi)), 3))
    door_shapes = [CylinderShape(x, y, w / 2) for x, y, _, w in doors]

    def attempt(rng_a: np.random.Generator) -> _Layout:
        lay = _Layout(bounds, start, features={"doors": list(doors), "rooms": list(rooms), "walls": list(walls)})
        for cx, cy, sx, sy in walls:
            lay.box(cx, cy, sx, sy)
        desks = []
        for x0, y0, x1, y1 in rooms:
            # the room's free interior: half a wall in from its boundary lines
            ix0, iy0, ix1, iy1 = x0 + WALL / 2, y0 + WALL / 2, x1 - WALL / 2, y1 - WALL / 2
            for _ in range(p.furniture):
                for _try in range(20):
                    d, l_ = round(float(rng_a.uniform(0.6, 0.8)), 2), round(float(rng_a.uniform(1.2, 1.6)), 2)
                    side = int(rng_a.integers(4))  # against the wall at x0, x1, y0 or y1
                    if side < 2:
                        sx, sy = d, l_
                        cx = ix0 + d / 2 if side == 0 else ix1 - d / 2
                        cy = float(rng_a.uniform(iy0 + l_ / 2, iy1 - l_ / 2)) if iy1 - iy0 > l_ else None
                    else:
                        sx, sy = l_, d
                        cy = iy0 + d / 2 if side == 2 else iy1 - d / 2
                        cx = float(rng_a.uniform(ix0 + l_ / 2, ix1 - l_ / 2)) if ix1 - ix0 > l_ else None
                    if cx is None or cy is None:
                        continue
                    cx, cy = round(cx, 3), round(cy, 3)
                    desk = BoxShape(cx, cy, sx / 2, sy / 2)
                    if _dist_to(desk, start[0], start[1]) < START_KEEP:
                        continue
                    # a desk keeps 0.7 m from every doorway's centre circle: doorways stay open
                    if any(_dist_to(desk, ds.cx, ds.cy) < ds.radius + 0.7 for ds in door_shapes):
                        continue
                    desks.append(lay.box(cx, cy, sx, sy))
                    break
        lay.features["desks"] = desks
        return lay

    return attempt


_BUILDERS: dict[str, Callable[[Any, np.random.Generator], Callable[[np.random.Generator], _Layout]]] = {
    "warehouse": _warehouse, "clutter": _clutter, "corridor": _corridor, "office": _office}


# ---------------------------------------------------------------------------- analysis


@dataclass(eq=False)
class Reach:
    """The robot's free space: the inflated cost map and the cells reachable from the start."""

    cost: CostMap
    mask: np.ndarray  # bool [H, W], reachable from the start
    fraction: float  # reachable / all inflated-free cells

    @property
    def grid(self) -> GridMap:
        return self.cost.grid

    @functools.cached_property
    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        return np.nonzero(self.mask)

    @functools.cached_property
    def _points(self) -> np.ndarray:
        rows, cols = self.cells
        x, y = self.grid.cell_to_world(rows, cols)
        pts = np.stack([x, y], axis=1)
        pts.flags.writeable = False  # shared by every caller
        return pts

    def points(self) -> np.ndarray:
        """Centres [k, 2] of the reachable cells (read-only, computed once)."""
        return self._points


def _reach_of(world: World, margin: float, start: Sequence[float] | None = None) -> Reach:
    g = rasterize(world, RES)
    cost = CostMap(GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)), ROBOT_RADIUS, margin)
    labels, _ = cost.components()
    sx, sy = (world.start[0], world.start[1]) if start is None else (float(start[0]), float(start[1]))
    r, c = g.cell(sx, sy)
    inside = 0 <= r < g.height and 0 <= c < g.width
    label = int(labels[r, c]) if inside else 0
    if label == 0:  # a start nearer a wall than the inflation: the component of the nearest free cell
        rows, cols = np.nonzero(labels)
        if len(rows):
            i = int(np.argmin((rows - r) ** 2 + (cols - c) ** 2))
            label = int(labels[rows[i], cols[i]])
    mask = labels == label if label else np.zeros(labels.shape, bool)
    free = int((~cost.blocked).sum())
    return Reach(cost, mask, float(mask.sum()) / free if free else 0.0)


_REACH: OrderedDict[tuple[World, float], Reach] = OrderedDict()  # small LRU: a world's grid is ~0.3 MB
_REACH_MAX = 32


def _remember(world: World, margin: float, r: Reach) -> Reach:
    _REACH[(world, margin)] = r
    _REACH.move_to_end((world, margin))
    while len(_REACH) > _REACH_MAX:
        _REACH.popitem(last=False)
    return r


def reach(world: World, margin: float = VALID_MARGIN) -> Reach:
    """Reachable free space of any world from its start (cached per world and margin; movers do
    not change it, so a generated world's check is reused)."""
    key = (world, float(margin))
    hit = _REACH.get(key)
    if hit is not None:
        _REACH.move_to_end(key)
        return hit
    return _remember(world, float(margin), _reach_of(world, float(margin)))


def reachable_points(world: World, margin: float = VALID_MARGIN) -> np.ndarray:
    """Centres [k, 2] of every cell the robot (radius + margin) reaches from the world's start."""
    return reach(world, margin).points()


def valid_goals(world: World, n: int, rng: np.random.Generator, *, start: Sequence[float] | None = None,
                min_distance: float = 1.0, margin: float = VALID_MARGIN) -> np.ndarray:
    """``n`` random goals [n, 2], each a cell centre reachable from ``start`` (default: the world's
    start), at least ``min_distance`` away in a straight line where the free space allows (else the
    farthest cells). Deterministic for a given rng state."""
    r = reach(world, margin) if start is None else _reach_of(world, margin, start)
    pts = r.points()
    if len(pts) == 0:
        raise GenError(f"{world.name}: no free cell reachable from the start")
    s = world.start if start is None else start
    d = np.hypot(pts[:, 0] - float(s[0]), pts[:, 1] - float(s[1]))
    cand = pts[d >= min_distance]
    if len(cand) == 0:
        cand = pts[d >= d.max() - 1e-9]
    return cand[rng.integers(len(cand), size=int(n))]


def valid_starts(world: World, n: int, rng: np.random.Generator, *, margin: float = VALID_MARGIN,
                 clearance: float = START_CLEARANCE) -> np.ndarray:
    """``n`` random starts [n, 3] (x, y, heading) in the world start's reachable space, each with at
    least ``clearance`` to the nearest obstacle on the grid."""
    r = reach(world, margin)
    rows, cols = np.nonzero(r.mask & (r.cost.clearance >= clearance))
    if len(rows) == 0:
        rows, cols = np.nonzero(r.mask)
    if len(rows) == 0:
        raise GenError(f"{world.name}: no free cell reachable from the start")
    pick = rng.integers(len(rows), size=int(n))
    x, y = r.grid.cell_to_world(rows[pick], cols[pick])
    return np.stack([x, y, rng.uniform(-math.pi, math.pi, int(n))], axis=1)


# ---------------------------------------------------------------------------- movers


def _ray_reach(clear: np.ndarray, grid: GridMap, p: np.ndarray, dirs: np.ndarray, need: float,
               start: tuple[float, float, float], keep: float, max_len: float) -> np.ndarray:
    """For rays from p along unit vectors dirs [k, 2]: how far each runs (m) with grid clearance >=
    need at every sample (one per cell length: the band of cells under ``need`` >= 0.2 m around any
    wall is wider than that, so no wall is stepped over) and never within keep of the start."""
    step = grid.resolution
    s = np.arange(1, max(int(max_len / step), 1) + 1) * step
    xs = p[0] + dirs[:, 0:1] * s
    ys = p[1] + dirs[:, 1:2] * s
    r, c = grid.world_to_cell(xs, ys)
    ok = grid.in_bounds(r, c)
    ok &= clear[np.clip(r, 0, grid.height - 1), np.clip(c, 0, grid.width - 1)] >= need
    ok &= np.hypot(xs - start[0], ys - start[1]) >= keep
    first_bad = np.where(ok.all(axis=1), len(s), np.argmin(ok, axis=1))
    return np.where(first_bad > 0, s[np.maximum(first_bad - 1, 0)], 0.0)


def _movers(reach_: Reach, start: tuple[float, float, float], mp: MoverParams,
            rng: np.random.Generator) -> list[dict[str, Any]]:
    """Cylinders on 2-4 waypoints through the reachable space. Each leg runs along a ray from the
    last waypoint (the 4 axis directions and 6 random ones: corridors and aisles are axis-aligned)
    as far as the path keeps the mover's radius plus 5 cm from the statics and ``START_KEEP`` plus
    its radius from the start; the radius shrinks to fit the widest free space there is."""
    out: list[dict[str, Any]] = []
    if mp.movers == 0:
        return out
    grid, clear = reach_.grid, reach_.cost.clearance
    rows, cols = reach_.cells
    pts = reach_.points()
    xmin, ymin, xmax, ymax = grid.bounds
    max_len = min(8.0, math.hypot(xmax - xmin, ymax - ymin))

    def first_point(radius: float) -> np.ndarray | None:
        """A random reachable cell with room for the mover, away from the start: rejection-sampled
        in small batches, since testing every cell of the map costs more than the rest together."""
        for _ in range(12):
            k = rng.integers(len(pts), size=min(48, len(pts)))
            p = pts[k]
            ok = (clear[rows[k], cols[k]] >= radius + 0.1) & (np.hypot(p[:, 0] - start[0], p[:, 1] - start[1])
                                                             >= START_KEEP + radius)
            if ok.any():
                return p[int(np.argmax(ok))]
        return None

    for _ in range(mp.movers):
        radius = round(float(rng.uniform(0.15, 0.3)), 2)
        speed = mp.speed if mp.speed is not None else round(float(rng.uniform(0.2, 0.6)), 2)
        n_wp = int(rng.integers(2, 5))
        path: list[np.ndarray] = []
        # shorter legs, then a slimmer mover, only where the first tries do not fit
        for min_len, slim in ((1.5, 0.0), (1.5, 0.0), (1.5, 0.05), (0.8, 0.05), (0.8, 0.1), (0.4, 0.15)):
            r = max(0.1, round(radius - slim, 2))
            keep = START_KEEP + r
            p0 = first_point(r)
            if p0 is None:
                continue
            path = [p0]
            while len(path) < n_wp:
                ang = np.concatenate([np.arange(4) * (math.pi / 2), rng.uniform(-math.pi, math.pi, 6)])
                dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
                reach_len = _ray_reach(clear, grid, path[-1], dirs, r + 0.05, start, keep, max_len)
                fits = np.flatnonzero(reach_len >= min_len)
                if len(fits) == 0:
                    break
                k = int(fits[int(rng.integers(len(fits)))])
                d = float(rng.uniform(min_len, reach_len[k]))
                path.append(path[-1] + d * dirs[k])
            if len(path) >= 2:
                radius = r
                break
        if len(path) < 2:
            raise GenError("no room for a mover in this world (ask for fewer movers)")
        mode = "pingpong"
        if len(path) >= 3 and rng.random() < 0.5:  # a loop only where the closing leg is clear too
            a, b = path[-1], path[0]
            gap = float(np.hypot(*(b - a)))
            if gap > 1e-6:
                back = _ray_reach(clear, grid, a, ((b - a) / gap)[None], radius + 0.05, start, keep, gap)
                if back[0] >= gap - grid.resolution:
                    mode = "loop"
        out.append({"shape": "cylinder", "radius": radius,
                    "waypoints": [[round(float(x), 3), round(float(y), 3)] for x, y in path],
                    "speed": float(speed), "mode": mode})
    return out


# ---------------------------------------------------------------------------- generation


@dataclass(frozen=True, eq=False)
class Generated:
    """A generated world with what made it: ``family`` is the builder (mixed -> the one it chose),
    ``params`` / ``mover_params`` the resolved parameters, ``raw`` the TOML tables ``world`` was
    parsed from, ``features`` the family's structure (racks, doors, corridor lattice...), and
    ``reachable`` the share of the free space the start reaches."""

    name: str
    family: str
    seed: int
    params: Any
    mover_params: MoverParams
    raw: Mapping[str, Any]
    world: World
    features: Mapping[str, Any]
    reachable: float
    attempts: int


def _raw(name: str, lay: _Layout, movers: list[dict[str, Any]]) -> dict[str, Any]:
    raw: dict[str, Any] = {"name": name, "bounds": [float(v) for v in lay.bounds], "perimeter": True,
                           "start": [float(v) for v in lay.start]}
    if lay.boxes:
        raw["box"] = lay.boxes
    if lay.cylinders:
        raw["cylinder"] = lay.cylinders
    if movers:
        raw["mover"] = movers
    return raw


def _check_start(world: World) -> None:
    """The start clears every static shape by START_CLEARANCE (an internal guarantee, not input)."""
    x, y, _ = world.start
    d = min(_dist_to(s, x, y) for s in world.statics)
    if d < START_CLEARANCE - 1e-6:
        raise AssertionError(f"{world.name}: start {world.start[:2]} clears the statics by {d:.3f} m only")


def generate_info(family: str, seed: int = 0, **params: Any) -> Generated:
    """The world of (family, seed, params) with its parameters and features; GenError on bad input."""
    spec = _canonical(family, seed, params)
    return _generate(spec.family, spec.seed, spec.params)


def generate(family: str, seed: int = 0, **params: Any) -> World:
    """The world of (family, seed, params): pure, deterministic, valid. GenError on bad input."""
    return generate_info(family, seed, **params).world


def load_gen(name: str) -> World:
    """The world a ``gen:`` name names (world.load_world calls this)."""
    spec = parse_gen_name(name)
    return _generate(spec.family, spec.seed, spec.params).world


@functools.lru_cache(maxsize=128)
def _generate(family: str, seed: int, params: tuple[tuple[str, float | int], ...]) -> Generated:
    name = gen_name(family, seed, **dict(params))
    given = dict(params)
    fam_given, mov_given = _split_params(family, given)
    built = family
    if family == "mixed":
        _resolve(family, MixedParams, fam_given, np.random.default_rng([_CODES["mixed"], seed]))
        built = BASE_FAMILIES[int(np.random.default_rng([_CODES["mixed"], seed]).integers(len(BASE_FAMILIES)))]
        fam_given = {}
    rng = np.random.default_rng([_CODES[built], seed])
    fp = _resolve(built, _PARAMS[built], fam_given, rng)
    mp = _resolve(family, MoverParams, mov_given,
                  np.random.default_rng([_CODES[built], seed, _MOVER_STREAM]))
    attempt = _BUILDERS[built](fp, rng)
    best: tuple[float, _Layout, World, Reach] | None = None
    tries = 0
    while tries < ATTEMPTS:
        tries += 1
        lay = attempt(rng)
        w = parse_world(_raw(name, lay, []), source=name, default_name=name)
        r = _reach_of(w, VALID_MARGIN)
        if best is None or r.fraction > best[0]:
            best = (r.fraction, lay, w, r)
        if r.fraction >= MIN_REACHABLE:
            break
    assert best is not None
    frac, lay, w, r = best
    _check_start(w)
    movers = _movers(r, lay.start, mp, np.random.default_rng([_CODES[built], seed, _MOVER_STREAM, 1]))
    raw = _raw(name, lay, movers)
    world = w
    if movers:  # the movers parsed alone (the statics are parsed and checked already): as loading raw would
        only = parse_world({"bounds": raw["bounds"], "perimeter": False, "start": raw["start"], "mover": movers},
                           source=name, default_name=name)
        world = dataclasses.replace(w, movers=only.movers)
    _remember(world, VALID_MARGIN, r)  # the statics are those just checked: valid_goals reuses it
    return Generated(name, built, seed, fp, mp, raw, world, lay.features, frac, tries)


# ---------------------------------------------------------------------------- TOML


def _tv(v: Any) -> str:
    """A TOML value: floats by repr (shortest text that reads back to the same double)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_tv(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def world_to_toml(gen: Generated) -> str:
    """The generated world as a TOML world file (DESIGN.md section 4); loading it gives an equal world."""
    params = {**dataclasses.asdict(gen.params), **dataclasses.asdict(gen.mover_params)}
    lines = [f"# {gen.name}: a generated {gen.family} world (services/sim/procgen.py), "
             "for testing controllers and planners away from the worlds they were tuned on",
             f"# resolved parameters: {' '.join(f'{k}={v}' for k, v in params.items() if v is not None)}",
             f"# reachable share of the free space: {gen.reachable:.3f}", ""]
    for k in ("name", "bounds", "perimeter", "start"):
        lines.append(f"{k} = {_tv(gen.raw[k])}")
    for table in ("box", "cylinder", "mover"):
        for t in gen.raw.get(table, []):
            lines += ["", f"[[{table}]]", *(f"{k} = {_tv(v)}" for k, v in t.items())]
    return "\n".join(lines) + "\n"
