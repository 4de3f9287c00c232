"""The tracking bench's reference trajectory: analytic position, velocity and acceleration,
continuous acceleration everywhere (each segment starts and ends at rest with zero acceleration,
or joins with matching derivatives).

The default shape (`bench_trajectory()`; ENU metres, origin at the take-off point, yaw 0 = east):

1. climb:    (0, 0, 0) -> (0, 0, 15) in 10 s, quintic rest-to-rest (peak 2.8 m/s);
2. hover:    2 s at (0, 0, 15);
3. figure-8: one lap of a lemniscate of Gerono around (0, 0, 15):
                 x = 20 sin(th),  y = 10 sin(2 th),  z = 15 + 3 sin(th)
             with th_dot ramped 0 -> 0.18 rad/s over 5 s (C1 smoothstep, so the acceleration is
             continuous), held, and ramped back to 0 so th ends at exactly 2 pi (back at the
             centre, at rest). Cruise speed 2.4-5.1 m/s (mean 3.3; a Gerono lemniscate at constant
             th_dot cannot hold one speed), z varying +-3 m; 39.9 s;
4. lawnmower at 15 m: legs along x of 30 m, 8 m apart: (0,0) -> (30,0) -> (30,8) -> (0,8)
             -> (0,16) -> (30,16), each leg a quintic rest-to-rest with 4 m/s peak speed, each
             8 m side-step one with 2 m/s (stop-and-turn at the corners, as a waypoint survey flies);
5. hover:    5 s at the end.
Total about 115 s. Yaw held at 0 (a down-looking SAR camera does not need a heading).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.flight import Reference

_QUINTIC_PEAK = 1.875  # peak speed of the rest-to-rest quintic = 1.875 * distance / duration


def _quintic(p0: np.ndarray, p1: np.ndarray, duration: float):
    d = p1 - p0

    def f(tl: float):
        tau = min(max(tl / duration, 0.0), 1.0)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
        dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
        return p0 + d * s, d * ds, d * dds
    return f


def _hold(p: np.ndarray):
    z = np.zeros(3)
    return lambda tl: (p.copy(), z.copy(), z.copy())


def ramped_phase(tl: float, rate: float, ramp_s: float, cruise_s: float):
    """Phase s, s_dot, s_ddot of a motion whose rate ramps 0 -> rate over ramp_s (C1 smoothstep),
    holds for cruise_s and ramps back to 0: s ends at rate * (ramp_s + cruise_s)."""
    om, tr, tc = rate, ramp_s, cruise_s
    tl = min(max(tl, 0.0), tc + 2 * tr)
    if tl < tr:
        u = tl / tr
        return om * tr * (u**3 - u**4 / 2), om * (3 * u**2 - 2 * u**3), om / tr * (6 * u - 6 * u**2)
    if tl < tr + tc:
        return om * tr / 2 + om * (tl - tr), om, 0.0
    td = tl - tr - tc
    u = td / tr
    th = om * tr / 2 + om * tc + om * td - om * tr * (u**3 - u**4 / 2)
    return th, om * (1 - (3 * u**2 - 2 * u**3)), -om / tr * (6 * u - 6 * u**2)


@dataclass(frozen=True)
class FigureEight:
    center: tuple[float, float, float] = (0.0, 0.0, 15.0)
    half_length_m: float = 20.0   # x amplitude A
    half_width_m: float = 10.0    # y amplitude B (y = B sin 2 th)
    z_amplitude_m: float = 3.0    # H (z = z_c + H sin th)
    rate_rad_s: float = 0.18      # cruise th_dot
    ramp_s: float = 5.0

    @property
    def cruise_s(self) -> float:
        return 2 * math.pi / self.rate_rad_s - self.ramp_s

    @property
    def duration(self) -> float:
        return self.cruise_s + 2 * self.ramp_s

    def phase(self, tl: float) -> tuple[float, float, float]:
        """th, th_dot, th_ddot with th_dot a C1 ramp (smoothstep 3 tau^2 - 2 tau^3)."""
        return ramped_phase(tl, self.rate_rad_s, self.ramp_s, self.cruise_s)

    def __call__(self, tl: float):
        th, thd, thdd = self.phase(tl)
        a, b, h = self.half_length_m, self.half_width_m, self.z_amplitude_m
        c = np.array(self.center)
        p = c + np.array([a * math.sin(th), b * math.sin(2 * th), h * math.sin(th)])
        dp = np.array([a * math.cos(th), 2 * b * math.cos(2 * th), h * math.cos(th)])
        ddp = np.array([-a * math.sin(th), -4 * b * math.sin(2 * th), -h * math.sin(th)])
        return p, dp * thd, ddp * thd**2 + dp * thdd


class PiecewiseTrajectory:
    """A chain of segments (duration, f(local_t) -> (pos, vel, acc)); callable t -> Reference.
    Before 0 it holds the start, after the end it holds the last point."""

    def __init__(self, segments: list[tuple[str, float, object]], yaw: float = 0.0):
        if not segments:
            raise ValueError("a trajectory needs at least one segment")
        self.segments = segments
        self.starts = np.cumsum([0.0] + [d for _, d, _ in segments[:-1]])
        self.duration = float(sum(d for _, d, _ in segments))
        self.yaw = float(yaw)

    def segment_at(self, t: float) -> str:
        i = max(int(np.searchsorted(self.starts, t, side="right")) - 1, 0)
        return self.segments[i][0]

    def __call__(self, t: float) -> Reference:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"trajectory time must be finite, got {t!r}")
        i = max(int(np.searchsorted(self.starts, t, side="right")) - 1, 0)
        name, dur, f = self.segments[i]
        p, v, a = f(min(max(t - self.starts[i], 0.0), dur))
        return Reference(t=t, pos=np.asarray(p, float), vel=np.asarray(v, float),
                         acc=np.asarray(a, float), yaw=self.yaw, yaw_rate=0.0)

    def sample(self, dt: float = 0.01) -> dict[str, np.ndarray]:
        ts = np.arange(0.0, self.duration + dt / 2, dt)
        refs = [self(t) for t in ts]
        return {"t": ts, "pos": np.array([r.pos for r in refs]), "vel": np.array([r.vel for r in refs]),
                "acc": np.array([r.acc for r in refs])}

    def acc_max(self, dt: float = 0.01) -> np.ndarray:
        """sup |xi_d_ddot| per axis (for eq. 17), by dense sampling."""
        return np.abs(self.sample(dt)["acc"]).max(axis=0)


def bench_trajectory(altitude_m: float = 15.0, climb_s: float = 10.0, leg_m: float = 30.0,
                     spacing_m: float = 8.0, legs: int = 3, survey_speed: float = 4.0,
                     figure8: FigureEight | None = None) -> PiecewiseTrajectory:
    """The default bench reference (shape in the module docstring)."""
    if altitude_m <= 0 or climb_s <= 0 or leg_m <= 0 or spacing_m <= 0 or legs < 1 or survey_speed <= 0:
        raise ValueError("trajectory sizes, durations, legs and speed must be positive")
    fig = figure8 or FigureEight(center=(0.0, 0.0, altitude_m))
    top = np.array([0.0, 0.0, altitude_m])
    segs: list[tuple[str, float, object]] = [
        ("climb", climb_s, _quintic(np.zeros(3), top, climb_s)),
        ("hover", 2.0, _hold(top)),
        ("figure8", fig.duration, fig),
    ]
    start = np.array(fig.center)
    p = start.copy()
    for k in range(legs):
        x_end = leg_m if k % 2 == 0 else 0.0
        q = np.array([start[0] + x_end, p[1], start[2]])
        segs.append(("lawnmower", _QUINTIC_PEAK * leg_m / survey_speed, _quintic(p, q, _QUINTIC_PEAK * leg_m / survey_speed)))
        p = q
        if k < legs - 1:
            q = p + np.array([0.0, spacing_m, 0.0])
            dur = _QUINTIC_PEAK * spacing_m / (survey_speed / 2)
            segs.append(("lawnmower", dur, _quintic(p, q, dur)))
            p = q
    segs.append(("hover", 5.0, _hold(p)))
    return PiecewiseTrajectory(segs)


# ------------------------------------------------------------- trajectories flown through PX4
def _ramped_segments(name: str, motion, rate: float, ramp_s: float, cruise_s: float):
    """One ramped motion as three segments (ramp, `name`, ramp): the constant-rate part is the
    one named `name`, so a bench can score it alone (segment_at)."""
    def part(t0: float):
        return lambda tl: motion(*ramped_phase(t0 + tl, rate, ramp_s, cruise_s))
    return [("ramp", ramp_s, part(0.0)), (name, cruise_s, part(ramp_s)),
            ("ramp", ramp_s, part(ramp_s + cruise_s))]


def circle(center=(0.0, 0.0, 15.0), radius_m: float = 10.0, speed_mps: float = 3.0,
           laps: float = 1.0, ramp_s: float = 4.0) -> PiecewiseTrajectory:
    """Counter-clockwise from (cx + r, cy): speed_mps along the circle between the ramps."""
    c, om = np.array(center, float), speed_mps / radius_m
    cruise = 2 * math.pi * laps / om - ramp_s

    def motion(th, thd, thdd):
        e, t_ = np.array([math.cos(th), math.sin(th), 0.0]), np.array([-math.sin(th), math.cos(th), 0.0])
        return c + radius_m * e, radius_m * thd * t_, radius_m * (thdd * t_ - thd**2 * e)
    return PiecewiseTrajectory(_ramped_segments("circle", motion, om, ramp_s, cruise))


def figure_eight(center=(0.0, 0.0, 15.0), half_length_m: float = 20.0, half_width_m: float = 10.0,
                 rate_rad_s: float = 0.22, ramp_s: float = 4.0) -> PiecewiseTrajectory:
    """One lap of the lemniscate of Gerono at constant height (x = A sin th, y = B sin 2 th);
    0.22 rad/s: 2.9-6.2 m/s, about 4 m/s on average between the ramps."""
    fig = FigureEight(center=tuple(center), half_length_m=half_length_m,
                      half_width_m=half_width_m, z_amplitude_m=0.0, rate_rad_s=rate_rad_s,
                      ramp_s=ramp_s)

    def motion(th, thd, thdd):
        a, b = half_length_m, half_width_m
        p = np.array(center, float) + np.array([a * math.sin(th), b * math.sin(2 * th), 0.0])
        dp = np.array([a * math.cos(th), 2 * b * math.cos(2 * th), 0.0])
        ddp = np.array([-a * math.sin(th), -4 * b * math.sin(2 * th), 0.0])
        return p, dp * thd, ddp * thd**2 + dp * thdd
    return PiecewiseTrajectory(_ramped_segments("figure8", motion, rate_rad_s, ramp_s,
                                                fig.cruise_s))


def lawnmower(start=(0.0, 0.0, 15.0), leg_m: float = 40.0, legs: int = 3, spacing_m: float = 8.0,
              speed_mps: float = 5.0, ramp_s: float = 2.0) -> PiecewiseTrajectory:
    """Legs along x at speed_mps between ramps (the scored part), joined by side-steps along y
    at half the speed."""
    segs: list = []
    p = np.array(start, float)

    def leg(p0: np.ndarray, direction: np.ndarray, length: float, v: float, name: str):
        cruise = length / v - ramp_s
        if cruise <= 0:
            raise ValueError(f"a {length:g} m leg is too short for {v:g} m/s with {ramp_s:g} s ramps")

        def motion(s, sd, sdd):
            return p0 + s * direction, sd * direction, sdd * direction
        return _ramped_segments(name, motion, v, ramp_s, cruise), p0 + length * direction
    for k in range(legs):
        d = np.array([1.0 if k % 2 == 0 else -1.0, 0.0, 0.0])
        s_, p = leg(p, d, leg_m, speed_mps, "leg")
        segs += s_
        if k < legs - 1:
            s_, p = leg(p, np.array([0.0, 1.0, 0.0]), spacing_m, speed_mps / 2, "side-step")
            segs += s_
    return PiecewiseTrajectory(segs)


# How both tracking benches fly them (through PX4 and on the sim): hover this long at the first
# point, then send setpoints at this rate.
SORTIE_SETTLE_S = 4.0
SORTIE_CONTROL_HZ = 50.0


def autopilot_trajectories(altitude_m: float = 15.0) -> dict[str, tuple[PiecewiseTrajectory,
                                                                      tuple[str, ...]]]:
    """The trajectories `sar bench tracking --autopilot` flies (each from its first point, in
    the frame of the hover it starts from) with the segment names it scores: the paper's bench
    reference after its climb (figure-8 and lawnmower), and three constant-speed ones."""
    top = (0.0, 0.0, altitude_m)
    paper = bench_trajectory(altitude_m)
    tail = PiecewiseTrajectory(paper.segments[1:])   # from the hover at the top of its climb
    return {"paper": (tail, ("figure8", "lawnmower")),
            "circle": (circle(top), ("circle",)),
            "figure8": (figure_eight(top), ("figure8",)),
            "lawnmower": (lawnmower(top), ("leg",))}
