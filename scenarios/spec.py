"""Scenario specifications: built-in names (the paper's scenarios) or TOML files, validated.

A TOML file holds the same keys as `ScenarioSpec` (see docs/scenarios.md); `base = "paper-s1"` starts from a
built-in and overrides what the file gives.  Every error is a `ScenarioError` with a one-line message.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

from flight.planner import PAPER_RECTANGLE_NED_M
from flight.safety import Box, Cylinder, SafetyConfig, SafetyFilter, default_r_safe_m
from flight.shapes import SHAPES
from model.airframe import Airframe

SPAWN_LAYOUTS = ("co-located", "line", "grid")
NOISE_CHANNELS = ("angle", "torque", "force")


class ScenarioError(ValueError):
    """A scenario name, file or value is wrong; the message is one line for the user."""


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """Band-limited white noise (Simulink's block): a Gaussian of variance P / Ts held for Ts.

    `power` is in the unit of `power_unit`: "deg2s" (deg^2 s, angle channel), "rad2s", "n2s" (force) or
    "nm2s" (torque).  The paper's "0.1 PSD" on theta is read as power = 0.1 deg^2 s with Ts = 0.1 s: a held
    pitch offset of 1 degree RMS, drawn independently for every vehicle (docs/model.md).
    """

    channel: str = "angle"
    axis: str = "pitch"
    power: float = 0.1
    power_unit: str = "deg2s"
    sample_time_s: float = 0.1
    t_start_s: float = 12.0
    t_end_s: float | None = None
    common: bool = False
    vehicles: tuple[int, ...] | None = None
    seed: int = 12

    def sitl_arg(self) -> str:
        """This noise as swarm-sitl's --noise CH:AXIS:P:TS:START[:END] (P in SI units)."""
        end = "" if self.t_end_s is None else f":{self.t_end_s!r}"
        return f"{self.channel}:{self.axis}:{self.power_si()!r}:{self.sample_time_s!r}:{self.t_start_s!r}{end}"

    def power_si(self) -> float:
        scale = {"deg2s": (math.pi / 180.0) ** 2, "rad2s": 1.0, "n2s": 1.0, "nm2s": 1.0}
        if self.power_unit not in scale:
            raise ScenarioError(f"noise power_unit must be one of {sorted(scale)}, got {self.power_unit!r}")
        return self.power * scale[self.power_unit]


@dataclasses.dataclass(frozen=True)
class WindSpec:
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drag_n_per_m_s: float = 0.05
    gust_sigma_m_s: tuple[float, float, float] | None = None
    gust_length_m: tuple[float, float, float] = (50.0, 50.0, 10.0)
    seed: int = 7


@dataclasses.dataclass(frozen=True)
class EventSpec:
    """Something that happens to a vehicle in flight.  `silence`: vehicle `vehicle` (0 = the leader) falls silent
    and deaf at mission time `t_s` (from the take-off), and flies on its own failsafe (PX4's offboard loss:
    hold where it is, land after `land_after_s`); the ground station (or the offline runner) promotes the first
    follower if it led, and the others re-form about it (docs/safety.md, leader-loss-hover)."""

    kind: str = "silence"
    vehicle: int = 0
    t_s: float = 0.0
    land_after_s: float = 5.0


@dataclasses.dataclass(frozen=True)
class ObstacleSpec:
    """A static obstacle: a vertical cylinder standing on the ground (`center_ne_m`, `radius_m`, `height_m`)
    or an axis-aligned box (`min_ned_m`, `max_ned_m`)."""

    kind: str = "cylinder"
    center_ne_m: tuple[float, float] | None = None
    radius_m: float | None = None
    height_m: float = 100.0
    min_ned_m: tuple[float, float, float] | None = None
    max_ned_m: tuple[float, float, float] | None = None

    def build(self):
        """The flight.safety obstacle (Cylinder or Box); ScenarioError when a field is missing or wrong."""
        def nums(name, v, k):
            if (v is None or isinstance(v, (str, bytes)) or len(v) != k
                    or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
                raise ScenarioError(f"{self.kind} obstacle: {name} must be {k} finite numbers, got {v!r}")
            return tuple(float(c) for c in v)

        if self.kind == "cylinder":
            c = nums("center_ne_m", self.center_ne_m, 2)
            for name in ("radius_m", "height_m"):
                v = getattr(self, name)
                if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                    raise ScenarioError(f"cylinder obstacle: {name} must be a positive number, got {v!r}")
            return Cylinder(c, float(self.radius_m), float(self.height_m))
        if self.kind == "box":
            lo, hi = nums("min_ned_m", self.min_ned_m, 3), nums("max_ned_m", self.max_ned_m, 3)
            if not all(a < b for a, b in zip(lo, hi)):
                raise ScenarioError(f"box obstacle: min_ned_m {lo} must be below max_ned_m {hi} on every axis")
            return Box(lo, hi)
        raise ScenarioError(f"obstacle kind must be cylinder or box, got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class ReshapeSpec:
    """The followers' slots move, in flight, to a new formation: a `shape` (with `spacing_m`, default the
    scenario's) or explicit `slots_frd_m`, follower j to slot j (no reassignment: the plan is what it says),
    in a straight line on one minimum-jerk timing.  Timing: `leg` (0-based) moves with that leg of the
    leader's path (same start and duration), else from `t_after_path_start_s` with the spread's limits."""

    shape: str | None = None
    spacing_m: float | None = None
    slots_frd_m: tuple[tuple[float, float, float], ...] | None = None
    leg: int | None = None
    t_after_path_start_s: float = 0.0


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    name: str = "paper-s1"
    description: str = ""
    n_vehicles: int = 3
    shape: str = "triangle"
    spacing_m: float = 10.0
    altitude_m: float = 1.0
    path_ned_m: tuple[tuple[float, float, float], ...] = PAPER_RECTANGLE_NED_M
    """Waypoints of the leader's path (NED, m), flown after take-off and spread-out."""
    path_v_max_m_s: float = 0.5
    path_a_max_m_s2: float = 0.5
    climb_v_max_m_s: float = 0.5
    climb_a_max_m_s2: float = 0.5
    spread_v_max_m_s: float = 2.0
    spread_a_max_m_s2: float = 1.0
    spread_start_fraction: float = 0.5
    """The followers start moving to their slots when this fraction of the take-off has elapsed."""
    hold_after_spread_s: float = 1.0
    hold_after_path_s: float = 2.0
    ground_hold_s: float = 1.0
    spawn: str = "co-located"
    spawn_radius_m: float = 0.8
    """Co-located start: followers on pads this far from the leader, on their slot bearings (docs/model.md)."""
    control_hz: float = 200.0
    physics_hz: float = 400.0
    seed: int = 1
    noise: tuple[NoiseSpec, ...] = ()
    wind: WindSpec | None = None
    burst: bool = False
    """True when the noise is a short burst whose recovery time is measured."""
    slots_frd_m: tuple[tuple[float, float, float], ...] | None = None
    """Explicit formation slots (forward, right, down from the leader, m) instead of `shape`; the co-located
    pads are these scaled by spawn_radius_m / spacing_m."""
    reshape: tuple[ReshapeSpec, ...] = ()
    """In-flight formation changes, in order (docs/scenarios.md)."""
    obstacles: tuple[ObstacleSpec, ...] = ()
    events: tuple[EventSpec, ...] = ()
    """Vehicles falling silent in flight (EventSpec)."""
    safety: bool = True
    """The collision-avoidance filter (flight.safety, docs/safety.md) on every commanded acceleration."""
    r_safe_m: float | None = None
    """Smallest allowed separation; None: 0.5 m plus the airframe's size (flight.safety.default_r_safe_m)."""

    def __post_init__(self) -> None:
        validate(self)

    @property
    def n_followers(self) -> int:
        return self.n_vehicles - 1

    def replace(self, **changes) -> "ScenarioSpec":
        return dataclasses.replace(self, **changes)

    def static_obstacles(self, ground_ned_m=None) -> tuple[tuple[Cylinder, ...], tuple[Box, ...]]:
        """The obstacles in the scenario's frame (the leader's pad at the origin), or in a ground station's frame
        where the leader stands at `ground_ned_m` (moved with the path, as `build_plan` moves it)."""
        built = [o.build() for o in self.obstacles]
        cyl = tuple(o for o in built if isinstance(o, Cylinder))
        box = tuple(o for o in built if isinstance(o, Box))
        if ground_ned_m is None:
            return cyl, box
        n, e = float(ground_ned_m[0]), float(ground_ned_m[1])
        cyl = tuple(dataclasses.replace(o, center_ne_m=(o.center_ne_m[0] + n, o.center_ne_m[1] + e)) for o in cyl)
        box = tuple(Box((o.min_ned_m[0] + n, o.min_ned_m[1] + e, o.min_ned_m[2]),
                        (o.max_ned_m[0] + n, o.max_ned_m[1] + e, o.max_ned_m[2])) for o in box)
        return cyl, box

    def r_safe_for(self, airframe: Airframe | None = None) -> float:
        return self.r_safe_m if self.r_safe_m is not None else default_r_safe_m(airframe)

    def safety_filter(self, airframe: Airframe | None = None, obstacles=None) -> SafetyFilter | None:
        """The scenario's collision-avoidance filter (its r_safe and static obstacles, or `obstacles` as
        `static_obstacles` gives them in a fleet's frame); None when it is off."""
        if not self.safety:
            return None
        cylinders, boxes = self.static_obstacles() if obstacles is None else obstacles
        return SafetyFilter(SafetyConfig(r_safe_m=self.r_safe_for(airframe)), cylinders=cylinders, boxes=boxes)


def validate(s: ScenarioSpec) -> None:
    def positive(name: str, v: Any) -> None:
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise ScenarioError(f"scenario {s.name!r}: {name} must be a positive number, got {v!r}")

    if not isinstance(s.n_vehicles, int) or isinstance(s.n_vehicles, bool) or not 1 <= s.n_vehicles <= 10000:
        raise ScenarioError(f"scenario {s.name!r}: n_vehicles must be an integer from 1 to 10000, got {s.n_vehicles!r}")
    if s.shape not in SHAPES:
        raise ScenarioError(f"scenario {s.name!r}: unknown shape {s.shape!r}; valid shapes: {', '.join(SHAPES)}")
    if s.spawn not in SPAWN_LAYOUTS:
        raise ScenarioError(f"scenario {s.name!r}: unknown spawn {s.spawn!r}; valid: {', '.join(SPAWN_LAYOUTS)}")
    for name in ("spacing_m", "altitude_m", "path_v_max_m_s", "path_a_max_m_s2", "climb_v_max_m_s",
                 "climb_a_max_m_s2", "spread_v_max_m_s", "spread_a_max_m_s2", "control_hz", "physics_hz",
                 "spawn_radius_m"):
        positive(name, getattr(s, name))
    for name in ("hold_after_spread_s", "hold_after_path_s", "ground_hold_s"):
        v = getattr(s, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ScenarioError(f"scenario {s.name!r}: {name} must be >= 0, got {v!r}")
    if not 0.0 <= s.spread_start_fraction <= 1.0:
        raise ScenarioError(f"scenario {s.name!r}: spread_start_fraction must be within [0, 1]")
    ratio = s.physics_hz / s.control_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(f"scenario {s.name!r}: physics_hz must be an integer multiple of control_hz")
    if len(s.path_ned_m) < 1:
        raise ScenarioError(f"scenario {s.name!r}: path_ned_m needs at least one waypoint")
    for w in s.path_ned_m:
        if len(w) != 3 or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in w):
            raise ScenarioError(f"scenario {s.name!r}: every waypoint must be three finite numbers, got {w!r}")
        if w[2] >= 0:
            raise ScenarioError(f"scenario {s.name!r}: waypoint {w!r} is not above the ground (NED z must be < 0)")
    if s.r_safe_m is not None:
        positive("r_safe_m", s.r_safe_m)
    if not isinstance(s.safety, bool):
        raise ScenarioError(f"scenario {s.name!r}: safety must be true or false, got {s.safety!r}")
    if s.slots_frd_m is not None:
        _check_slots(s, "slots_frd_m", s.slots_frd_m)
    for rs in s.reshape:
        if (rs.shape is None) == (rs.slots_frd_m is None):
            raise ScenarioError(f"scenario {s.name!r}: a reshape needs exactly one of shape and slots_frd_m")
        if rs.shape is not None and rs.shape not in SHAPES:
            raise ScenarioError(f"scenario {s.name!r}: unknown reshape shape {rs.shape!r}; valid shapes: {', '.join(SHAPES)}")
        if rs.slots_frd_m is not None:
            _check_slots(s, "reshape slots_frd_m", rs.slots_frd_m)
        if rs.spacing_m is not None:
            positive("reshape spacing_m", rs.spacing_m)
        if rs.leg is not None and not (isinstance(rs.leg, int) and not isinstance(rs.leg, bool)
                                       and 0 <= rs.leg < len(s.path_ned_m)):
            raise ScenarioError(f"scenario {s.name!r}: reshape leg must be a path leg index from 0 to "
                                f"{len(s.path_ned_m) - 1}, got {rs.leg!r}")
        if not (isinstance(rs.t_after_path_start_s, (int, float)) and math.isfinite(rs.t_after_path_start_s)):
            raise ScenarioError(f"scenario {s.name!r}: reshape t_after_path_start_s must be a number")
    for ob in s.obstacles:
        ob.build()
    for ev in s.events:
        if ev.kind != "silence":
            raise ScenarioError(f"scenario {s.name!r}: event kind must be silence, got {ev.kind!r}")
        if not (isinstance(ev.vehicle, int) and not isinstance(ev.vehicle, bool) and 0 <= ev.vehicle < s.n_vehicles):
            raise ScenarioError(f"scenario {s.name!r}: event vehicle must be a vehicle index 0..{s.n_vehicles - 1}, "
                                f"got {ev.vehicle!r}")
        for name in ("t_s", "land_after_s"):
            v = getattr(ev, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ScenarioError(f"scenario {s.name!r}: event {name} must be a number >= 0, got {v!r}")
    for nz in s.noise:
        if nz.channel not in NOISE_CHANNELS:
            raise ScenarioError(f"scenario {s.name!r}: noise channel must be one of {NOISE_CHANNELS}")
        nz.power_si()
        positive("noise sample_time_s", nz.sample_time_s)


def _check_slots(s: ScenarioSpec, name: str, slots) -> None:
    if len(slots) != s.n_followers or not all(
            len(w) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in w)
            for w in slots):
        raise ScenarioError(f"scenario {s.name!r}: {name} must be {s.n_followers} slots of three finite numbers "
                            f"[forward, right, down]")


PAPER_S2_NOISE = NoiseSpec()
BUILTIN: dict[str, ScenarioSpec] = {}


def _builtin() -> dict[str, ScenarioSpec]:
    s1 = ScenarioSpec(name="paper-s1", description="3 UAVs, triangle, d = 10 m, co-located start, 1 m rectangle")
    paper = {
        "paper-s1": s1,
        "paper-s1-d1": s1.replace(name="paper-s1-d1", spacing_m=1.0,
                                  description="paper-s1 with d = 1 m"),
        "paper-s2": s1.replace(name="paper-s2", noise=(PAPER_S2_NOISE,),
                               description="paper-s1 with band-limited white noise on pitch from t = 12 s "
                                           "(P = 0.1 deg^2 s, Ts = 0.1 s: 1 deg RMS)"),
        "paper-s2-burst": s1.replace(
            name="paper-s2-burst", burst=True,
            noise=(NoiseSpec(power=40.0, t_start_s=16.0, t_end_s=17.0),),
            description="paper-s1 with a 1 s burst of pitch noise at t = 16 s (P = 40 deg^2 s, Ts = 0.1 s: "
                        "20 deg RMS)"),
    }
    return paper | _builtin_files(paper)


BUILTIN_DIR = Path(__file__).parent / "builtin"


def _builtin_files(bases: dict[str, ScenarioSpec]) -> dict[str, ScenarioSpec]:
    """The built-in scenarios kept as TOML (scenarios/builtin/*.toml), by file name; `base` may name a paper one."""
    out = {}
    for p in sorted(BUILTIN_DIR.glob("*.toml")):
        out[p.stem] = from_mapping(tomllib.loads(p.read_text(encoding="utf-8")), origin=p.stem, bases=bases)
    return out


def builtin_names() -> list[str]:
    return list(_builtin())


def _tuple3(v) -> tuple:
    if isinstance(v, (str, bytes)) or len(v) != 3 or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in v):
        raise ValueError(f"expected three numbers, got {v!r}")
    return tuple(float(c) for c in v)


def from_mapping(data: dict[str, Any], *, origin: str, bases: dict[str, ScenarioSpec] | None = None) -> ScenarioSpec:
    data = dict(data)
    base_name = data.pop("base", None)
    if base_name and bases is not None:
        if base_name not in bases:
            raise ScenarioError(f"{origin}: unknown base {base_name!r}; valid: {', '.join(bases)}")
        base = bases[base_name]
    else:
        base = get_builtin(base_name) if base_name else ScenarioSpec(name=str(data.get("name", origin)))
    fields = {f.name for f in dataclasses.fields(ScenarioSpec)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ScenarioError(f"{origin}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    changes: dict[str, Any] = {}
    for key, value in data.items():
        if key == "path_ned_m":
            try:
                changes[key] = tuple(_tuple3(w) for w in value)
            except (TypeError, ValueError):
                raise ScenarioError(f"{origin}: path_ned_m: every waypoint must be three numbers [north, east, down]") from None
        elif key == "noise":
            items = value if isinstance(value, list) else [value]
            if not all(isinstance(it, dict) for it in items):
                raise ScenarioError(f"{origin}: noise must be a table or an array of tables ([[noise]])")
            try:
                changes[key] = tuple(NoiseSpec(**{k: (tuple(v) if k == "vehicles" else v) for k, v in it.items()})
                                     for it in items)
            except TypeError as exc:
                raise ScenarioError(f"{origin}: bad [noise] table: {exc}") from None
        elif key in ("slots_frd_m",):
            try:
                changes[key] = tuple(_tuple3(w) for w in value)
            except (TypeError, ValueError):
                raise ScenarioError(f"{origin}: {key}: every slot must be three numbers [forward, right, down]") from None
        elif key in ("reshape", "obstacles", "events"):
            cls = {"reshape": ReshapeSpec, "obstacles": ObstacleSpec, "events": EventSpec}[key]
            items = value if isinstance(value, list) else [value]
            if not all(isinstance(it, dict) for it in items):
                raise ScenarioError(f"{origin}: {key} must be an array of tables ([[{key}]])")
            try:
                changes[key] = tuple(cls(**{k: (tuple(tuple(x) if isinstance(x, list) else x for x in v)
                                                 if isinstance(v, list) else v) for k, v in it.items()})
                                     for it in items)
            except TypeError as exc:
                raise ScenarioError(f"{origin}: bad [[{key}]] table: {exc}") from None
        elif key == "wind":
            try:
                w = dict(value)
                for k in ("wind_ned_m_s", "gust_sigma_m_s", "gust_length_m"):
                    if k in w and w[k] is not None:
                        w[k] = _tuple3(w[k])
                changes[key] = WindSpec(**w)
            except (TypeError, ValueError) as exc:
                raise ScenarioError(f"{origin}: bad [wind] table: {exc}") from None
        else:
            changes[key] = value
    if "name" not in changes:
        changes["name"] = origin
    try:
        return dataclasses.replace(base, **changes)
    except TypeError as exc:
        raise ScenarioError(f"{origin}: {exc}") from None


def add_safety_arguments(parser) -> None:
    """--no-safety and --r-safe, the same on swarm-sim run and swarm-gcs run."""
    parser.add_argument("--no-safety", action="store_true",
                        help="switch the collision-avoidance filter off (docs/safety.md)")
    parser.add_argument("--r-safe", type=float, default=None, metavar="M",
                        help="smallest allowed separation, m (default: the scenario's, else 0.5 m plus the airframe)")


def with_safety_arguments(spec: ScenarioSpec, args) -> ScenarioSpec:
    """The spec with the CLI's --no-safety / --r-safe applied (ScenarioError on a bad value)."""
    changes: dict[str, Any] = {}
    if getattr(args, "no_safety", False):
        changes["safety"] = False
    if getattr(args, "r_safe", None) is not None:
        changes["r_safe_m"] = args.r_safe
    return spec.replace(**changes) if changes else spec


def get_builtin(name: str) -> ScenarioSpec:
    b = _builtin()
    if name not in b:
        raise ScenarioError(f"unknown scenario {name!r}; built-in scenarios: {', '.join(b)} (or a .toml file)")
    return b[name]


def load(name_or_path: str | Path) -> ScenarioSpec:
    """A built-in name or a path to a TOML file -> a validated spec."""
    text = str(name_or_path)
    if text in _builtin():
        return _builtin()[text]
    p = Path(text)
    if p.suffix.lower() == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file {text!r} does not exist")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"scenario file {text!r} is not valid TOML: {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read scenario file {text!r}: {exc}") from None
        try:
            return from_mapping(data, origin=p.stem)
        except ScenarioError:
            raise
        except (TypeError, ValueError, AttributeError) as exc:  # a value of the wrong type deep in a table
            raise ScenarioError(f"scenario file {text!r}: bad value: {exc}") from None
    return get_builtin(text)
