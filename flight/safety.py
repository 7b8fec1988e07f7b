"""A collision-avoidance safety filter on commanded accelerations: control barrier functions (CBF), one small
QP per vehicle, solved exactly by dual coordinate ascent (Hildreth's method), vectorised over the fleet.

It sits between the formation law (or the position LQR) and the setpoint inversion: every vehicle's nominal
commanded acceleration u0 (NED, m/s^2) becomes the closest u (least squares) that satisfies one linear
constraint per neighbour.  Pure: no I/O, no clocks; times (ages) are passed in.  docs/safety.md argues the
choice and states the assumptions.

The barrier (after Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free multirobot
systems", IEEE T-RO 2017, with a reaction time), for vehicle i and a neighbour j with dp = p_i - p_j, d = |dp|,
n = dp / d, dv = v_i - v_j, s = -n . dv the closing speed and s+ = max(s, 0):

    h = d - D_s - tau s+ - s+^2 / (2 alpha)

h >= 0 says the two can still stop before closing to D_s when they brake with a combined deceleration alpha
(alpha = the sum of their braking shares, or only one's for an obstacle) that starts tau late: tau is the delay
from a command to the acceleration it asks for (the attitude loop's lag, `reaction_s`, plus a ground station's
link, `delay_s`).  Enforcing dh/dt >= -gamma h keeps h >= 0 for all time (the set {h >= 0} is forward
invariant, and inside it d >= D_s); with ds/dt = -n . (a_i - a_j) - t, t = (|dv|^2 - s^2) / d, it is linear in
the relative acceleration:

    -n . (a_i - a_j) <= b,   b = (gamma h - s) / (tau + s+ / alpha) + t

With tau = 0 this is Wang et al.'s barrier in its distance form; with tau > 0 the coefficient never vanishes, so
b stays bounded at the boundary (Wang et al.'s square-root form demands an unbounded brake there: one control
period late, it asks for more than the tilt limit allows and the pair closes further).

Two controlled vehicles split b by their braking shares (each takes alpha_i / alpha of it, so if both keep
their half the pair is safe: Wang et al.'s decentralised form); an obstacle (a static cylinder or box, or a
vehicle the ground station does not control) gets no share: the controlled vehicle takes all of b.

Deadlock: for symmetric conflicts (a head-on pair, four vehicles swapping through one point) the QP's answer
is a pure brake along n and the vehicles stop facing each other.  Where a vehicle's nominal command violates
a constraint, a small sideways term (`right_hand_acc_m_s2`, to the vehicle's right of its approach) is added
to the nominal before the projection: everyone turns right, as in traffic, and the projection still keeps
every constraint (the bias changes only what the QP starts from, never its constraints).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from flight.safety_kernel import hildreth
from model.airframe import Airframe

ALL_PAIRS_MAX_N = 16
"""Up to this many bodies the neighbour pairs come from one vectorised all-pairs distance; above, a k-d tree."""


def default_r_safe_m(airframe: Airframe | None = None) -> float:
    """0.5 m centre to centre plus the airframe's size (tip to tip of its arms: 2 l)."""
    a = airframe or Airframe()
    return 0.5 + 2.0 * a.arm_length_m


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    r_safe_m: float = dataclasses.field(default_factory=default_r_safe_m)
    """Smallest allowed centre-to-centre distance between two vehicles, and centre-to-surface to an obstacle."""
    margin_m: float = 0.03
    """The barrier keeps D_s = r_safe + margin: room for the delay between command and acceleration."""
    brake_acc_m_s2: float = 2.0
    """Each vehicle's braking share alpha_i (m/s^2), well inside what the tilt limit allows (g tan 35 deg)."""
    gamma_s: float = 1.5
    """Class-K gain of dh/dt >= -gamma h (1/s)."""
    neighbour_radius_m: float = 3.0
    """Neighbours (and obstacles) farther than this are ignored unless they close on a vehicle fast enough to need
    braking from beyond it: a pair is seen while its distance less its stopping distance with the reaction time,
    d - tau s+ - s+^2 / (2 alpha_i), is within this range (`in_range`; colocated-20's followers close at up to
    4-5 m/s while they spread, and a pair first seen at 3 m closing at 4 m/s was already past saving)."""
    right_hand_acc_m_s2: float = 2.0
    """The sideways deadlock-breaking term added to a nominal command that violates a constraint."""
    lost_growth_max_m: float = 0.1
    """An uncontrolled vehicle's uncertainty radius from its last report on (what its predicted failsafe flight,
    `UncontrolledVehicles`, leaves out: drag, the attitude loop, its own braking; docs/safety.md: the prediction's
    error, measured through the real firmware).  Whole from age 0, not grown to: a radius growing from each report
    enters the barrier as a surface closing at its growth rate, and a vehicle heard at the control rate (every
    report younger than the ramp) would look like one approaching at that rate for ever."""
    lost_carry_s: float = 1.0
    """An uncontrolled vehicle whose failsafe is not known keeps its last velocity this long, then brakes."""
    lost_acc_uncertainty_m_s2: float = 0.01
    """How far the acceleration an uncontrolled vehicle holds may be from the one the ground station last heard
    it asked for (its attitude target's echo, some commands before its last), m/s^2."""
    lost_brake_m_s2: float = 6.0
    """How hard an uncontrolled vehicle's failsafe brakes it to a stop (hold, land: the firmware's position
    loop), m/s^2."""
    tilt_max_rad: float = math.radians(30.0)
    """A changed command is kept within this tilt, |a_h| <= (g - a_z) tan(tilt): ArduPilot's default ANGLE_MAX
    (below the inversion's 35 degrees): a firmware would clip a steeper target, and the ground station's
    interference watch would take the echo of a clipped target for another sender's."""
    gravity_m_s2: float = 9.80665
    iterations: int = 40
    """Sweeps of the dual coordinate ascent at most (it stops once no multiplier moves by 1e-9)."""
    reaction_s: float = 0.1
    """The barrier's reaction time tau (s): the delay from a command to the acceleration it asks for, here the
    attitude loop's lag (docs/safety.md); a ground station adds its link's (`filter(delay_s=...)`)."""

    def __post_init__(self) -> None:
        for name in ("r_safe_m", "brake_acc_m_s2", "gamma_s", "neighbour_radius_m", "tilt_max_rad", "gravity_m_s2",
                     "reaction_s", "lost_brake_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"safety {name} must be a positive number, got {v!r}")
        for name in ("margin_m", "right_hand_acc_m_s2", "lost_growth_max_m", "lost_carry_s",
                     "lost_acc_uncertainty_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"safety {name} must be >= 0, got {v!r}")

    @property
    def d_s_m(self) -> float:
        return self.r_safe_m + self.margin_m


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on the ground: axis at (north, east), from z = 0 up to `height_m`."""

    center_ne_m: tuple[float, float]
    radius_m: float
    height_m: float = 100.0


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box, corners in NED (m)."""

    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]


@dataclasses.dataclass
class UncontrolledVehicles:
    """Vehicles the ground station does not command (lost, silent, on their own failsafe, not in the mission):
    their last known state and its age (s) at the time of the commands being filtered, and what their own
    failsafe does with them from then on, as far as the ground station knows it (`SafetyFilter.predict`):
    the last commanded acceleration held for `acc_hold_s` (the firmware keeps its last attitude target until its
    setpoint timeout), the velocity then kept until `coast_s` (ArduPilot levels and keeps its speed until its
    GCS failsafe lands it), then a brake to a stop.  None: no acceleration, and `SafetyConfig.lost_carry_s`."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    age_s: np.ndarray
    acc_ned_m_s2: np.ndarray | None = None
    """(U, 3) the acceleration its last command asks for (NED, m/s^2)."""
    acc_hold_s: np.ndarray | None = None
    """(U,) how long after its last report it keeps that acceleration (its setpoint timeout), s."""
    coast_s: np.ndarray | None = None
    """(U,) how long after its last report it keeps its velocity before its failsafe brakes it, s (at the latest)."""
    coast_spread_s: np.ndarray | None = None
    """(U,) the failsafe may brake it up to this much earlier (it counts from the last HEARTBEAT it heard)."""
    land_s: np.ndarray | None = None
    """(U,) from this age on its failsafe may be landing it: it is anywhere between its height and the ground
    below it (`ground_z_ned_m`), a vertical segment; None or inf: it stays at its height."""
    ground_z_ned_m: np.ndarray | None = None
    """(U,) the ground below it (NED z of its home)."""

    @classmethod
    def none(cls) -> "UncontrolledVehicles":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))


@dataclasses.dataclass
class SafetyOutput:
    acc_ned_m_s2: np.ndarray
    """Filtered commanded accelerations (K, 3), NED; rows the filter left alone are the nominal's, bit for bit."""
    changed: np.ndarray
    """(K,) bool: the filter changed this vehicle's command."""
    change_m_s2: np.ndarray
    """(K,) |u - u0|."""
    constraints: int
    """Constraints (neighbour pairs and obstacles in range) seen in this update."""


def held_acceleration_ned_m_s2(q_wxyz: np.ndarray, gravity_m_s2: float = 9.80665) -> np.ndarray:
    """(U, 3) the acceleration an attitude target holds a vehicle at (its thrust holding its height: the
    vertical part balances gravity), NED; zero where the attitude is unknown (not finite) or past 60 degrees."""
    q = np.asarray(q_wxyz, float).reshape(-1, 4)
    ok = np.isfinite(q).all(axis=1)
    qn = np.where(ok[:, None], q, [1.0, 0.0, 0.0, 0.0])
    qn = qn / np.linalg.norm(qn, axis=1, keepdims=True)
    w, x, y, z = qn.T
    zb = np.column_stack((2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)))  # body z in NED
    ok &= zb[:, 2] > 0.5
    acc = np.zeros((q.shape[0], 3))
    acc[:, :2] = -gravity_m_s2 * zb[:, :2] / np.where(ok, zb[:, 2], 1.0)[:, None]
    acc[~ok] = 0.0
    return acc


def nearest_on_obstacles(pos_ned_m: np.ndarray, cylinders: tuple[Cylinder, ...], boxes: tuple[Box, ...]):
    """Nearest surface points: (K, C + B, 3) points and (K, C + B) distances (0 inside)."""
    p = np.asarray(pos_ned_m, float)
    out_q, out_d = [], []
    if cylinders:
        c = np.array([cy.center_ne_m for cy in cylinders], float)  # (C, 2)
        r = np.array([cy.radius_m for cy in cylinders], float)
        top = -np.array([cy.height_m for cy in cylinders], float)
        w = p[:, None, :2] - c[None]  # (K, C, 2)
        rho = np.hypot(w[..., 0], w[..., 1])
        scale = np.where(rho > r[None], r[None] / np.maximum(rho, 1e-12), 1.0)
        qh = c[None] + w * scale[..., None]
        qz = np.clip(p[:, None, 2], top[None], 0.0)
        q = np.concatenate((qh, qz[..., None]), axis=-1)
        inside = (rho <= r[None]) & (p[:, None, 2] >= top[None]) & (p[:, None, 2] <= 0.0)
        # inside: the nearest surface point is on the side wall, radially out
        side = c[None] + w * (r[None] / np.maximum(rho, 1e-12))[..., None]
        q = np.where(inside[..., None], np.concatenate((side, p[:, None, 2:3].repeat(len(r), 1)), -1), q)
        out_q.append(q)
        out_d.append(np.where(inside, 0.0, np.linalg.norm(p[:, None] - q, axis=-1)))
    if boxes:
        lo = np.array([b.min_ned_m for b in boxes], float)
        hi = np.array([b.max_ned_m for b in boxes], float)
        q = np.clip(p[:, None], lo[None], hi[None])
        out_q.append(q)
        out_d.append(np.linalg.norm(p[:, None] - q, axis=-1))
    if not out_q:
        return np.zeros((p.shape[0], 0, 3)), np.zeros((p.shape[0], 0))
    return np.concatenate(out_q, axis=1), np.concatenate(out_d, axis=1)


class SafetyFilter:
    """The CBF filter (module docstring); `filter()` is one update of a set of vehicles."""

    def __init__(self, config: SafetyConfig | None = None, *, cylinders: tuple[Cylinder, ...] = (),
                 boxes: tuple[Box, ...] = ()) -> None:
        self.config = config or SafetyConfig()
        self.cylinders = tuple(cylinders)
        self.boxes = tuple(boxes)
        # Load the compiled dual ascent now (numba's on-disk cache: 0.1-0.2 s in a new process), not at its first
        # real use: that is the moment a neighbour or a lost vehicle comes near, and a ground station that stalls
        # then reports the loss late and commands nobody for that long.
        solve_halfspace_qp(np.zeros((1, 3)), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                           np.array([[1.0, 0.0, 0.0]]), np.array([1.0]), 1)

    def predict(self, others: UncontrolledVehicles):
        """Uncontrolled vehicles carried forward by their failsafe (`UncontrolledVehicles`): positions, velocities,
        uncertainty radii and their growth rates now.  From the last report (p0, v0) and age t: the acceleration a0
        held for t_a, the velocity then kept until the failsafe brakes it (at `lost_brake_m_s2`, to a stop) at
        t_c, or up to `coast_spread_s` earlier: the centre is the middle of the two flights, and the radius half
        the distance between them plus `lost_growth_max_m`, and the held acceleration's uncertainty."""
        c = self.config
        age = np.maximum(np.asarray(others.age_s, float), 0.0)
        u = age.size
        a0 = np.zeros((u, 3)) if others.acc_ned_m_s2 is None else np.asarray(others.acc_ned_m_s2, float)
        t_a = np.zeros(u) if others.acc_hold_s is None else np.maximum(np.asarray(others.acc_hold_s, float), 0.0)
        t_c = np.full(u, c.lost_carry_s) if others.coast_s is None else np.asarray(others.coast_s, float)
        t_c = np.maximum(t_c, t_a)
        spread = np.zeros(u) if others.coast_spread_s is None else np.asarray(others.coast_spread_s, float)
        p_late, v_late = self._fly(others, age, a0, t_a, t_c)
        p_early, v_early = self._fly(others, age, a0, t_a, np.maximum(t_c - np.maximum(spread, 0.0), t_a))
        pos, vel = 0.5 * (p_late + p_early), 0.5 * (v_late + v_early)
        apart = 0.5 * np.linalg.norm(p_late - p_early, axis=1)
        radius = np.full(u, c.lost_growth_max_m)
        growing = np.zeros(u)
        # the held acceleration known to within da: off by da t while it is held, da t_a after, until it brakes
        da = c.lost_acc_uncertainty_m_s2
        held = np.minimum(age, t_a)
        kept = np.clip(age - t_a, 0.0, t_c - t_a)
        radius = radius + da * (0.5 * held * held + t_a * kept)
        growing = growing + da * np.where(age < t_a, age, np.where(age < t_c, t_a, 0.0))
        return pos, vel, radius + apart, growing + 0.5 * np.linalg.norm(v_late - v_early, axis=1)

    def _fly(self, others: UncontrolledVehicles, age, a0, t_a, t_c):
        """One failsafe flight (`predict`): position and velocity at `age`."""
        brake = self.config.lost_brake_m_s2
        t1 = np.minimum(age, t_a)[:, None]
        vel = others.vel_ned_m_s + a0 * t1
        pos = others.pos_ned_m + others.vel_ned_m_s * t1 + 0.5 * a0 * t1 * t1
        pos = pos + vel * np.clip(age - t_a, 0.0, t_c - t_a)[:, None]
        speed = np.linalg.norm(vel, axis=1)
        t3 = np.minimum(np.maximum(age - t_c, 0.0), speed / brake)
        unit = vel / np.maximum(speed, 1e-12)[:, None]
        return pos + unit * (speed * t3 - 0.5 * brake * t3 * t3)[:, None], unit * (speed - brake * t3)[:, None]

    def filter(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, acc_ned_m_s2: np.ndarray,
               rows: np.ndarray | None = None, others: UncontrolledVehicles | None = None, *,
               delay_s: float = 0.0, grounded: np.ndarray | None = None) -> SafetyOutput:
        """Filter the nominal commands `acc_ned_m_s2` (K, 3) of vehicles `rows` (K,) of the controlled fleet
        (pos, vel (N, 3): every vehicle the ground station commands, at the commands' time); `rows` None: all N.
        Neighbours are the other controlled vehicles (half of each pair's constraint), `others` and the
        static obstacles (the whole constraint).  `delay_s`: the commands act this much later than the states
        given (a ground station's link), added to the barrier's reaction time.

        `grounded` (N,) bool: vehicles on the ground, not yet lifted off or touched down (the ground station's:
        not `gcs.fleet.Fleet.airborne`, disarmed or 0.3 m above their home at most).
        Such a vehicle is never tilted by the filter: its horizontal command stays the nominal's, bit for bit, and
        it keeps its half of each constraint only by holding back its climb (down to no more than hover thrust);
        a constraint it cannot keep that way (a neighbour level with it, an obstacle beside it) is its
        neighbours': every vehicle that is not grounded takes the whole of its constraint with a grounded one,
        as with an obstacle (docs/safety.md, grounded vehicles)."""
        c = self.config
        pos = np.asarray(pos_ned_m, float)
        vel = np.asarray(vel_ned_m_s, float)
        u0 = np.asarray(acc_ned_m_s2, float)
        n_all = pos.shape[0]
        rows = np.arange(n_all) if rows is None else np.asarray(rows, int)
        k = rows.size
        tau = c.reaction_s + (float(delay_s) if math.isfinite(delay_s) and delay_s > 0.0 else 0.0)
        # ---- constraint rows: (owner row, normal n (away from the neighbour), dv, d, D_s, alpha, share, growth)
        own, nrm_parts, dv_parts, ds_parts, al_parts, sh_parts, pt_parts = [], [], [], [], [], [], []
        a = c.brake_acc_m_s2
        fin = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        on_ground = np.zeros(n_all, bool) if grounded is None else np.asarray(grounded, bool).reshape(n_all)
        ii, jj = self._pairs(pos, vel, rows, fin, tau)
        if ii.size:
            own.append(ii)
            dp = pos[rows[ii]] - pos[jj]
            nrm_parts.append(dp)
            dv_parts.append(vel[rows[ii]] - vel[jj])
            ds_parts.append(np.full(ii.size, c.d_s_m))
            # a grounded neighbour cannot give way sideways: the other takes the whole constraint, as with an
            # obstacle (its own braking only); between two vehicles in the air, or for the grounded one, half
            give_way = on_ground[jj] & ~on_ground[rows[ii]]
            al_parts.append(np.where(give_way, a, 2.0 * a))
            sh_parts.append(np.where(give_way, 1.0, 0.5))
            pt_parts.append(np.ones(ii.size, bool))
        if others is not None and len(others.pos_ned_m):
            opos, ovel, orad, ogrow = self.predict(others)
            ok = np.isfinite(opos).all(axis=1) & np.isfinite(ovel).all(axis=1)
            low = opos[:, 2].copy()  # the lowest it may be: the ground once its failsafe may be landing it
            if others.land_s is not None and others.ground_z_ned_m is not None:
                ground = np.asarray(others.ground_z_ned_m, float)
                landing = (np.asarray(others.age_s, float) >= np.asarray(others.land_s, float)) & np.isfinite(ground)
                low = np.where(landing, np.maximum(low, ground), low)
            near = np.broadcast_to(opos[None], (k, len(opos), 3)).copy()  # nearest point of each: on its segment
            near[..., 2] = np.clip(pos[rows][:, None, 2], opos[None, :, 2], low[None])
            dp = pos[rows][:, None] - near  # (K, U, 3)
            dist = np.linalg.norm(dp, axis=-1)
            closing = np.einsum("kuj,kuj->ku", dp, ovel[None] - vel[rows][:, None]) / np.maximum(dist, 1e-12)
            ri, oj = np.nonzero(self.in_range(dist - orad[None], closing + ogrow[None], tau) & ok[None])
            if ri.size:
                own.append(ri)
                nn = dp[ri, oj] / np.maximum(dist[ri, oj], 1e-12)[:, None]
                nrm_parts.append(dp[ri, oj])
                # the uncertainty radius grows towards us: the obstacle's surface closes at `growing`
                dv_parts.append(vel[rows[ri]] - ovel[oj] - ogrow[oj][:, None] * nn)
                ds_parts.append(c.d_s_m + orad[oj])
                al_parts.append(np.full(ri.size, a))
                sh_parts.append(np.ones(ri.size))
                pt_parts.append(low[oj] <= opos[oj, 2])  # a segment: its curvature term dropped (conservative)
        if self.cylinders or self.boxes:
            q, dist = nearest_on_obstacles(pos[rows], self.cylinders, self.boxes)
            closing = -np.einsum("kcj,kj->kc", pos[rows][:, None] - q, vel[rows]) / np.maximum(dist, 1e-12)
            ri, oj = np.nonzero(self.in_range(dist, closing, tau))
            if ri.size:
                own.append(ri)
                dp = pos[rows[ri]] - q[ri, oj]
                nrm_parts.append(dp)
                dv_parts.append(vel[rows[ri]])
                ds_parts.append(np.full(ri.size, c.d_s_m))
                al_parts.append(np.full(ri.size, a))
                sh_parts.append(np.ones(ri.size))
                pt_parts.append(np.zeros(ri.size, bool))
        if not own:
            return SafetyOutput(u0, np.zeros(k, bool), np.zeros(k), 0)
        owner = np.concatenate(own)
        dp = np.concatenate(nrm_parts)
        dv = np.concatenate(dv_parts)
        d = np.maximum(np.linalg.norm(dp, axis=1), 1e-9)
        n = dp / d[:, None]
        d_s = np.concatenate(ds_parts)
        alpha = np.concatenate(al_parts)
        share = np.concatenate(sh_parts)
        b = share * barrier_bound(d, n, dv, d_s, alpha, c.gamma_s, tau, np.concatenate(pt_parts))
        g = -n  # constraint g . u_i <= b
        n_constraints = int(owner.size)
        viol = np.einsum("ij,ij->i", g, u0[owner]) - b
        bad_rows = viol > 0.0
        if not bad_rows.any():
            return SafetyOutput(u0, np.zeros(k, bool), np.zeros(k), n_constraints)
        # only vehicles with a violated constraint are solved (every one of their constraints, violated or not)
        act = np.unique(owner[bad_rows])
        keep = np.isin(owner, act)
        owner, g, b, n = owner[keep], g[keep], b[keep], n[keep]
        out = u0.copy()
        changed = np.zeros(k, bool)
        low = on_ground[rows[act]]  # grounded: no tilt, only its climb held back (`_climb_held`); the QP for the others
        mine = low[np.searchsorted(act, owner)]
        if low.any():
            out[act[low]] = self._climb_held(u0[act[low]], act[low], owner[mine], g[mine], b[mine])
            changed[act[low]] = (out[act[low]] != u0[act[low]]).any(axis=1)
        if not low.all():
            air = act[~low]
            out[air] = self._solve(u0, air, owner[~mine], g[~mine], b[~mine], n[~mine], viol[keep][~mine])
            changed[air] = True
        change = np.linalg.norm(out - u0, axis=1)
        return SafetyOutput(out, changed, change, n_constraints)

    @staticmethod
    def _climb_held(u0: np.ndarray, act: np.ndarray, owner: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Grounded vehicles `act` (sorted; nominal commands u0 (A, 3)): the horizontal command kept, and each row
        g . u <= b kept by the vertical alone where it bounds the climb (g_z < 0: a neighbour above): u_z raised
        to the largest of those bounds, never above max(u0_z, 0) (hover thrust: it waits on the ground, it is not
        pressed into it).  Rows it cannot keep so (g_z >= 0) are its neighbours', who take them whole."""
        u = u0.copy()
        loc = np.searchsorted(act, owner)
        gz = g[:, 2]
        up = gz < -1e-9
        bound = np.full(act.size, -np.inf)
        rhs = b - g[:, 0] * u0[loc, 0] - g[:, 1] * u0[loc, 1]
        np.maximum.at(bound, loc[up], rhs[up] / gz[up])
        u[:, 2] = np.minimum(np.maximum(u0[:, 2], bound), np.maximum(u0[:, 2], 0.0))
        return u

    def _solve(self, u0: np.ndarray, act: np.ndarray, owner: np.ndarray, g: np.ndarray, b: np.ndarray,
               n: np.ndarray, viol: np.ndarray) -> np.ndarray:
        """The QP of the vehicles `act` (sorted) over their rows: the right-hand bias, never down, the tilt limit."""
        c = self.config
        start = u0[act].copy()
        if c.right_hand_acc_m_s2 > 0.0:
            # the vehicle's right of its approach (-n): (n_e, -n_n); summed over its violated constraints
            side = np.column_stack((n[:, 1], -n[:, 0], np.zeros(len(n))))
            hn = np.hypot(side[:, 0], side[:, 1])
            # weighted by how far the nominal breaks the row (full at 1 m/s^2), so the bias grows continuously
            # from zero: a step in the command would be a step in the attitude target
            weight = np.clip(viol / 1.0, 0.0, 1.0)
            side = side / np.maximum(hn, 1e-9)[:, None] * weight[:, None]
            loc = np.searchsorted(act, owner)
            push = np.zeros((act.size, 3))
            np.add.at(push, loc, side)
            pn = np.linalg.norm(push, axis=1)
            start += push * (c.right_hand_acc_m_s2 * np.minimum(pn, 1.0) / np.maximum(pn, 1e-9))[:, None]
        # the filter never adds downward acceleration (u_z <= u0_z, NED): a vehicle low over the ground could
        # be pushed into it; climbing or turning out of a conflict is always allowed
        owner = np.concatenate((owner, act))
        g = np.concatenate((g, np.tile([0.0, 0.0, 1.0], (act.size, 1))))
        b = np.concatenate((b, u0[act, 2]))
        u = solve_halfspace_qp(start, owner, act, g, b, c.iterations)
        h_max = np.maximum(c.gravity_m_s2 - u[:, 2], 0.0) * math.tan(c.tilt_max_rad)
        h_norm = np.hypot(u[:, 0], u[:, 1])
        steep = h_norm > h_max
        if steep.any():
            u[steep, :2] *= (h_max[steep] / h_norm[steep])[:, None]
        return u

    def in_range(self, dist: np.ndarray, closing_m_s: np.ndarray, tau_s: float) -> np.ndarray:
        """Whether a neighbour at `dist` closing at `closing_m_s` is seen: its distance less the stopping distance
        with the reaction time (one vehicle's braking alone), d - tau s+ - s+^2 / (2 alpha_i), within
        `neighbour_radius_m`.  Bodies at rest or opening: d < radius, as before."""
        sp = np.maximum(np.nan_to_num(closing_m_s, nan=0.0), 0.0)
        return dist - tau_s * sp - sp * sp / (2.0 * self.config.brake_acc_m_s2) < self.config.neighbour_radius_m

    def _pairs(self, pos: np.ndarray, vel: np.ndarray, rows: np.ndarray, fin: np.ndarray, tau_s: float):
        """(row index into `rows`, neighbour index into pos) for every neighbour within range (`in_range`): those
        within the range, and those beyond it but within its stopping distance at the fastest closing speed the
        states allow (the fastest of `rows` plus the fastest of all), kept by their own closing speed."""
        c = self.config
        n = pos.shape[0]
        if n < 2:
            return np.zeros(0, int), np.zeros(0, int)
        speed = np.linalg.norm(np.where(fin[:, None], vel, 0.0), axis=1)
        s_max = float(speed[rows].max() + speed.max())
        r = c.neighbour_radius_m
        r_far = r + tau_s * s_max + s_max * s_max / (2.0 * c.brake_acc_m_s2)
        if n <= ALL_PAIRS_MAX_N:
            dp = pos[rows][:, None] - pos[None]
            dist = np.linalg.norm(dp, axis=-1)
            ok = (rows[:, None] != np.arange(n)[None]) & fin[rows][:, None] & fin[None]
            close = (dist < r) & ok
            far = (dist >= r) & (dist < r_far) & ok
            if far.any():  # beyond the range: seen only if closing fast enough
                fi, fj = np.nonzero(far)
                close[fi, fj] = self.in_range(dist[fi, fj], -np.einsum("ij,ij->i", dp[fi, fj], vel[rows[fi]] - vel[fj])
                                              / dist[fi, fj], tau_s)
            ii, jj = np.nonzero(close)
            return ii, jj
        p = np.where(fin[:, None], pos, 1e12 + np.arange(n)[:, None] * 1e6)  # non-finite: far away from all
        tree = cKDTree(p)
        if rows.size == n and np.array_equal(rows, np.arange(n)):
            pairs = tree.query_pairs(r_far, output_type="ndarray")
            if pairs.size == 0:
                return np.zeros(0, int), np.zeros(0, int)
            ii, jj = np.concatenate((pairs[:, 0], pairs[:, 1])), np.concatenate((pairs[:, 1], pairs[:, 0]))
        else:
            sub = cKDTree(p[rows])
            m = sub.sparse_distance_matrix(tree, r_far, output_type="ndarray")
            ii, jj = m["i"].astype(int), m["j"].astype(int)
            keep = rows[ii] != jj
            ii, jj = ii[keep], jj[keep]
        if r_far > r:
            dp = pos[rows[ii]] - pos[jj]
            dist = np.linalg.norm(dp, axis=1)
            keep = dist < r
            far = ~keep
            if far.any():
                keep[far] = self.in_range(dist[far], -np.einsum("ij,ij->i", dp[far], vel[rows[ii[far]]] - vel[jj[far]])
                                          / dist[far], tau_s)
            ii, jj = ii[keep], jj[keep]
        return ii, jj


def clear_landing_shift(live_ne_m: np.ndarray, rest_ne_m: np.ndarray, clearance_m: np.ndarray, *,
                        max_shift_m: float = 15.0, step_m: float = 0.25, directions: int = 32) -> np.ndarray | None:
    """The smallest horizontal shift (2,) of a formation's landing spots `live_ne_m` (L, 2) (north, east) that puts
    every one at least `clearance_m` (U,) from each place `rest_ne_m` (U, 2) where a vehicle it does not command may
    be at rest on the ground: zero if they are clear already; else the first clear one of `directions` headings at
    radii `step_m`, 2 `step_m`, ... up to `max_shift_m` (the nearest on that grid); None when none is.

    A vertical descent above such a place is a constraint the filter cannot resolve sideways: its least change
    to a descent blocked by a vehicle's column below is to stop descending, and the formation would hover above it
    until the landing ran out (docs/safety.md, "Landing clear of the lost")."""
    live = np.asarray(live_ne_m, float).reshape(-1, 2)
    rest = np.asarray(rest_ne_m, float).reshape(-1, 2)
    need = np.asarray(clearance_m, float).reshape(-1)
    if not live.size or not rest.size:
        return np.zeros(2)
    ang = 2.0 * np.pi * np.arange(directions) / directions
    radii = np.arange(1, int(np.floor(max_shift_m / step_m + 1e-9)) + 1) * step_m
    shifts = np.vstack([np.zeros((1, 2)), (radii[:, None, None] * np.stack((np.cos(ang), np.sin(ang)), -1)[None])
                        .reshape(-1, 2)])  # by radius: the first clear one is the smallest on the grid
    for k in range(0, shifts.shape[0], 256):  # (bounded temporaries: 256 x L x U distances at a time)
        d = shifts[k:k + 256, None, None, :] + live[None, :, None, :] - rest[None, None, :, :]
        clear = np.all(np.hypot(d[..., 0], d[..., 1]) >= need[None, None, :], axis=(1, 2))
        if clear.any():
            return shifts[k + int(np.argmax(clear))].copy()
    return None


def barrier_bound(d: np.ndarray, n: np.ndarray, dv: np.ndarray, d_s: np.ndarray, alpha: np.ndarray,
                  gamma_s: float, tau_s: float, point: np.ndarray) -> np.ndarray:
    """b of -n . (a_i - a_j) <= b (module docstring), vectorised over pairs: with s = -n . dv, s+ = max(s, 0),

        h = d - D_s - tau s+ - s+^2 / (2 alpha),   b = (gamma h - s) / (tau + s+ / alpha) + t

    For s <= 0 (opening) the same expression is kept (continuous at s = 0, where h = d - D_s): a bound on how
    hard the two may start closing.  Inside D_s (a start too close, a growing uncertainty) it drives the gap
    back: at rest, -n . da <= gamma (d - D_s) / tau < 0.

    `point`: the neighbour is a point (a vehicle), whose distance curves by t = (|dv|^2 - (n . dv)^2) / d.  For a
    convex obstacle (cylinder, box) the distance's curvature term is >= 0 but smaller (0 on a face, over the
    axis distance on a cylinder's side): it is dropped, which is conservative."""
    gap = d - d_s
    nv = np.einsum("ij,ij->i", n, dv)
    s = -nv
    sp = np.maximum(s, 0.0)
    h = gap - tau_s * sp - sp * sp / (2.0 * alpha)
    tangential = np.where(point, (np.einsum("ij,ij->i", dv, dv) - nv * nv) / d, 0.0)
    return (gamma_s * h - s) / (tau_s + sp / alpha) + tangential


def solve_halfspace_qp(u0: np.ndarray, owner: np.ndarray, act: np.ndarray, g: np.ndarray, b: np.ndarray,
                       iterations: int, *, compiled: bool = True) -> np.ndarray:
    """min |u - u0|^2 s.t. g_r . u_owner(r) <= b_r, for every vehicle in `act` at once (rows g unit length).

    Hildreth's dual coordinate ascent: lambda_r <- max(0, lambda_r + g_r . u - b_r), u = u0 - sum lambda_r g_r;
    it converges to the QP's exact solution (the Euclidean projection onto the polyhedron) when it is not
    empty.  The constraints are packed per vehicle (A, R, 3) and swept column by column: by the compiled kernel
    (flight.safety_kernel), or with `compiled=False` by `hildreth_numpy`, its oracle.
    """
    loc = np.searchsorted(act, owner)
    order = np.argsort(loc, kind="stable")
    loc_s = loc[order]
    first = np.searchsorted(loc_s, np.arange(act.size))
    rank = np.arange(loc_s.size) - first[loc_s]
    r_max = int(rank.max()) + 1
    gp = np.zeros((act.size, r_max, 3))
    bp = np.full((act.size, r_max), np.inf)
    gp[loc_s, rank] = g[order]
    bp[loc_s, rank] = b[order]
    valid = np.isfinite(bp)
    bp = np.where(valid, bp, 0.0)
    u = np.array(u0, dtype=float)  # a copy, C-ordered
    if compiled:
        return hildreth(gp, bp, valid, u, int(iterations))
    return hildreth_numpy(gp, bp, valid, u, iterations)


def hildreth_numpy(gp: np.ndarray, bp: np.ndarray, valid: np.ndarray, u: np.ndarray, iterations: int) -> np.ndarray:
    """The dual ascent over arrays (the kernel's oracle): the same sweeps, the same stopping rule."""
    lam = np.zeros(bp.shape)
    for _ in range(max(1, iterations)):
        moved = 0.0
        for r in range(bp.shape[1]):
            gr = gp[:, r]
            step = gr[:, 0] * u[:, 0] + gr[:, 1] * u[:, 1] + gr[:, 2] * u[:, 2] - bp[:, r]
            new = np.where(valid[:, r], np.maximum(0.0, lam[:, r] + step), 0.0)
            dl = new - lam[:, r]
            u -= dl[:, None] * gr
            lam[:, r] = new
            moved = max(moved, float(np.abs(dl).max()))
        if moved < 1e-9:  # the multipliers settled: u is the projection (feasible and optimal)
            break
    return u
