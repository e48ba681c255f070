"""Lamp-drift correction: the run's lamp references interpolated in time, applied to the stored reflectance.

The run loop normalises each reading by the latest lamp reference
(``reference_every`` readings apart, :mod:`gonio.acquisition.run_loop`), so
a drifting lamp leaves a saw-tooth error in the stored reflectance.  The
references of a run are all stored (``calibrations``); :func:`correct_drift`
re-normalises every reading by the lamp signal interpolated linearly in
time between the reference before it and the one after it (readings after
the last reference keep the last one), and :func:`lamp_check` says whether
the lamp stayed in a range where that can be trusted::

    arrays = store.reading_arrays(run_id)
    calibrations = store.calibrations(run_id)
    reflectance, sigma = correct_drift(arrays, calibrations)
    problem = lamp_check(calibrations)       # None, or a dict for a run event

Time is the host clock of the readings and references (``time``, seconds).
A real rig's lamp drifts in real time, which that clock follows; the
simulator's lamp drifts on its rig clock (at ``--speed 0`` a virtual clock
advanced by each move and exposure), which is proportional to the host
clock only on average between two references -- close enough when the
references are a few hundred readings apart.

The stored reflectance is ``counts / (signal_used * scale)`` with
``signal_used`` the reference's lamp signal per unit of gain and exposure
(``(ref - dark) / (gain * exposure_ms)``), so the corrected value is the
stored one times ``signal_used / signal_interpolated``; sigma scales alike.
Nothing is changed without at least two references.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_STEP", "MAX_TOTAL", "correct_drift", "lamp_check", "lamp_signal"]

#: A lamp whose signal moves by more than this share between two consecutive references is out of range.
MAX_STEP = 0.05
#: ... or by more than this share from the run's first reference.
MAX_TOTAL = 0.5


def lamp_signal(calibrations):
    """``(times (m,), signal (m, 3))``: each reference's lamp signal per unit of gain and exposure, time order."""
    if not calibrations:
        return np.zeros(0), np.zeros((0, 3))
    times = np.array([c["time"] for c in calibrations], dtype=float)
    ref = np.array([c["ref"] for c in calibrations], dtype=float).reshape(-1, 3)
    dark = np.array([c["dark"] for c in calibrations], dtype=float)[:, None]
    scale = np.array([c["gain"] * c["exposure_ms"] for c in calibrations], dtype=float)[:, None]
    signal = (ref - dark) / scale
    order = np.argsort(times, kind="stable")
    return times[order], signal[order]


def correct_drift(arrays, calibrations):
    """``(reflectance (n, 3), sigma (n, 3) or None)`` of ``arrays`` (``store.reading_arrays``) re-normalised
    by the lamp interpolated in time between the references ``calibrations`` (``store.calibrations``).

    Returns the stored values unchanged (copies) with fewer than two usable
    references; a reference without a positive signal is ignored (the run
    loop never stores one).
    """
    reflectance = np.array(arrays["reflectance"], dtype=float).reshape(-1, 3)
    sigma = arrays.get("sigma")
    sigma = None if sigma is None else np.array(sigma, dtype=float).reshape(-1, 3)
    times, signal = lamp_signal(calibrations)
    usable = np.isfinite(times) & np.all(np.isfinite(signal) & (signal > 0), axis=1)
    times, signal = times[usable], signal[usable]
    if times.size < 2 or reflectance.shape[0] == 0:
        return reflectance, sigma
    t = np.asarray(arrays["time"], dtype=float).reshape(-1)
    used = signal[np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.size - 1)]
    interpolated = np.stack([np.interp(t, times, signal[:, c]) for c in range(3)], axis=1)
    factor = used / interpolated
    reflectance = reflectance * factor
    if sigma is not None:
        sigma = sigma * factor
    return reflectance, sigma


def lamp_check(calibrations, max_step=MAX_STEP, max_total=MAX_TOTAL):
    """None when the lamp stayed in range, else ``{"message", "max_step", "total", "references"}``.

    Out of range: a channel's signal moved by more than ``max_step`` between
    two consecutive references (the interpolation cannot follow it), or by
    more than ``max_total`` from the first reference.
    """
    times, signal = lamp_signal(calibrations)
    if times.size < 2:
        return None
    first = signal[0]
    total = float(np.max(np.abs(signal / first - 1.0)))
    step = float(np.max(np.abs(signal[1:] / signal[:-1] - 1.0)))
    if step <= max_step and total <= max_total:
        return None
    parts = []
    if step > max_step:
        parts.append(f"its signal moved by {100 * step:.1f} % between two references (at most "
                     f"{100 * max_step:g} % is corrected)")
    if total > max_total:
        parts.append(f"by {100 * total:.1f} % since the run's first reference (at most {100 * max_total:g} %)")
    return {"message": "the lamp drifted out of range: " + " and ".join(parts)
                       + "; the readings are corrected by interpolation, but check the lamp",
            "max_step": step, "total": total, "references": int(times.size)}
