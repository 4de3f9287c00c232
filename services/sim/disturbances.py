"""Seeded disturbances: steady wind, Dryden turbulence, discrete gusts, model uncertainty and
rotor-imbalance vibration. Everything random comes from numpy Generators spawned from one
seed (one independent stream per source), so a run is reproducible from its seed, and two
control laws flown with the same seed meet the same wind.

Wind acts on the vehicle only through drag on the air-relative velocity (dynamics.py).

Dryden turbulence, MIL-F-8785C low altitude (h < 1000 ft, h in ft, W20 = wind at 20 ft):
    L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2
    sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
Spectra (V = mean relative airspeed, Taylor's frozen field):
    Phi_u(w) = sigma_u^2 (2 L_u / pi V) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / pi V) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2  (w alike)
u is realised as an exact discrete Ornstein-Uhlenbeck process; v and w as the exact
discretisation of the second-order shaping filter written in variance-normalised states, so the
stationary standard deviation equals sigma for any time step (and stays consistent when V or h
change). u is along the steady wind (horizontal), v horizontal across it, w vertical.

Discrete gusts: "1 - cosine" pulses v = A/2 (1 - cos(2 pi (t - t0) / d)), Poisson arrivals,
amplitude, duration and direction (about the steady wind's) drawn per gust.
"""
from __future__ import annotations

import math

import numpy as np

from services.sim._jit import njit
from services.sim.config import DisturbanceProfile

FT = 0.3048


def dryden_scales(h_m: float, w20_m_s: float) -> tuple[float, float, float, float, float, float]:
    """MIL-F-8785C low-altitude scale lengths [m] and intensities [m/s]:
    (L_u, L_v, L_w, sigma_u, sigma_v, sigma_w). h is clamped to [10, 1000] ft."""
    h_ft = min(max(h_m / FT, 10.0), 1000.0)
    k = 0.177 + 0.000823 * h_ft
    l_w = h_ft * FT
    l_u = h_ft / k ** 1.2 * FT
    s_w = 0.1 * w20_m_s
    s_u = s_w / k ** 0.4
    return l_u, l_u, l_w, s_u, s_u, s_w


@njit
def _second_order(z, i, s, n1, n2):
    """Advance the variance-normalised 2nd-order Dryden state z[i], z[i+1] by s = dt V / L
    (exact discretisation of 1/(1 + T s)^2 written in unit-variance states:
    Phi = e^-s [[1 + s, s], [-s, 1 - s]], Q = I - Phi Phi^T); returns the unit-variance output
    0.5 z1 + (sqrt 3 / 2) z2 of the shaping filter (1 + sqrt3 T s) / (1 + T s)^2."""
    e = math.exp(-s)
    z1, z2 = z[i], z[i + 1]
    a1 = e * ((1.0 + s) * z1 + s * z2)
    a2 = e * (-s * z1 + (1.0 - s) * z2)
    e2 = e * e
    q11 = -math.expm1(-2.0 * s) - e2 * (2.0 * s + 2.0 * s * s)
    q12 = 2.0 * s * s * e2
    q22 = -math.expm1(-2.0 * s) - e2 * (2.0 * s * s - 2.0 * s)
    l11 = math.sqrt(max(q11, 0.0))
    l21 = q12 / l11 if l11 > 0.0 else 0.0
    l22 = math.sqrt(max(q22 - l21 * l21, 0.0))
    z[i] = a1 + l11 * n1
    z[i + 1] = a2 + l21 * n1 + l22 * n2
    return 0.5 * z[i] + 0.8660254037844386 * z[i + 1]


@njit
def _dryden_advance(z, n, dt, v, h_m, w20, out):
    h_ft = min(max(h_m / FT, 10.0), 1000.0)
    k = 0.177 + 0.000823 * h_ft
    l_w = h_ft * FT
    l_u = h_ft / k ** 1.2 * FT
    s_w = 0.1 * w20
    s_u = s_w / k ** 0.4
    a = math.exp(-dt * v / l_u)
    z[0] = a * z[0] + math.sqrt(max(1.0 - a * a, 0.0)) * n[0]
    yv = _second_order(z, 1, dt * v / l_u, n[1], n[2])
    yw = _second_order(z, 3, dt * v / l_w, n[3], n[4])
    out[0] = s_u * z[0]
    out[1] = s_u * yv
    out[2] = s_w * yw


class DrydenTurbulence:
    """Dryden gust velocities (u, v, w) [m/s] in the steady-wind frame."""

    def __init__(self, rng: np.random.Generator):
        from services.sim.sensors import NoiseBank
        self._bank = NoiseBank(rng, block=1 << 14)
        # unit-variance states: u (1st order), v and w (2 states each), started stationary
        self._z = rng.standard_normal(5)
        self._out = np.zeros(3)

    @property
    def last(self) -> tuple[float, float, float]:
        return float(self._out[0]), float(self._out[1]), float(self._out[2])

    def step(self, dt: float, airspeed_m_s: float, h_m: float, w20_m_s: float
             ) -> tuple[float, float, float]:
        v = max(airspeed_m_s, 1.0)  # hover: the steady wind still carries the field past
        _dryden_advance(self._z, self._bank.take3(2).ravel(), dt, v, h_m, w20_m_s, self._out)
        return self.last


class GustTrain:
    """Poisson-arriving 1-cosine gusts, drawn lazily as time advances."""

    def __init__(self, cfg, rng: np.random.Generator, base_dir_rad: float):
        self._cfg = cfg
        self._rng = rng
        self._base = base_dir_rad
        self._gusts: list[tuple[float, float, float, float, float]] = []  # t0, d, A, cos, sin
        self._next_t = self._draw_gap(0.0) if cfg.rate_per_min > 0 else math.inf

    def _draw_gap(self, t: float) -> float:
        return t + self._rng.exponential(60.0 / self._cfg.rate_per_min)

    def at(self, t: float) -> tuple[float, float]:
        c = self._cfg
        while t >= self._next_t:
            d = self._rng.uniform(c.duration_min_s, max(c.duration_max_s, c.duration_min_s))
            amp = self._rng.uniform(c.amplitude_min_m_s, max(c.amplitude_max_m_s, c.amplitude_min_m_s))
            ang = self._base + math.radians(self._rng.uniform(-c.direction_spread_deg,
                                                              c.direction_spread_deg))
            self._gusts.append((self._next_t, d, amp, math.cos(ang), math.sin(ang)))
            self._next_t = self._draw_gap(self._next_t)
        gx = gy = 0.0
        keep = []
        for g in self._gusts:
            t0, d, amp, ca, sa = g
            if t > t0 + d:
                continue
            keep.append(g)
            if t >= t0:
                v = 0.5 * amp * (1.0 - math.cos(2.0 * math.pi * (t - t0) / d))
                gx += v * ca
                gy += v * sa
        self._gusts = keep
        return gx, gy

    @property
    def pending(self) -> list[tuple[float, float, float]]:
        """(t0, duration, amplitude) of the gusts drawn and not yet over."""
        return [(g[0], g[1], g[2]) for g in self._gusts]


class Disturbances:
    """All seeded disturbances of one run, from a profile and a seed."""

    def __init__(self, profile: DisturbanceProfile, seed: int):
        if not isinstance(profile, DisturbanceProfile):
            raise ValueError(f"profile must be a DisturbanceProfile, got {type(profile).__name__}")
        self.profile = profile
        ss = np.random.SeedSequence([int(seed), 0x5A12])
        wind_ss, turb_ss, gust_ss, vib_ss, sens_ss = ss.spawn(5)
        self.sensor_seed = sens_ss
        w = profile.wind
        rng = np.random.default_rng(wind_ss)
        self.wind_speed = float(rng.uniform(w.speed_min_m_s, w.speed_max_m_s)) \
            if w.speed_max_m_s > w.speed_min_m_s else float(w.speed_min_m_s)
        self.wind_dir = math.radians(w.direction_deg) if w.direction_deg is not None \
            else float(rng.uniform(-math.pi, math.pi))
        self.mean_wind = np.array([self.wind_speed * math.cos(self.wind_dir),
                                   self.wind_speed * math.sin(self.wind_dir), 0.0])
        self.turbulence = DrydenTurbulence(np.random.default_rng(turb_ss)) if w.dryden else None
        self.gusts = GustTrain(profile.gusts, np.random.default_rng(gust_ss), self.wind_dir)
        self.rotor_phases = np.random.default_rng(vib_ss).uniform(0.0, 2.0 * math.pi, 4)
        self.has_wind = bool(self.wind_speed > 0 or w.dryden or profile.gusts.rate_per_min > 0)
        self.wind = np.zeros(3) if not self.has_wind else self.mean_wind.copy()

    def update_wind(self, t: float, dt: float, pos_z: float, vel) -> np.ndarray:
        """The wind (ENU, m/s) at the vehicle for the next dt seconds."""
        if not self.has_wind:
            return self.wind
        wx, wy = float(self.mean_wind[0]), float(self.mean_wind[1])
        wz = 0.0
        if self.turbulence is not None:
            rel = math.hypot(vel[0] - wx, vel[1] - wy)
            w20 = self.wind_speed * self.profile.wind.turbulence_scale
            tu, tv, tw = self.turbulence.step(dt, rel, pos_z, w20)
            c, s = math.cos(self.wind_dir), math.sin(self.wind_dir)
            wx += tu * c - tv * s
            wy += tu * s + tv * c
            wz += tw
        gx, gy = self.gusts.at(t)
        w = self.wind
        w[0] = wx + gx
        w[1] = wy + gy
        w[2] = wz
        return w
