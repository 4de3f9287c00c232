"""Tracking metrics of the bench, per axis [x, y, z], on TRUE position against the reference:

- RMSE  = sqrt(mean(e^2))                 [m]
- ISE   = integral(e^2 dt)                 [m^2 s]   (Table 1's ISE index)
- max_err = max |e|                        [m]
- IADU  = integral |du/dt| dt = sum |u_k - u_(k-1)|  [m/s^2], the total variation of the law's
          acceleration command u (F_d, before physical limits): the chattering measure
- sat_frac = fraction of control steps where a physical limit (thrust, tilt) cut the command
- u_max = max_t ||u||_inf                  [m/s^2], held against the eq. 17 bound
- RDP   = (J_pid - J_law) / J_pid * 100    [%] (Table 1)
"""
from __future__ import annotations

import math

import numpy as np


def _arr(log, *names):
    """Read one array from a log given as dict or object (FlightLog), by the first name present."""
    for n in names:
        if isinstance(log, dict) and n in log:
            return np.asarray(log[n])
        if not isinstance(log, dict) and hasattr(log, n):
            return np.asarray(getattr(log, n))
    raise ValueError(f"flight log has none of the fields {names}")


def tracking_metrics(t, pos, ref_pos, acc_cmd, saturated, *, settle_s: float = 0.0) -> dict:
    """Metrics over samples with t >= settle_s (0: the whole flight)."""
    t = np.asarray(t, float)
    pos, ref_pos, acc_cmd = (np.asarray(a, float) for a in (pos, ref_pos, acc_cmd))
    saturated = np.asarray(saturated, bool)
    n = len(t)
    if n < 2 or pos.shape != (n, 3) or ref_pos.shape != (n, 3) or acc_cmd.shape != (n, 3) or saturated.shape != (n,):
        raise ValueError(f"metrics need >= 2 samples of matching shapes, got t{t.shape} pos{pos.shape} "
                         f"ref{ref_pos.shape} acc{acc_cmd.shape} sat{saturated.shape}")
    keep = t >= settle_s
    t, pos, ref_pos, acc_cmd, saturated = t[keep], pos[keep], ref_pos[keep], acc_cmd[keep], saturated[keep]
    e = pos - ref_pos
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    return {
        "rmse": np.sqrt(np.mean(e * e, axis=0)).tolist(),
        "ise": np.sum(e * e * dt[:, None], axis=0).tolist(),
        "max_err": np.max(np.abs(e), axis=0).tolist(),
        "iadu": np.sum(np.abs(np.diff(acc_cmd, axis=0)), axis=0).tolist(),
        "sat_frac": float(np.mean(saturated)),
        "u_max": float(np.max(np.abs(acc_cmd))),
        "u_max_axis": np.max(np.abs(acc_cmd), axis=0).tolist(),
    }


def segment_rmse(t, ref_pos, pos, traj, names) -> dict:
    """RMSE per axis and 3D of pos against ref_pos over the samples whose trajectory segment
    (`traj.segment_at(t)`, t on the trajectory's own clock) is one of `names`: the
    constant-speed part both tracking benches score, through PX4 and on the sim."""
    t = np.asarray(t, float)
    pos, ref_pos = np.asarray(pos, float), np.asarray(ref_pos, float)
    keep = np.array([traj.segment_at(x) in names for x in t], dtype=bool)
    if not keep.any():
        raise ValueError(f"no samples in the segments {tuple(names)}")
    e = pos[keep] - ref_pos[keep]
    return {"rmse_xyz": [round(float(v), 3) for v in np.sqrt((e ** 2).mean(axis=0))],
            "rmse_3d": round(float(np.sqrt((e ** 2).sum(axis=1).mean())), 3),
            "max_err_m": round(float(np.linalg.norm(e, axis=1).max()), 3),
            "samples": int(keep.sum()),
            "rate_hz": round(float(len(t) / max(t[-1] - t[0], 1e-9)), 1)}


def log_metrics(log, **kw) -> dict:
    """tracking_metrics on a flight log (dict from plant.fly or the sim's FlightLog)."""
    return tracking_metrics(
        _arr(log, "t"), _arr(log, "pos", "true_pos", "pos_true"), _arr(log, "ref_pos"),
        _arr(log, "acc_cmd"), _arr(log, "saturated"), **kw)


def rdp(j_ref, j_law) -> list[float]:
    """Relative dynamic performance, Table 1: (J_ref - J_law) / J_ref * 100, per axis."""
    out = []
    for a, b in zip(j_ref, j_law):
        out.append((a - b) / a * 100.0 if a > 0 else (0.0 if b == 0 else -math.inf))
    return out


def mean_metrics(runs: list[dict]) -> dict:
    """Mean over seeds of each metric (lists element-wise; None stays None)."""
    if not runs:
        raise ValueError("no runs to average")
    out = {}
    for k, v in runs[0].items():
        if v is None:
            out[k] = None
        elif isinstance(v, list):
            out[k] = np.mean([r[k] for r in runs], axis=0).tolist()
        else:
            out[k] = float(np.mean([r[k] for r in runs]))
    return out
