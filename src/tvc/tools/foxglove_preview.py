"""``tvc review FILE.mcap --layout-png OUT.png``: what config/foxglove-layout.json shows, drawn with matplotlib.

Not Foxglove: a stand-in where Studio cannot run (a headless machine, the README's picture). It follows the
layout file itself: the panels where its split tree puts them, each Plot's and StateTransitions' message
paths evaluated on the recorded messages, the Log panel's topic as text, and the 3D panel's
``foxglove.SceneUpdate`` primitives (cylinders, lines, arrows) at one instant, placed with the recorded
``/tf``. The 3D instant is marked on every time axis.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from tvc.io.recorder import Recording
from tvc.tools.plotting import pyplot

_LEVELS = {1: ("DEBUG", "0.5"), 2: ("INFO", "0.15"), 3: ("WARN", "tab:orange"), 4: ("ERROR", "tab:red"), 5: ("FATAL", "darkred")}


def _rects(node: Any, x: float, y: float, w: float, h: float, out: dict[str, tuple[float, float, float, float]]) -> None:
    """The layout's split tree → a rectangle per panel (figure coordinates, y up)."""
    if isinstance(node, str):
        out[node] = (x, y, w, h)
        return
    share = node.get("splitPercentage", 50.0) / 100.0
    if node["direction"] == "row":
        _rects(node["first"], x, y, w * share, h, out)
        _rects(node["second"], x + w * share, y, w * (1 - share), h, out)
    else:
        _rects(node["first"], x, y + h * (1 - share), w, h * share, out)
        _rects(node["second"], x, y, w, h * (1 - share), out)


def _value(payload: Any, parts: list[str]) -> Any:
    for part in parts:
        if part.startswith("["):
            k = int(part[1:-1])
            payload = payload[k] if isinstance(payload, list) and k < len(payload) else None
        else:
            payload = payload.get(part) if isinstance(payload, dict) else None
        if payload is None:
            return None
    return payload


def _series(rec: Recording, path: str, t0: int) -> tuple[list[float], list[Any]]:
    topic, _, rest = path.partition(".")
    parts = re.findall(r"[^.\[\]]+|\[\d+\]", rest)
    msgs = rec.messages.get(topic, [])
    return [(t - t0) / 1e9 for t, _ in msgs], [_value(m, parts) for _, m in msgs]


def _rotate(q: dict[str, float], v: tuple[float, float, float]) -> tuple[float, float, float]:
    """v rotated by the unit quaternion q ({x, y, z, w})."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    vx, vy, vz = v
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx)


def _nearest(msgs: list[tuple[int, Any]], t: int) -> Any:
    return min(msgs, key=lambda m: abs(m[0] - t))[1] if msgs else None


def render(rec: Recording, layout_path: Path, out: Path, at_s: float | None = None) -> Path:
    plt = pyplot()
    layout = json.loads(Path(layout_path).read_text())
    panels: dict[str, dict[str, Any]] = layout["configById"]
    rects: dict[str, tuple[float, float, float, float]] = {}
    _rects(layout["layout"], 0.0, 0.0, 1.0, 1.0, rects)
    states = rec.messages.get("/tvc/state", [])
    t0 = states[0][0] if states else 0
    scenes = rec.messages.get("/tvc/scene", [])
    if at_s is None:  # the most tilted instant: the picture shows the mechanism at work
        est = [(t, m["estimate"]) for t, m in states if m.get("estimate")]
        at_ns = max(est, key=lambda e: math.hypot(e[1]["alpha_deg"], e[1]["beta_deg"]))[0] if est else t0
    else:
        at_ns = t0 + int(at_s * 1e9)
    fig = plt.figure(figsize=(16, 9), dpi=100)
    pad = 0.012
    for pid, (x, y, w, h) in rects.items():
        kind, cfg = pid.split("!")[0], panels[pid]
        rect = (x + pad + 0.02, y + pad + 0.03, w - 2 * pad - 0.025, h - 2 * pad - 0.06)
        title = cfg.get("foxglovePanelTitle", kind)
        if kind == "3D":
            ax3 = fig.add_axes(rect, projection="3d")
            _scene(ax3, _nearest(scenes, at_ns), _nearest(rec.messages.get("/tf", []), at_ns))
            ax3.set_title(f"{title}, t = {(at_ns - t0) / 1e9:.2f} s", fontsize=9)
            continue
        ax = fig.add_axes(rect)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
        if kind == "Plot":
            for p in cfg["paths"]:
                t, v = _series(rec, p["value"], t0)
                ax.plot(t, [math.nan if x is None else x for x in v], lw=1, label=p.get("label", p["value"]))
            ax.legend(fontsize=6, loc="upper right", ncol=2)
            ax.axvline((at_ns - t0) / 1e9, color="0.3", lw=0.8, ls=":")
            ax.grid(alpha=0.3)
        elif kind == "StateTransitions":
            _transitions(ax, rec, cfg["paths"], t0)
            ax.axvline((at_ns - t0) / 1e9, color="0.3", lw=0.8, ls=":")
        elif kind == "RosOut":
            _log(ax, rec.messages.get(cfg["topicToRender"], []), t0)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _transitions(ax: Any, rec: Recording, paths: list[dict[str, Any]], t0: int) -> None:
    from matplotlib.patches import Rectangle

    plt = pyplot()

    colours: dict[str, Any] = {}
    cmap = plt.get_cmap("tab10")
    for row, p in enumerate(paths):
        t, v = _series(rec, p["value"], t0)
        for k in range(len(t)):
            if v[k] is None:
                continue
            c = colours.setdefault(str(v[k]), cmap(len(colours) % 10))
            end = t[k + 1] if k + 1 < len(t) else t[k]
            ax.barh(-row, end - t[k], left=t[k], height=0.6, color=c, lw=0)
    ax.set_yticks([-r for r in range(len(paths))], [p.get("label", p["value"]) for p in paths], fontsize=7)
    ax.legend(
        handles=[Rectangle((0, 0), 1, 1, color=c, label=s) for s, c in colours.items()], fontsize=6, ncol=4, loc="lower right"
    )


def _log(ax: Any, msgs: list[tuple[int, Any]], t0: int) -> None:
    ax.axis("off")
    lines = msgs[-14:]
    for k, (t, m) in enumerate(lines):
        name, colour = _LEVELS.get(m.get("level", 0), ("?", "0.3"))
        text = f"{(t - t0) / 1e9:8.3f} s  {name:5s}  {m.get('message', '')}"
        ax.text(0.0, 1.0 - (k + 0.5) / max(len(lines), 14), text, fontsize=7, family="monospace", color=colour, va="center")


def _scene(ax: Any, scene: Any, tf: Any) -> None:
    """The SceneUpdate's primitives in the base frame (platform-frame entities moved by the /tf transform)."""
    import numpy as np

    if scene is None:
        ax.text2D(0.3, 0.5, "no /tvc/scene in the recording", transform=ax.transAxes)
        return

    def place(frame: str, p: tuple[float, float, float]) -> tuple[float, float, float]:
        if frame == "tvc_base" or tf is None:
            return p
        r = _rotate(tf["rotation"], p)
        tr = tf["translation"]
        return (r[0] + tr["x"], r[1] + tr["y"], r[2] + tr["z"])

    def colour(c: dict[str, float]) -> tuple[float, float, float, float]:
        return (c["r"], c["g"], c["b"], c["a"])

    for e in scene["entities"]:
        frame = e["frame_id"]
        for cyl in e["cylinders"]:
            pos, q, size = cyl["pose"]["position"], cyl["pose"]["orientation"], cyl["size"]
            a = np.linspace(0, 2 * math.pi, 48)
            for dz in (-size["z"] / 2, size["z"] / 2):
                ring = [
                    place(frame, _offset(pos, _rotate(q, (size["x"] / 2 * math.cos(u), size["y"] / 2 * math.sin(u), dz))))
                    for u in a
                ]
                xs, ys, zs = zip(*ring, strict=True)
                ax.plot(xs, ys, zs, color=colour(cyl["color"]), lw=1.2)
            for u in a[::6]:
                ends = [
                    place(frame, _offset(pos, _rotate(q, (size["x"] / 2 * math.cos(u), size["y"] / 2 * math.sin(u), dz))))
                    for dz in (-size["z"] / 2, size["z"] / 2)
                ]
                xs, ys, zs = zip(*ends, strict=True)
                ax.plot(xs, ys, zs, color=colour(cyl["color"]), lw=0.8)
        for line in e["lines"]:
            pts = [place(frame, (p["x"], p["y"], p["z"])) for p in line["points"]]
            xs, ys, zs = zip(*pts, strict=True)
            ax.plot(xs, ys, zs, color=colour(line["color"]), lw=5, solid_capstyle="round")
            ax.scatter(xs, ys, zs, color="0.2", s=14)
        for arrow in e["arrows"]:
            pos, q = arrow["pose"]["position"], arrow["pose"]["orientation"]
            start = place(frame, (pos["x"], pos["y"], pos["z"]))
            tip = place(frame, _offset(pos, _rotate(q, (arrow["shaft_length"] + arrow["head_length"], 0.0, 0.0))))
            d = [b - a for a, b in zip(start, tip, strict=True)]
            ax.quiver(*start, *d, color=colour(arrow["color"]), lw=2.5, arrow_length_ratio=0.25)
    ax.set_xlim(-0.25, 0.25)
    ax.set_ylim(-0.25, 0.25)
    ax.set_zlim(-0.05, 0.6)
    ax.set_box_aspect((1, 1, 1.3))
    ax.view_init(elev=16, azim=-30)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.set_zlabel("z (m)", fontsize=7)
    ax.tick_params(labelsize=6)


def _offset(pos: dict[str, float], v: tuple[float, float, float]) -> tuple[float, float, float]:
    return (pos["x"] + v[0], pos["y"] + v[1], pos["z"] + v[2])
