"""Tilt steps found in recorded series, and their step-response figures (pure: series in, records out).

The rule (docs/telemetry.md, "Step responses"):

- A **step** is a jump of the raw (commanded) angle setpoint by more than ``jump_min_deg`` between two
  consecutive samples, or, after a time without a setpoint, away from the limited setpoint of that moment.
- It counts only if the new value is then **held** (every following sample within ``hold_tol_deg`` of it)
  for at least ``hold_min_s``, and the driver was tracking (limited setpoint and estimate present) that
  long. The hold ends at the next sample that differs, at the first one without a setpoint, or at the end.
- It is measured on the limited setpoint and the FK estimate. Its start is the limited setpoint at the
  jump, its final value the limited setpoint at the end of the hold (a setpoint outside the reach is
  measured to where it was clamped); a step whose limited size is not above ``jump_min_deg`` is left out.
- Overshoot: the largest (estimate − final)·u, u the step's unit direction in (α, β), and in % of the size.
- Rise time: from 10 % to 90 % of the way along u (linear interpolation between samples).
- Settling time within a band: from the reference until the tilt error |estimate − final| (both axes)
  last enters the band and stays within it to the end of the hold, for at least ``settled_min_s``; None
  if it does not. The references are the raw setpoint's jump and the limited setpoint's arrival (the first
  sample from which it stays within ``arrive_tol_deg`` of its final value). From the arrival it can be
  negative: settled before the limited setpoint got there.

Times are in seconds on one time base for all three series. The figures' resolution is the series' sample
period: a recording's /tvc/state comes at ``telemetry.state_rate_hz`` (20 Hz by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TiltSeries:
    """Samples of a tilt (α, β) in degrees at times ``t_s``; NaN where there is no value."""

    t_s: tuple[float, ...]
    alpha_deg: tuple[float, ...]
    beta_deg: tuple[float, ...]


@dataclass(frozen=True)
class StepRule:
    jump_min_deg: float = 2.0
    hold_min_s: float = 0.8
    hold_tol_deg: float = 0.1
    arrive_tol_deg: float = 0.001
    bands_deg: tuple[float, ...] = (0.5, 0.2)
    settled_min_s: float = 0.2  # within the band at least this long before the hold ends, else "not settled"
    error_after_s: float = 0.25  # the largest error from this long after the limited setpoint's arrival


@dataclass(frozen=True)
class Settling:
    band_deg: float
    from_setpoint_s: float | None  # None: not within the band by the end of the hold
    from_limited_s: float | None


@dataclass(frozen=True)
class StepTrace:
    """The error over the step, from the last sample before the jump to the end of the hold."""

    t_s: tuple[float, ...]  # since the raw setpoint's jump
    along_deg: tuple[float, ...]  # (estimate − final)·u: negative short of the final value, positive past it
    error_deg: tuple[float, ...]  # |estimate − final|, both axes


@dataclass(frozen=True)
class StepResponse:
    t_s: float  # the raw setpoint's jump
    hold_s: float  # from the jump to the end of the raw setpoint's hold
    setpoint_deg: tuple[float, float]  # the raw setpoint held
    start_deg: tuple[float, float]  # the limited setpoint at the jump
    final_deg: tuple[float, float]  # the limited setpoint at the end of the hold
    size_deg: float
    limited_arrival_s: float  # from the jump until the limited setpoint arrived
    overshoot_deg: float
    overshoot_pct: float
    rise_s: float | None  # 10-90 %; None if the estimate did not reach 90 %
    settling: tuple[Settling, ...]  # one per band of the rule
    error_after_deg: float | None  # the largest error from rule.error_after_s after the arrival
    trace: StepTrace


def _arrays(s: TiltSeries) -> tuple[np.ndarray, np.ndarray]:
    if not len(s.t_s) == len(s.alpha_deg) == len(s.beta_deg):
        raise ValueError("a TiltSeries needs as many α and β samples as times")
    return np.asarray(s.t_s, dtype=float), np.column_stack([s.alpha_deg, s.beta_deg]).astype(float).reshape(-1, 2)


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """The first time y rises to ``level``, interpolated linearly between the samples around it."""
    above = np.nonzero(y >= level)[0]
    if not above.size:
        return None
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


def _settled_at(t: np.ndarray, err: np.ndarray, band: float, settled_min_s: float) -> float | None:
    """When ``err`` last falls to ``band`` and stays within it to the end, at least ``settled_min_s``
    before the end; None if not."""
    outside = np.nonzero(err > band)[0]
    if not outside.size:
        return float(t[0])
    m = int(outside[-1])
    if m == len(err) - 1:
        return None
    at = float(t[m] + (err[m] - band) / (err[m] - err[m + 1]) * (t[m + 1] - t[m]))
    return at if t[-1] - at >= settled_min_s else None


def find_steps(raw: TiltSeries, limited: TiltSeries, estimate: TiltSeries, rule: StepRule = StepRule()) -> list[StepResponse]:
    """The steps of the raw setpoint (by the rule above) and their figures, in time order.

    ``limited`` and ``estimate`` share their times (the state samples); ``raw`` may have its own."""
    rt, rv = _arrays(raw)
    st, lim = _arrays(limited)
    et, est = _arrays(estimate)
    if st.shape != et.shape or not np.array_equal(st, et):
        raise ValueError("the limited setpoint and the estimate must be sampled at the same times")
    tracking = np.isfinite(lim).all(axis=1) & np.isfinite(est).all(axis=1)
    tracked_t = st[tracking]
    tracked_i = np.nonzero(tracking)[0]
    valid = np.isfinite(rv).all(axis=1)
    steps: list[StepResponse] = []
    k = 0
    while k < len(rt):
        if valid[k]:
            n = int(np.searchsorted(tracked_t, rt[k], side="right"))  # the last tracking sample at or before
            i0 = int(tracked_i[n - 1]) if n else None
            step, k_next = _step_at(k, i0, rt, rv, valid, st, lim, est, tracking, rule)
            if step is not None:
                steps.append(step)
                k = k_next
                continue
        k += 1
    return steps


def _step_at(
    k: int,
    i0: int | None,
    rt: np.ndarray,
    rv: np.ndarray,
    valid: np.ndarray,
    st: np.ndarray,
    lim: np.ndarray,
    est: np.ndarray,
    tracking: np.ndarray,
    rule: StepRule,
) -> tuple[StepResponse | None, int]:
    t_jump = float(rt[k])
    if i0 is None:
        return None, k + 1
    reference = rv[k - 1] if k > 0 and valid[k - 1] else lim[i0]
    if math.hypot(*(rv[k] - reference)) <= rule.jump_min_deg:
        return None, k + 1
    j = k
    while j + 1 < len(rt) and valid[j + 1] and math.hypot(*(rv[j + 1] - rv[k])) <= rule.hold_tol_deg:
        j += 1
    if j + 1 < len(rt):  # the next setpoint differs, or there is none
        t_end = window_end = float(rt[j + 1])
    else:  # held to the end of the recording
        t_end, window_end = max(float(rt[j]), float(st[-1])), math.inf
    if t_end - t_jump < rule.hold_min_s:
        return None, k + 1
    window = [i0]
    for i in range(i0 + 1, len(st)):
        if st[i] >= window_end or not tracking[i]:
            break
        window.append(i)
    w = np.asarray(window)
    t = st[w]
    if len(w) < 3 or t[-1] - t_jump < rule.hold_min_s:
        return None, k + 1
    start, final = lim[w[0]], lim[w[-1]]
    size = float(math.hypot(*(final - start)))
    if size <= rule.jump_min_deg:
        return None, j + 1
    u = (final - start) / size
    away = np.nonzero(np.hypot(*(lim[w] - final).T) > rule.arrive_tol_deg)[0]  # the start, at least
    t_arrive = float(t[int(away[-1]) + 1])  # the last sample is the final value itself
    along = (est[w] - final) @ u
    err = np.hypot(*(est[w] - final).T)
    progress = (est[w] - start) @ u / size
    t10, t90 = _crossing(t, progress, 0.1), _crossing(t, progress, 0.9)
    settling = []
    for band in rule.bands_deg:
        at = _settled_at(t, err, band, rule.settled_min_s)
        settling.append(Settling(band, None if at is None else at - t_jump, None if at is None else at - t_arrive))
    late = err[t >= t_arrive + rule.error_after_s - 1e-9]  # a sample at the instant itself counts
    overshoot = max(0.0, float(along.max()))
    step = StepResponse(
        t_s=t_jump,
        hold_s=t_end - t_jump,
        setpoint_deg=(float(rv[k][0]), float(rv[k][1])),
        start_deg=(float(start[0]), float(start[1])),
        final_deg=(float(final[0]), float(final[1])),
        size_deg=size,
        limited_arrival_s=t_arrive - t_jump,
        overshoot_deg=overshoot,
        overshoot_pct=100.0 * overshoot / size,
        rise_s=None if t10 is None or t90 is None else t90 - t10,
        settling=tuple(settling),
        error_after_deg=float(late.max()) if late.size else None,
        trace=StepTrace(tuple((t - t_jump).tolist()), tuple(along.tolist()), tuple(err.tolist())),
    )
    return step, j + 1
