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
        om, tr, tc = self.rate_rad_s, self.ramp_s, self.cruise_s
        tl = min(max(tl, 0.0), self.duration)
        if tl < tr:
            u = tl / tr
            return om * tr * (u**3 - u**4 / 2), om * (3 * u**2 - 2 * u**3), om / tr * (6 * u - 6 * u**2)
        if tl < tr + tc:
            return om * tr / 2 + om * (tl - tr), om, 0.0
        td = tl - tr - tc
        u = td / tr
        th = om * tr / 2 + om * tc + om * td - om * tr * (u**3 - u**4 / 2)
        return th, om * (1 - (3 * u**2 - 2 * u**3)), -om / tr * (6 * u - 6 * u**2)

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
