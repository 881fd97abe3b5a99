"""``tvc review FILE.mcap [...]``: a recording's summary at a glance, a plot, CSV export, JSON.

Reads with the streaming reader, so files that were never closed (a killed service) are read up to their
last complete chunk, and says so. Anything that is not MCAP is refused with a clear message.

Reads telemetry schema version 2 (docs/telemetry.md: a value that does not exist is left out) and version 1
recordings (nulls, per-leg lists with null entries, flat setpoint counters) alike.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from tvc.control.status import ServiceState
from tvc.io.recorder import Recording
from tvc.protocol.codec import FirmwareState
from tvc.tools.plotting import pyplot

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
        "final_state": last.get("state"),
    }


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
    loop = summary["loop"]
    if loop:
        lines.append(
            f"loop: {loop.get('rate_hz', 0):.0f} Hz, {loop.get('ticks')} ticks, {loop.get('late_ticks')} late, "
            f"max tick work {loop.get('max_tick_work_us', 0):.0f} µs"
        )
    return "\n".join(lines)


_NOT_REJECTED = ("accepted", "superseded", "signed_ok")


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
        actuators = [a if a and a.get("heard", True) else {} for a in s.get("actuators") or [None] * 3]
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
