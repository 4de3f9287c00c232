"""Time-parameterised reference along a 3-D polyline, with feed-forward velocity/acceleration.

The trajectory is a chain of phases; in each the velocity moves between two constant vectors
v_a -> v_b along the cubic smoothstep s(tau) = 3 tau^2 - 2 tau^3 (tau = (t - t0) / T):
    v(t) = v_a + (v_b - v_a) s(tau)
    p(t) = p0 + v_a T tau + (v_b - v_a) T (tau^3 - tau^4 / 2)
    a(t) = (v_b - v_a) 6 tau (1 - tau) / T,   j(t) = (v_b - v_a) (6 - 12 tau) / T^2
so the acceleration is continuous (zero at every phase boundary), |a| <= 1.5 |dv| / T and
|j| <= 6 |dv| / T^2; T is chosen so both stay within the limits.

Phases: speed ramps and cruise along a leg; corner blends (v_c u_in -> v_c u_out), which round a
corner symmetrically, starting d = v_c T / 2 before it and ending d after it, cutting it by at
most 0.375 d sin(theta / 2) (theta = turn angle); hovers (dwell, yaw turns). Turns sharper than
`max_blend_turn_deg`, and the first and last waypoint, are flown stop-and-go (v_c = 0). The
corner speed is the highest that keeps the cut within `max_corner_cut_m`, fits both legs, and
respects the legs' speed limits; leg peak speeds follow from the legs' lengths.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from services.common.flight import GRAVITY, Reference
from services.common.frames import euler_to_quat, quat_multiply, rotmat_to_quat, wrap_pi
from services.shared.planning.config import TrajectoryLimits


@dataclass
class Leg:
    """Metadata of the leg from waypoint i to waypoint i + 1."""
    kind: str = "search"      # takeoff | transit | search | turn | return | land | inspect | ...
    lane: int = -1            # lane id for search lanes, -1 otherwise
    speed_mps: float = 5.0    # horizontal speed limit on this leg
    vspeed_mps: float = 2.0   # vertical speed limit on this leg
    yaw: float | None = None  # yaw to hold on this leg [rad, ENU]; None = keep the previous one


@dataclass
class Phase:
    t0: float
    T: float
    p0: np.ndarray
    va: np.ndarray
    vb: np.ndarray
    yaw0: float
    yaw1: float
    leg: int
    kind: str  # ramp | cruise | blend | hover | stop


def _ramp_time(dv: float, lim: TrajectoryLimits) -> float:
    dv = abs(dv)
    if dv <= 0:
        return 0.0
    return max(1.5 * dv / lim.max_accel_mps2, math.sqrt(6.0 * dv / lim.max_jerk_mps3))


def _yaw_time(dpsi: float, lim: TrajectoryLimits) -> float:
    dpsi = abs(dpsi)
    if dpsi < 1e-9:
        return 0.0
    return 1.5 * dpsi / math.radians(lim.max_yaw_rate_dps)


class Trajectory:
    """Build with `Trajectory.through(points, legs, limits)`; sample with `sample(t)`."""

    def __init__(self, phases: list[Phase], points: np.ndarray, legs: list[Leg],
                 leg_end_t: list[float]):
        self.phases = phases
        self.points = points
        self.legs = legs
        self.leg_end_t = leg_end_t
        self._t0 = [p.t0 for p in phases]
        self.duration = phases[-1].t0 + phases[-1].T if phases else 0.0

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def through(cls, points, legs: list[Leg], limits: TrajectoryLimits, *, t0: float = 0.0,
                initial_velocity=None, initial_yaw: float | None = None,
                dwell_s: dict[int, float] | None = None) -> "Trajectory":
        """A trajectory through `points` (N, 3) ENU, leg i from point i to i + 1 described by
        legs[i]. initial_velocity: start moving (a smooth stop comes first). dwell_s:
        {waypoint index: hover seconds}."""
        pts = np.asarray(points, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
            raise ValueError("trajectory points must be an (N, 3) array with N >= 1")
        if not np.all(np.isfinite(pts)):
            raise ValueError("trajectory points must be finite")
        if len(legs) != len(pts) - 1:
            raise ValueError(f"need {len(pts) - 1} legs for {len(pts)} points, got {len(legs)}")
        dwell_s = dict(dwell_s or {})
        lim = limits
        phases: list[Phase] = []
        t = t0
        yaw = 0.0 if initial_yaw is None else float(initial_yaw)
        # A smooth stop from the current velocity, then the polyline from where it ends.
        if initial_velocity is not None and np.linalg.norm(initial_velocity) > 1e-6:
            v0 = np.asarray(initial_velocity, float)
            T = _ramp_time(float(np.linalg.norm(v0)), lim)
            phases.append(Phase(t, T, pts[0].copy(), v0, np.zeros(3), yaw, yaw, 0, "stop"))
            t += T
            pts = pts.copy()
            pts[0] = pts[0] + v0 * T / 2
        # Merge coincident points (zero-length legs), keeping the later leg's metadata.
        keep_pts, keep_legs, dwell_new = [pts[0]], [], {}
        for i in range(1, len(pts)):
            if np.linalg.norm(pts[i] - keep_pts[-1]) < 1e-6:
                if i - 1 in dwell_s:
                    dwell_new[len(keep_pts) - 1] = dwell_new.get(len(keep_pts) - 1, 0) + dwell_s[i - 1]
                continue
            if i - 1 in dwell_s:
                dwell_new[len(keep_pts) - 1] = dwell_new.get(len(keep_pts) - 1, 0) + dwell_s[i - 1]
            keep_pts.append(pts[i])
            keep_legs.append(legs[i - 1])
        if len(pts) - 1 in dwell_s:
            dwell_new[len(keep_pts) - 1] = dwell_new.get(len(keep_pts) - 1, 0) + dwell_s[len(pts) - 1]
        pts, legs, dwell_s = np.array(keep_pts), keep_legs, dwell_new
        n = len(legs)
        if n == 0:
            T = dwell_s.get(0, 0.0)
            phases.append(Phase(t, max(T, 1e-3), pts[0], np.zeros(3), np.zeros(3), yaw, yaw, 0,
                                "hover"))
            return cls(phases, pts, [Leg(kind="hover")], [t + T])
        d = np.diff(pts, axis=0)
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        vmax = np.array([_leg_speed(u[i], legs[i]) for i in range(n)])
        yaws = []
        for i in range(n):
            if legs[i].yaw is not None:
                yaw = legs[i].yaw
            elif lim.yaw_mode == "along_track" and np.hypot(u[i, 0], u[i, 1]) > 0.5:
                yaw = math.atan2(u[i, 1], u[i, 0])
            yaws.append(yaw)
        # Corner speeds at interior waypoints.
        vc = np.zeros(n + 1)
        theta = np.zeros(n + 1)
        for i in range(1, n):
            cosang = float(np.clip(np.dot(u[i - 1], u[i]), -1.0, 1.0))
            theta[i] = math.acos(cosang)
            if theta[i] > math.radians(lim.max_blend_turn_deg) or i in dwell_s:
                continue
            vc[i] = _corner_speed(theta[i], min(vmax[i - 1], vmax[i]),
                                  0.5 * min(L[i - 1], L[i]), lim)
        # Make every leg's straight part long enough for its ramps; lower corners if not.
        for _ in range(4 * n + 4):
            changed = False
            for i in range(n):
                ls = L[i] - _blend_dist(vc[i], theta[i], lim) - _blend_dist(vc[i + 1], theta[i + 1], lim)
                need = _ramp_dist(vc[i], vc[i + 1], lim)
                if need > ls + 1e-9:
                    j = i if vc[i] > vc[i + 1] else i + 1
                    vc[j] = _fit_corner(vc, theta, L, j, lim)
                    changed = True
            if not changed:
                break
        leg_end_t = [0.0] * n
        for i in range(n):
            # Corner blend at waypoint i (second half belongs to leg i).
            if i > 0 and vc[i] > 0:
                db = _blend_dist(vc[i], theta[i], lim)
                Tb = 2 * db / vc[i]
                phases.append(Phase(t, Tb, pts[i] - u[i - 1] * db, vc[i] * u[i - 1], vc[i] * u[i],
                                    yaws[i - 1], yaws[i], i - 1, "blend"))
                leg_end_t[i - 1] = t + Tb / 2
                t += Tb
            elif i > 0:
                leg_end_t[i - 1] = t
            # Stopped at waypoint i: dwell, then turn yaw if needed.
            if vc[i] == 0:
                if i > 0:
                    prev_yaw = yaws[i - 1]
                else:
                    prev_yaw = yaws[0] if initial_yaw is None else float(initial_yaw)
                hold = dwell_s.get(i, 0.0)
                if hold > 0:
                    phases.append(Phase(t, hold, pts[i].copy(), np.zeros(3), np.zeros(3),
                                        prev_yaw, prev_yaw, i, "hover"))
                    t += hold
                dpsi = wrap_pi(yaws[i] - prev_yaw)
                Ty = _yaw_time(dpsi, lim)
                if Ty > 0:
                    phases.append(Phase(t, Ty, pts[i].copy(), np.zeros(3), np.zeros(3), prev_yaw,
                                        prev_yaw + dpsi, i, "hover"))
                    t += Ty
            # Straight part of leg i.
            da = _blend_dist(vc[i], theta[i], lim)
            db = _blend_dist(vc[i + 1], theta[i + 1], lim)
            start = pts[i] + u[i] * da
            ls = max(L[i] - da - db, 0.0)
            vp = _peak_speed(vc[i], vc[i + 1], vmax[i], ls, lim)
            d_up = _ramp_dist(vc[i], vp, lim)
            d_dn = _ramp_dist(vp, vc[i + 1], lim)
            d_cr = max(ls - d_up - d_dn, 0.0)
            p = start.copy()
            if d_up > 0:
                T = _ramp_time(vp - vc[i], lim)
                phases.append(Phase(t, T, p.copy(), vc[i] * u[i], vp * u[i], yaws[i], yaws[i], i,
                                    "ramp"))
                t += T
                p = p + u[i] * d_up
            if d_cr > 1e-9 and vp > 0:
                T = d_cr / vp
                phases.append(Phase(t, T, p.copy(), vp * u[i], vp * u[i], yaws[i], yaws[i], i,
                                    "cruise"))
                t += T
                p = p + u[i] * d_cr
            if d_dn > 0:
                T = _ramp_time(vp - vc[i + 1], lim)
                phases.append(Phase(t, T, p.copy(), vp * u[i], vc[i + 1] * u[i], yaws[i], yaws[i],
                                    i, "ramp"))
                t += T
        if vc[n] == 0:
            leg_end_t[n - 1] = t
            hold = dwell_s.get(n, 0.0)
            if hold > 0:
                phases.append(Phase(t, hold, pts[n].copy(), np.zeros(3), np.zeros(3), yaws[-1],
                                    yaws[-1], n - 1, "hover"))
                t += hold
        return cls(phases, pts, legs, leg_end_t)

    # --- sampling -------------------------------------------------------------------------------
    def _phase_index(self, t: float) -> int:
        return max(0, bisect.bisect_right(self._t0, t) - 1)

    def sample(self, t: float) -> Reference:
        """Reference at time t (held at rest at the ends outside [start, end])."""
        if not self.phases:
            return Reference(t=t)
        ph = self.phases[self._phase_index(t)]
        tau = min(max((t - ph.t0) / ph.T, 0.0), 1.0) if ph.T > 0 else 1.0
        dv = ph.vb - ph.va
        pos = ph.p0 + ph.va * ph.T * tau + dv * ph.T * (tau ** 3 - tau ** 4 / 2)
        s = 3 * tau * tau - 2 * tau ** 3
        moving = 0.0 <= (t - ph.t0) <= ph.T
        vel = ph.va + dv * s
        acc = dv * 6 * tau * (1 - tau) / ph.T if (moving and ph.T > 0) else np.zeros(3)
        yaw = ph.yaw0 + (ph.yaw1 - ph.yaw0) * s
        yaw_rate = (ph.yaw1 - ph.yaw0) * 6 * tau * (1 - tau) / ph.T if (moving and ph.T > 0) else 0.0
        return Reference(t=t, pos=pos, vel=vel, acc=acc, yaw=wrap_pi(yaw), yaw_rate=yaw_rate)

    def leg_at(self, t: float) -> int:
        """Index of the leg being flown at t (a corner blend's second half is the next leg's)."""
        if not self.phases:
            return 0
        if t >= self.duration:
            return len(self.legs) - 1
        ph = self.phases[self._phase_index(t)]
        if ph.kind == "blend" and t >= ph.t0 + ph.T / 2:
            return min(ph.leg + 1, len(self.legs) - 1)
        return ph.leg

    def sample_many(self, ts) -> dict[str, np.ndarray]:
        """Vectorised: {'t', 'pos' (N,3), 'vel', 'acc', 'yaw', 'leg'} at times ts."""
        ts = np.asarray(ts, float)
        idx = np.clip(np.searchsorted(np.asarray(self._t0), ts, side="right") - 1, 0,
                      len(self.phases) - 1)
        t0 = np.array([p.t0 for p in self.phases])[idx]
        T = np.array([p.T for p in self.phases])[idx]
        p0 = np.array([p.p0 for p in self.phases])[idx]
        va = np.array([p.va for p in self.phases])[idx]
        vb = np.array([p.vb for p in self.phases])[idx]
        y0 = np.array([p.yaw0 for p in self.phases])[idx]
        y1 = np.array([p.yaw1 for p in self.phases])[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.clip(np.where(T > 0, (ts - t0) / T, 1.0), 0.0, 1.0)
        moving = ((ts - t0) >= 0) & ((ts - t0) <= T) & (T > 0)
        dv = vb - va
        tt = tau[:, None]
        pos = p0 + va * T[:, None] * tt + dv * T[:, None] * (tt ** 3 - tt ** 4 / 2)
        s = 3 * tt ** 2 - 2 * tt ** 3
        vel = va + dv * s
        with np.errstate(divide="ignore", invalid="ignore"):
            acc = np.where(moving[:, None], dv * 6 * tt * (1 - tt) / T[:, None], 0.0)
        yaw = y0 + (y1 - y0) * s[:, 0]
        legs = np.array([self.leg_at(float(t)) for t in ts]) if len(ts) < 5000 else None
        return {"t": ts, "pos": pos, "vel": vel, "acc": acc, "yaw": yaw, "leg": legs}

    def times(self, dt: float) -> np.ndarray:
        t_start = self.phases[0].t0 if self.phases else 0.0
        return np.arange(t_start, self.duration + 1e-9, dt)

    @property
    def t_start(self) -> float:
        return self.phases[0].t0 if self.phases else 0.0

    def path_length(self, t_from: float | None = None, t_to: float | None = None,
                    dt: float = 0.1) -> float:
        a = self.t_start if t_from is None else t_from
        b = self.duration if t_to is None else t_to
        if b <= a:
            return 0.0
        s = self.sample_many(np.linspace(a, b, max(2, int((b - a) / dt) + 1)))
        return float(np.sum(np.linalg.norm(np.diff(s["pos"], axis=0), axis=1)))

    def leg_kind_times(self) -> dict[str, tuple[float, float]]:
        """First start and last end time of each leg kind."""
        out: dict[str, list[float]] = {}
        start = self.t_start
        for i, leg in enumerate(self.legs):
            a = self.leg_end_t[i - 1] if i > 0 else start
            b = self.leg_end_t[i]
            if leg.kind in out:
                out[leg.kind][1] = b
            else:
                out[leg.kind] = [a, b]
        return {k: (v[0], v[1]) for k, v in out.items()}


def _leg_speed(u: np.ndarray, leg: Leg) -> float:
    h = math.hypot(u[0], u[1])
    v = abs(u[2])
    cap = math.inf
    if h > 1e-9:
        cap = min(cap, leg.speed_mps / h)
    if v > 1e-9:
        cap = min(cap, leg.vspeed_mps / v)
    return cap


def _blend_dist(vc: float, theta: float, lim: TrajectoryLimits) -> float:
    if vc <= 0:
        return 0.0
    dv = 2 * vc * math.sin(theta / 2)
    return vc * _ramp_time(dv, lim) / 2


def _corner_ok(v, theta, vmax, half_len, lim) -> bool:
    d = _blend_dist(v, theta, lim)
    return v <= vmax and d <= half_len and 0.375 * d * math.sin(theta / 2) <= lim.max_corner_cut_m


def _corner_speed(theta, vmax, half_len, lim) -> float:
    if theta < 1e-6:
        # Straight through: only the leg lengths' own ramps limit it.
        return vmax
    if _corner_ok(vmax, theta, vmax, half_len, lim):
        return vmax
    lo, hi = 0.0, vmax
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _corner_ok(mid, theta, vmax, half_len, lim) else (lo, mid)
    return lo


def _ramp_dist(v1: float, v2: float, lim: TrajectoryLimits) -> float:
    return (v1 + v2) / 2 * _ramp_time(v2 - v1, lim)


def _peak_speed(v1, v2, vmax, length, lim) -> float:
    lo = max(v1, v2)
    if _ramp_dist(v1, vmax, lim) + _ramp_dist(vmax, v2, lim) <= length:
        return vmax
    hi = vmax
    for _ in range(40):
        mid = (lo + hi) / 2
        if _ramp_dist(v1, mid, lim) + _ramp_dist(mid, v2, lim) <= length:
            lo = mid
        else:
            hi = mid
    return lo


def _fit_corner(vc, theta, L, j, lim) -> float:
    """Highest speed at corner j (<= its current value) that lets both adjacent legs fit."""
    def fits(v):
        for i in (j - 1, j):
            if i < 0 or i >= len(L):
                continue
            va = v if i == j else vc[i]
            vb = v if i + 1 == j else vc[i + 1]
            ta = theta[i]
            tb = theta[i + 1]
            ls = L[i] - _blend_dist(va, ta, lim) - _blend_dist(vb, tb, lim)
            if _ramp_dist(va, vb, lim) > ls + 1e-9:
                return False
        return True
    if fits(vc[j]):
        return vc[j]
    lo, hi = 0.0, vc[j]
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


# --- attitude of a multirotor flying the reference (differential flatness) -------------------
def attitude_from_reference(acc, yaw: float) -> np.ndarray:
    """Body->world quaternion of a multirotor producing acceleration `acc` (ENU) at `yaw`: the
    thrust axis (body z) along acc + g z, the heading as close to yaw as that allows."""
    f = np.asarray(acc, float) + np.array([0.0, 0.0, GRAVITY])
    zb = f / np.linalg.norm(f)
    xc = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    yb = np.cross(zb, xc)
    yb /= np.linalg.norm(yb)
    xb = np.cross(yb, zb)
    return rotmat_to_quat(np.column_stack([xb, yb, zb]))


def attitudes_from_samples(acc: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    return np.array([attitude_from_reference(a, y) for a, y in zip(acc, yaw)])


__all__ = ["Leg", "Phase", "Trajectory", "attitude_from_reference", "attitudes_from_samples",
           "euler_to_quat", "quat_multiply"]
