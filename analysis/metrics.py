"""Run metrics, one definition for the experiment runner, the live run and `lab report`.

Crosstrack is the box centre's signed distance from the path (negative: right of the path, as
in thesis Fig. 4.3). Settling means entering the band |e| <= band_m and staying in it to the
end of the run: a run that only touches the band and leaves again has not settled. Pure numpy;
no I/O, no plotting.
"""

from __future__ import annotations

import math

import numpy as np

SETTLE_BAND_M = 0.3  # thesis §4.1: "settled at the desired path", on the order of the UWB error


def _as_1d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    return a


def rms(x) -> float:
    """Root mean square of the finite values of ``x``; NaN when there are none."""
    a = np.asarray(x, dtype=float).ravel()
    a = a[np.isfinite(a)]
    return float(math.sqrt(np.mean(a * a))) if a.size else float("nan")


def settle_time(t, crosstrack_m, band_m: float = SETTLE_BAND_M) -> float | None:
    """Time (same units and origin as ``t``) of the first sample from which |crosstrack| stays
    within ``band_m`` to the end; None when the run never settles (or ends outside the band)."""
    t, e = _as_1d(t, "t"), _as_1d(crosstrack_m, "crosstrack_m")
    if t.shape != e.shape:
        raise ValueError(f"t and crosstrack_m differ in length: {t.size} vs {e.size}")
    if e.size == 0:
        return None
    outside = ~(np.abs(e) <= band_m)  # NaN counts as outside
    if outside[-1]:
        return None
    last_out = np.flatnonzero(outside)
    first_in = 0 if last_out.size == 0 else last_out[-1] + 1
    return float(t[first_in])


def run_metrics(
    t,
    crosstrack_true_m,
    crosstrack_measured_m=None,
    force_desired_n=None,
    force_measured_n=None,
    band_m: float = SETTLE_BAND_M,
) -> dict:
    """The figures every run reports. ``t`` in seconds from the start of the run; force arrays
    are N×2 ([robot1, robot2]) on the same time base. Missing inputs give None entries."""
    t = _as_1d(t, "t")
    e = _as_1d(crosstrack_true_m, "crosstrack_true_m")
    settle = settle_time(t, e, band_m)
    settled = e[t >= settle] if settle is not None else np.array([])
    out = {
        "settle_time_s": None if settle is None else round(settle, 3),
        "rms_crosstrack_m": _round(rms(e)),
        "rms_crosstrack_settled_m": _round(rms(settled)) if settled.size else None,
        "rms_crosstrack_measured_m": None,
        "max_force_n": None,
        "force_tracking_rms_n": None,
    }
    if crosstrack_measured_m is not None:
        out["rms_crosstrack_measured_m"] = _round(rms(_as_1d(crosstrack_measured_m, "crosstrack_measured_m")))
    if force_measured_n is not None:
        fm = np.asarray(force_measured_n, dtype=float)
        finite = fm[np.isfinite(fm)]
        out["max_force_n"] = _round(float(finite.max())) if finite.size else None
        if force_desired_n is not None:
            fd = np.asarray(force_desired_n, dtype=float)
            if fd.shape != fm.shape:
                raise ValueError(f"force_desired_n {fd.shape} and force_measured_n {fm.shape} differ")
            out["force_tracking_rms_n"] = _round(rms(fd - fm))
    return out


def _round(x: float, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)
