"""``tvc review FILE.mcap [...]``: a recording's summary at a glance, a plot, CSV export, JSON.

Reads with the streaming reader, so files that were never closed (a killed service) are read up to their
last complete chunk, and says so. Anything that is not MCAP is refused with a clear message.

Reads telemetry schema version 2 (docs/telemetry.md: a value that does not exist is left out) and version 1
recordings (nulls, per-leg lists with null entries, flat setpoint counters) alike.
"""

from __future__ import annotations

import csv
import itertools
import math
import statistics
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tvc.control.status import ServiceState
from tvc.io.recorder import Recording
from tvc.protocol.codec import FirmwareState
from tvc.tools.plotting import pyplot
from tvc.tools.step_response import StepResponse, StepRule, TiltSeries, find_steps

_LEG_COLORS = ("tab:blue", "tab:orange", "tab:green")


def _rms(values: list[float]) -> float | None:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else None


def summarize(rec: Recording) -> dict[str, Any]:
    all_times = [t for msgs in rec.messages.values() for t, _ in msgs]
    t0 = min(all_times) if all_times else 0
    duration = (max(all_times) - t0) / 1e9 if all_times else 0.0
    topics = {
        topic: {
            "messages": len(msgs),
            "rate_hz": (len(msgs) - 1) / ((msgs[-1][0] - msgs[0][0]) / 1e9)
            if len(msgs) > 1 and msgs[-1][0] > msgs[0][0]
            else 0.0,
        }
        for topic, msgs in sorted(rec.messages.items())
    }
    states = rec.messages.get("/tvc/state", [])
    err: dict[str, list[float]] = {"alpha_deg": [], "beta_deg": []}
    at_limit = active = 0
    state_time: dict[str, float] = {}
    for k, (t, s) in enumerate(states):
        dt = (states[k + 1][0] - t) / 1e9 if k + 1 < len(states) else 0.0
        state_time[s.get("state", "?")] = state_time.get(s.get("state", "?"), 0.0) + dt
        lim, est = s.get("limited"), s.get("estimate")
        if s.get("state") == "active" and lim and est:
            active += 1
            at_limit += bool(lim.get("at_limit"))
            for axis in err:
                err[axis].append(est[axis] - lim[axis])
    tracking = {axis: {"rms": _rms(v), "max": max((abs(x) for x in v), default=None)} for axis, v in err.items()}
    timeline = [
        {"t_s": round((t - t0) / 1e9, 3), **{k: v for k, v in e.items() if k != "stamp_ns"}}
        for t, e in rec.messages.get("/tvc/events", [])
    ]
    last = states[-1][1] if states else {}
    steps, source = step_responses(rec)
    periods = sorted(b[0] - a[0] for a, b in itertools.pairwise(states))
    loads = {"loads": _loads_summary(rec)} if rec.messages.get(LOADS_TOPIC) else {}
    return {
        "files": [str(p) for p in rec.paths],
        "closed": rec.closed,
        "truncated": rec.truncated,
        "duration_s": duration,
        "topics": topics,
        "tracking_error_deg": tracking,
        "time_at_limit_fraction": at_limit / active if active else 0.0,
        "time_in_state_s": {k: round(v, 3) for k, v in state_time.items()},
        "timeline": timeline,
        "rejected": last.get("rejected", {}),
        "loop": last.get("loop", {}),
        "cpu": _cpu_summary([s.get("loop", {}).get("cpu") for _, s in states]),
        "final_state": last.get("state"),
        "step_response": {
            "rule": asdict(STEP_RULE),
            "setpoint_source": source,
            "state_period_s": periods[len(periods) // 2] / 1e9 if periods else None,
            "steps": [{k: v for k, v in asdict(step).items() if k != "trace"} for step in steps],
        },
        **loads,
    }


LOAD_FAULTS = ("duct_fouling", "leg_friction")


def _cpu_summary(views: list[dict[str, Any] | None]) -> dict[str, Any]:
    """The service's own CPU over the recording (``loop.cpu`` in the state samples): the median of the samples'
    figures, and the worst p99 and max of the loop thread's CPU per tick."""
    got = [v for v in views if v]
    if not got:
        return {}

    def med(values: list[float]) -> float:
        return round(statistics.median(values), 4) if values else 0.0

    names = sorted({t["name"] for v in got for t in v.get("threads", [])})
    out: dict[str, Any] = {
        "samples": len(got),
        "tick_median_us": med([v["tick_us"]["median_us"] for v in got]),
        "tick_p99_us_max": max(v["tick_us"]["p99_us"] for v in got),
        "tick_max_us": max(v["tick_us"]["max_us"] for v in got),
        "loop_share": med([v["loop_share"] for v in got]),
        "driver_share": med([v["driver_share"] for v in got]),
        "threads": {n: med([t["share"] for v in got for t in v.get("threads", []) if t["name"] == n]) for n in names},
    }
    if any("simulator_share" in v for v in got):
        out["simulator_share"] = med([v["simulator_share"] for v in got if "simulator_share" in v])
    for half in ("estimate_us", "test_us"):
        if any(half in v for v in got):
            out[half.replace("_us", "_p99_us_max")] = max(v[half]["p99_us"] for v in got if half in v)
    return out


def _loads_summary(rec: Recording) -> dict[str, Any]:
    """The loads at a glance: the thrust's range, the lateral load's size, the largest test statistics."""
    s = _loads_series(rec)
    t = s["t"]
    finite = [v for v in s["thrust"] if math.isfinite(v)]
    lateral = [math.hypot(a, b) for a, b in zip(s["lat_i"], s["lat_j"], strict=True) if math.isfinite(a + b)]
    leg_max = [max((v for v in s[f"leg_score{k}"] if math.isfinite(v)), default=None) for k in range(3)]
    kinds = {e.get("kind") for _, e in rec.messages.get("/tvc/events", []) if e.get("event") == "fault"}
    return {
        "estimates": len(t),
        "rate_hz": (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0,
        "thrust_n": {"mean": sum(finite) / len(finite), "min": min(finite), "max": max(finite)} if finite else None,
        "lateral_n": {"rms": _rms(lateral), "max": max(lateral)} if lateral else None,
        "score_max": {"duct": max((v for v in s["duct"] if math.isfinite(v)), default=None), "legs": leg_max},
        "threshold": next((v for v in s["threshold"] if math.isfinite(v)), None),
        "findings": sorted(k for k in kinds if k in LOAD_FAULTS),
    }


def _render_loads(loads: dict[str, Any]) -> list[str]:
    thrust, lateral, score = loads["thrust_n"], loads["lateral_n"], loads["score_max"]
    line = f"loads ({LOADS_TOPIC}): {loads['estimates']} estimates at {loads['rate_hz']:.1f} Hz"
    if thrust:
        line += f"; thrust mean {thrust['mean']:.1f} N ({thrust['min']:.0f}..{thrust['max']:.0f} N)"
    if lateral:
        line += f"; lateral load RMS {lateral['rms']:.1f} N, max {lateral['max']:.0f} N"
    legs = "/".join("—" if v is None else f"{v:.1f}" for v in score["legs"])
    duct = "—" if score["duct"] is None else f"{score['duct']:.1f}"
    level = "—" if loads["threshold"] is None else f"{loads['threshold']:.1f}"
    return [
        line,
        f"  largest test statistics: duct {duct}, legs {legs} (alarm level {level}); "
        f"load findings: {', '.join(loads['findings']) or 'none'}",
    ]


STEP_RULE = StepRule()
_NAN2 = (math.nan, math.nan)


def _tilt(d: dict[str, Any] | None) -> tuple[float, float]:
    return (d.get("alpha_deg", math.nan), d.get("beta_deg", math.nan)) if d else _NAN2


def _series_of(samples: list[tuple[float, tuple[float, float]]]) -> TiltSeries:
    return TiltSeries(tuple(t for t, _ in samples), tuple(v[0] for _, v in samples), tuple(v[1] for _, v in samples))


def step_series(rec: Recording) -> tuple[TiltSeries, TiltSeries, TiltSeries, str]:
    """The raw setpoint, the limited setpoint and the estimate, in seconds since the first state message.

    The raw setpoint is every angle setpoint as received (/tvc/setpoints, with a gap wherever none came for
    the setpoint timeout) when the recording has them, else the state's setpoint while fresh. The name of
    the source comes last."""
    states = rec.messages.get("/tvc/state", [])
    t0 = states[0][0] if states else 0
    timeout_s = states[0][1].get("setpoint_timeout_s", 0.5) if states else 0.5
    limited = _series_of([((t - t0) / 1e9, _tilt(s.get("limited"))) for t, s in states])
    estimate = _series_of([((t - t0) / 1e9, _tilt(s.get("estimate"))) for t, s in states])
    received = rec.messages.get("/tvc/setpoints", [])
    raw: list[tuple[float, tuple[float, float]]] = []
    if received:
        for t, sp in received:
            t_s = (t - t0) / 1e9
            if raw and t_s - raw[-1][0] > timeout_s:
                raw.append((raw[-1][0] + timeout_s, _NAN2))  # the setpoint went stale here
            mode = sp.get("mode")
            raw.append((t_s, _tilt(sp) if mode == "angle" else (0.0, 0.0) if mode == "neutral" else _NAN2))
        return _series_of(raw), limited, estimate, "/tvc/setpoints"
    for t, s in states:
        sp = s.get("setpoint") or {}
        fresh = s.get("setpoint_fresh") and sp.get("mode", "angle") in ("angle", "neutral")
        value = (0.0, 0.0) if sp.get("mode") == "neutral" else _tilt(sp)
        raw.append(((t - t0) / 1e9, value if fresh else _NAN2))
    return _series_of(raw), limited, estimate, "/tvc/state"


def step_responses(rec: Recording) -> tuple[list[StepResponse], str]:
    """The recording's tilt steps and their figures (tvc.tools.step_response), and the setpoints' source."""
    raw, limited, estimate, source = step_series(rec)
    return find_steps(raw, limited, estimate, STEP_RULE), source


def render_text(summary: dict[str, Any]) -> str:
    lines = []
    for f in summary["files"]:
        note = (
            "closed" if summary["closed"].get(f) else "NOT CLOSED (the writer did not finish: read up to its last complete chunk)"
        )
        lines.append(f"{f}: {note}")
    lines.append(f"duration {summary['duration_s']:.1f} s, final state {summary['final_state']}")
    lines.append("topics:")
    for topic, t in summary["topics"].items():
        lines.append(f"  {topic:16s} {t['messages']:7d} messages  {t['rate_hz']:7.1f} Hz")
    lines.append("tracking error (estimate - limited setpoint, while active):")
    for axis, v in summary["tracking_error_deg"].items():
        if v["rms"] is None:
            lines.append(f"  {axis}: no active samples")
        else:
            lines.append(f"  {axis}: RMS {v['rms']:.3f}°  max {v['max']:.3f}°")
    lines.append(f"time at the workspace limit: {100 * summary['time_at_limit_fraction']:.1f} % of active time")
    lines.append("time in state: " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["time_in_state_s"].items()))
    lines.append("timeline:")
    for e in summary["timeline"]:
        if e["event"] == "state":
            lines.append(f"  {e['t_s']:8.3f} s  state {e.get('previous')} → {e.get('state')}")
        elif e["event"] == "setpoint":
            lines.append(f"  {e['t_s']:8.3f} s  setpoint {e.get('kind')} {e.get('detail', '')}".rstrip())
        else:
            where = "" if e.get("leg") is None else f" leg {e['leg']}"
            lines.append(f"  {e['t_s']:8.3f} s  {e['event']} {e.get('kind')}{where} {e.get('detail', '')}".rstrip())
    flat = {k: v for k, v in _flat(summary["rejected"]).items() if v and not k.split(".")[-1].startswith(_NOT_REJECTED)}
    lines.append("rejected inputs: " + (", ".join(f"{k} {v}" for k, v in sorted(flat.items())) or "none"))
    lines.extend(_render_steps(summary["step_response"]))
    if "loads" in summary:
        lines.extend(_render_loads(summary["loads"]))
    loop = summary["loop"]
    if loop:
        lines.append(
            f"loop: {loop.get('rate_hz', 0):.0f} Hz, {loop.get('ticks')} ticks, {loop.get('late_ticks')} late, "
            f"max tick work {loop.get('max_tick_work_us', 0):.0f} µs"
        )
    cpu = summary.get("cpu")
    if cpu:
        threads = ", ".join(f"{k} {100 * v:.1f} %" for k, v in cpu["threads"].items())
        sim = f", simulator {100 * cpu['simulator_share']:.1f} % (left out)" if "simulator_share" in cpu else ""
        halves = "".join(
            f", {k.split('_')[0]} ticks p99 {cpu[k]:.0f} µs" for k in ("estimate_p99_us_max", "test_p99_us_max") if k in cpu
        )
        lines.append(
            f"cpu: loop thread {cpu['tick_median_us']:.0f} µs a tick (median), p99 up to {cpu['tick_p99_us_max']:.0f} µs"
            f"{halves}; loop {100 * cpu['loop_share']:.1f} %, driver {100 * cpu['driver_share']:.1f} % of a core{sim}"
        )
        lines.append(f"  threads (median share of a core): {threads}")
    return "\n".join(lines)


_NOT_REJECTED = ("accepted", "superseded", "signed_ok")


def _s(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f} s"


def _render_steps(sr: dict[str, Any]) -> list[str]:
    rule, steps = sr["rule"], sr["steps"]
    period = sr["state_period_s"]
    lines = [
        f"step responses: {len(steps)} (a setpoint jump > {rule['jump_min_deg']:g}° held ≥ {rule['hold_min_s']:g} s, "
        f"from {sr['setpoint_source']}; estimate sampled every {1e3 * period:.0f} ms)"
        if period
        else f"step responses: {len(steps)}"
    ]
    if steps:
        lines.append("  (settling: from the setpoint's jump, in brackets from the limited setpoint's arrival)")
    for st in steps:
        to = st["final_deg"]
        settle = ", ".join(f"{x['band_deg']:g}° {_s(x['from_setpoint_s'])} ({_s(x['from_limited_s'])})" for x in st["settling"])
        err = st["error_after_deg"]
        lines.append(
            f"  {st['t_s']:8.3f} s  {st['size_deg']:5.1f}° to ({to[0]:.1f}°, {to[1]:.1f}°): "
            f"overshoot {st['overshoot_deg']:.2f}° ({st['overshoot_pct']:.1f} %), rise {_s(st['rise_s'])}, "
            f"limited setpoint arrives {_s(st['limited_arrival_s'])}"
        )
        lines.append(
            f"              settled within {settle}; "
            f"error from {rule['error_after_s']:g} s after the arrival ≤ " + ("—" if err is None else f"{err:.2f}°")
        )
    return lines


def _flat(counts: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested counters as ``a.b.c`` keys (version 2 nests the setpoints' rejections one level deeper)."""
    out: dict[str, Any] = {}
    for k, v in counts.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _series(rec: Recording) -> dict[str, list]:
    states = rec.messages.get("/tvc/state", [])
    t0 = states[0][0] if states else 0
    out: dict[str, list] = {k: [] for k in ("t", "state", "sp_a", "sp_b", "lim_a", "lim_b", "est_a", "est_b")}
    for k in range(3):
        for name in ("L", "T", "F", "A"):
            out[f"{name}{k}"] = []
    nan = math.nan
    for t, s in states:
        out["t"].append((t - t0) / 1e9)
        out["state"].append(s.get("state"))
        sp, lim, est = s.get("setpoint") or {}, s.get("limited") or {}, s.get("estimate") or {}
        out["sp_a"].append(sp.get("alpha_deg", nan) if s.get("setpoint_fresh") else nan)
        out["sp_b"].append(sp.get("beta_deg", nan) if s.get("setpoint_fresh") else nan)
        out["lim_a"].append(lim.get("alpha_deg", nan))
        out["lim_b"].append(lim.get("beta_deg", nan))
        out["est_a"].append(est.get("alpha_deg", nan))
        out["est_b"].append(est.get("beta_deg", nan))
        actuators: list[dict[str, Any]] = [a if a and a.get("heard", True) else {} for a in s.get("actuators") or [None] * 3]
        legs = s.get("legs_measured_mm") or [a.get("length_mm") for a in actuators]  # v2 leaves out the list
        targets = s.get("legs_target_mm") or [None] * 3
        forces = s.get("forces_n") or [a.get("force_n") for a in actuators]
        for k in range(3):
            out[f"A{k}"].append(actuators[k].get("state"))
            out[f"L{k}"].append(nan if legs[k] is None else legs[k])
            out[f"T{k}"].append(nan if targets[k] is None else targets[k])
            out[f"F{k}"].append(nan if forces[k] is None else forces[k])
    return out


def write_csv(rec: Recording, directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    s = _series(rec)
    path = directory / "state.csv"
    header = [
        "t_s",
        "state",
        "setpoint_alpha_deg",
        "setpoint_beta_deg",
        "limited_alpha_deg",
        "limited_beta_deg",
        "estimate_alpha_deg",
        "estimate_beta_deg",
        "L1_mm",
        "L2_mm",
        "L3_mm",
        "target1_mm",
        "target2_mm",
        "target3_mm",
        "F1_n",
        "F2_n",
        "F3_n",
        "actuator1_state",
        "actuator2_state",
        "actuator3_state",
    ]
    keys = [
        "t",
        "state",
        "sp_a",
        "sp_b",
        "lim_a",
        "lim_b",
        "est_a",
        "est_b",
        "L0",
        "L1",
        "L2",
        "T0",
        "T1",
        "T2",
        "F0",
        "F1",
        "F2",
        "A0",
        "A1",
        "A2",
    ]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in zip(*(s[k] for k in keys)):
            w.writerow(row)
    out = [path]
    events = directory / "events.csv"
    with events.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "event", "state", "previous", "kind", "leg", "detail"])
        t0 = rec.messages["/tvc/state"][0][0] if rec.messages.get("/tvc/state") else 0
        for t, e in rec.messages.get("/tvc/events", []):
            w.writerow(
                [(t - t0) / 1e9, e.get("event"), e.get("state"), e.get("previous"), e.get("kind"), e.get("leg"), e.get("detail")]
            )
    out.append(events)
    return out


def plot_steps(steps: list[StepResponse], path: Path, title: str = "") -> Path:
    """Each step's error overlaid: along the step against the time since the setpoint jumped, and the
    tilt error against the time since the limited setpoint arrived, with the settling bands."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 8))
    for st in steps:
        tr = st.trace
        label = (
            f"{st.t_s:.1f} s: {st.size_deg:.1f}° to ({st.final_deg[0]:.0f}°, {st.final_deg[1]:.0f}°), "
            f"overshoot {st.overshoot_deg:.2f}°"
        )
        (line,) = axes[0].plot(tr.t_s, tr.along_deg, ".-", lw=1, ms=3, label=label)
        axes[0].axvline(st.limited_arrival_s, color=line.get_color(), lw=0.6, ls=":")
        axes[1].plot([t - st.limited_arrival_s for t in tr.t_s], tr.error_deg, ".-", lw=1, ms=3, color=line.get_color())
    axes[0].axhline(0.0, color="0.4", lw=0.8)
    axes[0].set_ylim(-3.0, max(2.5, 0.5 + max(st.overshoot_deg for st in steps)))
    axes[0].set_xlim(-0.1, 2.0)
    axes[0].set_xlabel("time since the setpoint jumped (s); dotted: the limited setpoint arrives; dots: the samples")
    axes[0].set_ylabel("estimate − final, along the step (deg)")
    axes[0].legend(fontsize=7, loc="lower right")
    for band in STEP_RULE.bands_deg:
        axes[1].axhline(band, color="tab:red", lw=0.8, ls="-.")
    axes[1].axvline(0.0, color="0.4", lw=0.8)
    axes[1].axvline(STEP_RULE.error_after_s, color="0.4", lw=0.8, ls=":")
    axes[1].set_ylim(0.0, 2.5)
    axes[1].set_xlim(-0.6, 1.5)
    axes[1].set_xlabel("time since the limited setpoint arrived (s)")
    axes[1].set_ylabel("|estimate − final| (deg)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title or "step responses", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plots(rec: Recording, path: Path, stroke_mm: tuple[float, float] | None = None) -> dict[str, Path]:
    """``--plot OUT.png``: the overview at OUT.png and, when the recording has tilt steps, their responses
    at OUT-steps.png; the paths by the summary's keys (``plot``, ``plot_steps``)."""
    out = {"plot": plot(rec, path, stroke_mm)}
    title = ", ".join(p.name for p in rec.paths)
    steps, _ = step_responses(rec)
    if steps:
        out["plot_steps"] = plot_steps(steps, path.with_name(f"{path.stem}-steps{path.suffix}"), title)
    if rec.messages.get(LOADS_TOPIC):
        out["plot_loads"] = plot_loads(rec, path.with_name(f"{path.stem}-loads{path.suffix}"), title)
    return out


LOADS_TOPIC = "/tvc/loads"


def _loads_series(rec: Recording) -> dict[str, list[float]]:
    """/tvc/loads (tvc.control.status.LoadsRecord) over time, on the state's time axis. Each estimate is
    placed at the instant it is for (``estimate_ns``, the centre of its window), not when it was published."""
    states = rec.messages.get("/tvc/state", [])
    loads = rec.messages.get(LOADS_TOPIC, [])
    t0 = states[0][0] if states else (loads[0][0] if loads else 0)
    nan = math.nan
    out: dict[str, list[float]] = {
        k: [] for k in ("t", "thrust", "thrust_sigma", "lat_i", "lat_j", "lat_i_sigma", "lat_j_sigma", "duct", "threshold")
    }
    for k in range(3):
        for name in ("meas", "pred", "leg_score"):
            out[f"{name}{k}"] = []
    for t, m in loads:
        age_ns = m.get("stamp_ns", 0) - m.get("estimate_ns", m.get("stamp_ns", 0))
        out["t"].append((t - age_ns - t0) / 1e9)
        out["thrust"].append(m.get("thrust_n", nan))
        out["thrust_sigma"].append(m.get("thrust_sigma_n", nan))
        lat, lat_sigma = m.get("lateral_n") or (nan, nan), m.get("lateral_sigma_n") or (nan, nan)
        out["lat_i"].append(lat[0])
        out["lat_j"].append(lat[1])
        out["lat_i_sigma"].append(lat_sigma[0])
        out["lat_j_sigma"].append(lat_sigma[1])
        out["duct"].append(m.get("duct_score", nan))
        out["threshold"].append(m.get("threshold", nan))
        measured, predicted = m.get("force_measured_n") or [nan] * 3, m.get("force_predicted_n") or [nan] * 3
        scores = m.get("leg_scores") or [nan] * 3
        for k in range(3):
            out[f"meas{k}"].append(measured[k])
            out[f"pred{k}"].append(predicted[k])
            out[f"leg_score{k}"].append(scores[k])
    return out


def plot_loads(rec: Recording, path: Path, title: str = "") -> Path:
    """The estimated thrust and lateral load at the duct (with ±1σ), each leg's measured against predicted
    force, and the fouling statistics against their alarm level, from /tvc/loads."""
    plt = pyplot()
    s = _loads_series(rec)
    t = s["t"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 12), sharex=True)
    lo = [a - b for a, b in zip(s["thrust"], s["thrust_sigma"], strict=True)]
    hi = [a + b for a, b in zip(s["thrust"], s["thrust_sigma"], strict=True)]
    axes[0].fill_between(t, lo, hi, color="tab:blue", alpha=0.2, lw=0)
    axes[0].plot(t, s["thrust"], color="tab:blue", lw=1, label="thrust (±1σ)")
    axes[0].set_ylabel("thrust (N)")
    for axis, color in (("i", "tab:orange"), ("j", "tab:green")):
        v, sigma = s[f"lat_{axis}"], s[f"lat_{axis}_sigma"]
        lo = [a - b for a, b in zip(v, sigma, strict=True)]
        hi = [a + b for a, b in zip(v, sigma, strict=True)]
        axes[1].fill_between(t, lo, hi, color=color, alpha=0.2, lw=0)
        axes[1].plot(t, v, color=color, lw=1, label=f"lateral, platform {axis} (±1σ)")
    axes[1].set_ylabel("lateral load at the duct (N)")
    for k, color in enumerate(_LEG_COLORS):
        axes[2].plot(t, s[f"meas{k}"], color=color, lw=1, label=f"leg {k + 1} measured")
        axes[2].plot(t, s[f"pred{k}"], "--", color=color, lw=0.8, label=f"leg {k + 1} predicted")
        axes[3].plot(t, s[f"leg_score{k}"], color=color, lw=1, label=f"leg {k + 1} friction")
    axes[2].set_ylabel("force (N)")
    axes[3].plot(t, s["duct"], color="tab:purple", lw=1, label="duct fouling")
    axes[3].plot(t, s["threshold"], color="tab:red", lw=0.8, ls="-.", label="alarm level")
    axes[3].set_yscale("symlog", linthresh=10.0)
    axes[3].set_ylabel("test statistic (χ², 2 dof)")
    axes[3].set_xlabel("t (s)")
    t0 = rec.messages["/tvc/state"][0][0] if rec.messages.get("/tvc/state") else 0
    for when, e in rec.messages.get("/tvc/events", []):
        if e.get("event") in ("fault", "fault_cleared") and e.get("kind") in LOAD_FAULTS:
            for ax in axes:
                ax.axvline((when - t0) / 1e9, color="tab:red", alpha=0.5, lw=0.8, ls="-" if e["event"] == "fault" else ":")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2, loc="upper right")
    axes[0].set_title((title or "loads") + " (red: a load fault raised, dotted: cleared)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot(rec: Recording, path: Path, stroke_mm: tuple[float, float] | None = None) -> Path:
    plt = pyplot()
    s = _series(rec)
    fig, axes = plt.subplots(6, 1, figsize=(10, 15), sharex=True)
    for ax, axis, name in ((axes[0], "a", "α"), (axes[1], "b", "β")):
        ax.plot(s["t"], s[f"sp_{axis}"], color="0.6", lw=1, label=f"{name} setpoint")
        ax.plot(s["t"], s[f"lim_{axis}"], "--", color="tab:blue", lw=1, label=f"{name} limited")
        ax.plot(s["t"], s[f"est_{axis}"], color="tab:red", lw=1, label=f"{name} estimate (FK)")
        ax.set_ylabel(f"{name} (deg)")
        ax.legend(fontsize=7, loc="upper right")
    for k, color in enumerate(_LEG_COLORS):
        axes[2].plot(s["t"], s[f"L{k}"], color=color, lw=1, label=f"leg {k + 1} measured")
        axes[2].plot(s["t"], s[f"T{k}"], "--", color=color, lw=0.8, label=f"leg {k + 1} target")
        axes[3].plot(s["t"], s[f"F{k}"], color=color, lw=1, label=f"actuator {k + 1}")
    if stroke_mm:
        for y in stroke_mm:
            axes[2].axhline(y, color="tab:red", lw=0.8, ls="-.")
    axes[2].set_ylabel("length (mm)")
    axes[2].legend(fontsize=6, ncol=3, loc="upper right")
    axes[3].set_ylabel("force (N)")
    axes[3].legend(fontsize=7, loc="upper right")
    names = [state.value for state in ServiceState]
    axes[4].step(s["t"], [names.index(x) if x in names else -1 for x in s["state"]], where="post")
    axes[4].set_yticks(range(len(names)), names, fontsize=7)
    axes[4].set_ylabel("service")
    firmware = [f.name for f in FirmwareState]
    for k, color in enumerate(_LEG_COLORS):
        axes[5].step(
            s["t"],
            [firmware.index(x) + 0.08 * (k - 1) if x in firmware else math.nan for x in s[f"A{k}"]],
            where="post",
            color=color,
            lw=1,
            label=f"actuator {k + 1}",
        )
    axes[5].set_yticks(range(len(firmware)), firmware, fontsize=7)
    axes[5].set_ylabel("firmware")
    axes[5].legend(fontsize=7, loc="upper right")
    axes[5].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    t0 = rec.messages["/tvc/state"][0][0] if rec.messages.get("/tvc/state") else 0
    lost_at = None
    for t, e in rec.messages.get("/tvc/events", []):
        x = (t - t0) / 1e9
        if e.get("event") == "fault":
            for ax in axes:
                ax.axvline(x, color="tab:red", alpha=0.3, lw=0.8)
        elif e.get("event") == "setpoint" and e.get("kind") == "lost":
            lost_at = x
        elif e.get("event") == "setpoint" and lost_at is not None:
            for ax in axes[:2]:
                ax.axvspan(lost_at, x, color="tab:orange", alpha=0.12, lw=0)  # no setpoint: neutral
            lost_at = None
    axes[0].set_title(", ".join(p.name for p in rec.paths), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
