"""``tvc analyze``: the paper's kinematic and dynamic analyses as PNG plots and CSV files.

This is an adapter (it writes files); the numbers come from the pure kinematics and dynamics modules.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from msgspec.structs import replace

from tvc.config import Config
from tvc.errors import ForwardKinematicsError
from tvc.mechanism.dynamics import Dynamics, Loads, actuator_buoyancy
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.workspace import Workspace
from tvc.tools.closed_loop import ClosedLoopSummary, paper_runs
from tvc.tools.plotting import pyplot

if TYPE_CHECKING:
    from matplotlib.figure import Figure

plt = pyplot()

AMPLITUDE_RAD = math.pi / 9.0
LEG_STYLES = ("-", "--", ":")


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[float]]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
    return path


def _fk_contour(fig: Figure, ax: Any, grid: np.ndarray, z: np.ndarray, title: str) -> None:
    """One panel of the forward-kinematics grid: z over (L1, L2)."""
    cs = ax.contourf(grid, grid, z.T, levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("L1 (mm)")
    ax.set_ylabel("L2 (mm)")


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_workspace(ws: Workspace, path: Path) -> Path:
    boundary = ws.boundary()
    phi = np.array([p for p, _ in boundary] + [boundary[0][0] + 2 * math.pi])
    rho = np.degrees([r for _, r in boundary] + [boundary[0][1]])
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="polar")
    ax.plot(phi, rho, "k-", lw=2, label="reachable boundary")
    lim = ws.limits
    # which limit binds where
    colors = {"stroke": "tab:red", "tilt": "tab:blue", "revolute": "tab:green", "spherical": "tab:purple"}
    for kind, color in colors.items():
        mask = []
        for p, _ in boundary[::4]:
            bound = " ".join(ws.binding_limits(p))
            mask.append((p, kind in bound))
        pts = [p for p, m in mask if m]
        if pts:
            ax.scatter(pts, [math.degrees(ws.max_tilt(p)) for p in pts], s=8, color=color, label=f"bound by {kind}")
    ax.set_title(
        f"Reachable tilt |(α, β)| in degrees vs direction φ = atan2(β, α)\n"
        f"stroke [{lim.stroke_min_mm}, {lim.stroke_max_mm}] mm, tilt cone {lim.tilt_max_deg}°, "
        f"revolute [{lim.revolute_min_deg}, {lim.revolute_max_deg}]°, spherical ≤ {lim.spherical_max_deg}°",
        fontsize=8,
    )
    ax.legend(loc="lower left", fontsize=7, bbox_to_anchor=(-0.1, -0.12))
    return _save(fig, path)


def _tilt_grid(kin: Kinematics, n: int = 41) -> tuple[np.ndarray, list[list[float]]]:
    axis = np.linspace(-20.0, 20.0, n)
    rows = []
    for a in axis:
        for b in axis:
            pose = kin.inverse(math.radians(a), math.radians(b))
            r2 = kin.r2_mm
            px, py = pose.p_mm[0], pose.p_mm[1]
            rows.append(
                [
                    a,
                    b,
                    math.degrees(pose.gamma_rad),
                    px / r2,
                    py / r2,
                    math.hypot(px, py) / r2,
                    *(L - kin.home_leg_mm for L in pose.legs_mm),
                ]
            )
    return axis, rows


def _contours(
    path: Path, axis: np.ndarray, rows: list[list[float]], cols: Sequence[int], titles: Sequence[str], suptitle: str
) -> Path:
    n = len(axis)
    fig, axes = plt.subplots(1, len(cols), figsize=(4.2 * len(cols), 3.8))
    for ax, col, title in zip(np.atleast_1d(axes), cols, titles):
        z = np.array([r[col] for r in rows]).reshape(n, n)
        cs = ax.contourf(axis, axis, z.T, levels=20, cmap="viridis")
        fig.colorbar(cs, ax=ax)
        ax.set_xlabel("α (deg)")
        ax.set_ylabel("β (deg)")
        ax.set_title(title, fontsize=9)
    fig.suptitle(suptitle, fontsize=10)
    return _save(fig, path)


def _trajectory(t: np.ndarray, circle: bool, rate: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, q̇, q̈ of α = A sin(rate·t) and β = A cos(rate·t) (circle) or β = 0."""
    A, w = AMPLITUDE_RAD, rate
    a, ad, add = A * np.sin(w * t), A * w * np.cos(w * t), -A * w * w * np.sin(w * t)
    if circle:
        b, bd, bdd = A * np.cos(w * t), -A * w * np.sin(w * t), -A * w * w * np.cos(w * t)
    else:
        b = bd = bdd = np.zeros_like(t)
    return np.stack([a, b], 1), np.stack([ad, bd], 1), np.stack([add, bdd], 1)


def _leg_lines(
    path: Path,
    t: np.ndarray,
    series: dict[str, np.ndarray],
    ylabels: dict[str, str],
    title: str,
    limits: dict[str, tuple[float, float]] | None = None,
    xlabel: str = "t (s)",
) -> Path:
    fig, axes = plt.subplots(len(series), 1, figsize=(7, 2.8 * len(series)), squeeze=False)
    for ax, (name, values) in zip(axes[:, 0], series.items()):
        for i in range(values.shape[1]):
            ax.plot(t, values[:, i], LEG_STYLES[i % 3], label=f"actuator {i + 1}")
        if limits and name in limits:
            for y in limits[name]:
                ax.axhline(y, color="tab:red", lw=0.8, ls="-.")
        ax.set_ylabel(ylabels[name])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel(xlabel)
    axes[0, 0].set_title(title, fontsize=8)
    return _save(fig, path)


@dataclass(frozen=True)
class Analysis:
    files: list[Path]
    closed_loop: tuple[ClosedLoopSummary, ...]  # Fig. 24/25 through the simulator: without, with the feedforward


def _closed_loop(cfg: Config, out: Path, written: list[Path], notes: list[tuple[str, str, str]]) -> tuple[ClosedLoopSummary, ...]:
    """Fig. 24 and 25 in closed loop: the driver and the simulated actuators along α = (π/9)·sin t, β = 0, with
    all loads (the duct at 2.5 m/s), without and with the load feedforward, beside the inverse dynamics."""
    runs = paper_runs(cfg)
    summaries = [r.summary for r in runs]
    r0, r1, n0 = runs[0].run, runs[1].run, runs[0].nominal_n
    t = r0.t_s
    written.append(
        _write_csv(
            out / "fig24_25_closed_loop.csv",
            ["t_s", "alpha_set_deg", "alpha_reach_deg"]
            + [f"{k}{i}_{u}" for k, u in (("Lref", "mm"), ("L", "mm"), ("Lff", "mm")) for i in (1, 2, 3)]
            + [f"{k}{i}_n" for k in ("F", "Fff", "Fid") for i in (1, 2, 3)],
            [
                [
                    float(t[j]),
                    math.degrees(r0.setpoint_rad[j, 0]),
                    math.degrees(r0.reachable_rad[j, 0]),
                    *r0.reference_mm[j],
                    *r0.legs_mm[j],
                    *r1.legs_mm[j],
                    *r0.forces_n[j],
                    *r1.forces_n[j],
                    *n0[j],
                ]
                for j in range(len(t))
            ],
        )
    )
    fig, axes = plt.subplots(4, 1, figsize=(7, 10), sharex=True)
    for i in range(3):
        ax = axes[i]
        ax.plot(t, r0.reference_mm[:, i], "k:", lw=1, label="inverse kinematics at the reachable tilt (Fig. 14)")
        ax.plot(t, r0.legs_mm[:, i], "-", lw=1, label="closed loop, paper's PID")
        ax.plot(t, r1.legs_mm[:, i], "--", lw=1, label="closed loop, with the load feedforward")
        ax.set_ylabel(f"L{i + 1} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    for run, style, label in ((r0, "-", "paper's PID"), (r1, "--", "with the feedforward")):
        axes[3].plot(t, np.abs(run.legs_mm - run.reference_mm).max(axis=1), style, lw=1, label=label)
    axes[3].set_ylabel("max |L - L_ref| (mm)")
    axes[3].set_yscale("log")
    axes[3].grid(alpha=0.3)
    axes[3].legend(fontsize=7)
    axes[3].set_xlabel("t (s)")
    axes[0].set_title(
        "Fig. 24: leg length response, α = (π/9)·sin t, β = 0, through the simulator (all loads, duct at 2.5 m/s)", fontsize=8
    )
    written.append(_save(fig, out / "fig24_length_response.png"))
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for i in range(3):
        ax = axes[i]
        ax.plot(t, n0[:, i], "k:", lw=1, label="inverse dynamics along α_s (today's Fig. 25)")
        ax.plot(t, r0.forces_n[:, i], "-", lw=1, label="closed loop, paper's PID")
        ax.plot(t, r1.forces_n[:, i], "--", lw=1, label="closed loop, with the load feedforward")
        ax.set_ylabel(f"F{i + 1} (N)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[2].set_xlabel("t (s)")
    axes[0].set_title("Fig. 25: driving forces with all loads (duct at 2.5 m/s), closed loop through the simulator", fontsize=8)
    written.append(_save(fig, out / "fig25_forces_closed_loop.png"))
    s0, s1 = summaries
    lo_deg, hi_deg = (math.degrees(float(f(r0.reachable_rad[:, 0]))) for f in (np.min, np.max))
    notes.append(
        (
            "fig24_length_response.png",
            "Fig. 24 (length response with the PID)",
            "The driver and the simulated actuators in virtual time; the tilt is clamped to the reach (α in "
            f"[{lo_deg:.2f}°, {hi_deg:.2f}°]), "
            f"the reference is its inverse kinematics. From 1 s: max error {s0.length_error_max_mm:.3f} mm (PID), "
            f"{s1.length_error_max_mm:.3f} mm (feedforward); past the reach's edge {s0.reach_overshoot_deg:.2f}° and "
            f"{s1.reach_overshoot_deg:.2f}°.",
        )
    )
    notes.append(
        (
            "fig25_forces_closed_loop.png",
            "Fig. 25 (driving forces in closed loop)",
            f"Against inverse dynamics at the plant's own motion: RMS {s0.force_vs_model_rms_n:.2f} N (PID), "
            f"{s1.force_vs_model_rms_n:.2f} N (feedforward); against today's inverse-dynamics curve (fig25_forces_all) "
            f"0.5 s and more from the reach's edge: {s0.force_vs_nominal_rms_n:.1f} N, {s1.force_vs_nominal_rms_n:.1f} N. "
            "The feedforward's spikes are where the limiter brakes into the edge (300°/s²): the model's inertia.",
        )
    )
    return tuple(summaries)


def run_analyses(cfg: Config, out: Path, closed_loop: bool = True) -> Analysis:
    """Every figure; ``closed_loop``: also Fig. 24/25 through the simulator (some seconds)."""
    out.mkdir(parents=True, exist_ok=True)
    kin = Kinematics(cfg.geometry)
    dyn = Dynamics(cfg, kin)
    lim = cfg.limits
    written: list[Path] = []
    notes: list[tuple[str, str, str]] = []

    # Fig. 5 and 6: parasitic motion and length change over the tilt grid
    axis, rows = _tilt_grid(kin)
    header = ["alpha_deg", "beta_deg", "gamma_deg", "delta_px", "delta_py", "delta_lp", "dL1_mm", "dL2_mm", "dL3_mm"]
    written.append(_write_csv(out / "fig05_06_tilt_grid.csv", header, rows))
    written.append(
        _contours(
            out / "fig05_parasitic.png",
            axis,
            rows,
            (2, 3, 4, 5),
            ("γ (deg)", "δPx = Px/r2", "δPy = Py/r2", "δLp = |(Px, Py)|/r2"),
            "Fig. 5: parasitic motion over α, β ∈ ±20°",
        )
    )
    notes.append(
        (
            "fig05_parasitic.png",
            "Fig. 5 (influence factors δPx, δPy, δLp and γ)",
            "γ from the corrected formula atan(sin α sin β / (cos α + cos β)); the paper prints (sin β + cos α).",
        )
    )
    written.append(
        _contours(
            out / "fig06_length_change.png",
            axis,
            rows,
            (6, 7, 8),
            ("ΔL1 (mm)", "ΔL2 (mm)", "ΔL3 (mm)"),
            "Fig. 6: leg length change over α, β ∈ ±20°",
        )
    )
    notes.append(
        ("fig06_length_change.png", "Fig. 6 (length changes)", "Legs at azimuth -90°, 30°, 150° (the paper's λ_i is garbled).")
    )

    # Fig. 7 and 14: leg lengths along the trajectories
    t = np.linspace(0.0, 4.0 * math.pi, 401)
    circle_range = (0.0, 0.0)
    for name, circle, fig_no in (("fig07_legs_circle", True, "7"), ("fig14_legs_alpha", False, "14")):
        q2, _, _ = _trajectory(t, circle)
        legs = np.array([kin.legs(float(a), float(b)) for a, b in q2])
        if circle:
            circle_range = (float(legs.min()), float(legs.max()))
        written.append(
            _write_csv(
                out / f"{name}.csv",
                ["t_s", "alpha_deg", "beta_deg", "L1_mm", "L2_mm", "L3_mm"],
                [[float(ti), math.degrees(a), math.degrees(b), *L] for ti, (a, b), L in zip(t, q2, legs)],
            )
        )
        written.append(
            _leg_lines(
                out / f"{name}.png",
                t,
                {"L": legs, "dL": legs - kin.home_leg_mm},
                {"L": "length (mm)", "dL": "length change (mm)"},
                f"Fig. {fig_no}: α = (π/9)·sin t, β = {'(π/9)·cos t' if circle else '0'}",
                {"L": (lim.stroke_min_mm, lim.stroke_max_mm)},
            )
        )
    notes.append(
        (
            "fig07_legs_circle.png",
            "Fig. 7 (leg lengths on the circle)",
            f"Dash-dotted lines: the configured stroke [{lim.stroke_min_mm}, {lim.stroke_max_mm}] mm; the 20° "
            f"circle needs {circle_range[0]:.1f}-{circle_range[1]:.1f} mm, so the driver clamps parts of it "
            f"to the reachable set.",
        )
    )
    notes.append(("fig14_legs_alpha.png", "Fig. 14 (length change at α = α_s, β = 0)", "Same as the paper's."))

    # Fig. 8 and 10: forward kinematics over the leg-length grid
    grid = np.linspace(310.0, 340.0, 31)
    fk_rows = []
    guess = None
    for L3 in (310.0, 325.0, 340.0):
        for L1 in grid:
            for L2 in grid:
                try:
                    sol = kin.forward((float(L1), float(L2), L3), guess)
                except ForwardKinematicsError:
                    continue
                guess = sol.leg_angles_rad
                p = sol.pose
                ja = kin.joint_angles(p)
                fk_rows.append(
                    [
                        L1,
                        L2,
                        L3,
                        math.degrees(p.alpha_rad),
                        math.degrees(p.beta_rad),
                        math.degrees(p.gamma_rad),
                        *p.p_mm,
                        *ja.revolute_deg,
                        *ja.spherical_deg,
                        sol.residual_mm,
                    ]
                )
    fk_header = [
        "L1_mm",
        "L2_mm",
        "L3_mm",
        "alpha_deg",
        "beta_deg",
        "gamma_deg",
        "px_mm",
        "py_mm",
        "pz_mm",
        "rev1_deg",
        "rev2_deg",
        "rev3_deg",
        "sph1_deg",
        "sph2_deg",
        "sph3_deg",
        "residual_mm",
    ]
    written.append(_write_csv(out / "fig08_10_fk_grid.csv", fk_header, fk_rows))
    arr = np.array(fk_rows)
    n = len(grid)
    fig, axes = plt.subplots(3, 4, figsize=(15, 10))
    for r, L3 in enumerate((310.0, 325.0, 340.0)):
        sub = arr[arr[:, 2] == L3]
        for c, (col, title) in enumerate(((3, "α (deg)"), (4, "β (deg)"), (5, "γ (deg)"), (8, "Pz (mm)"))):
            _fk_contour(fig, axes[r, c], grid, sub[:, col].reshape(n, n), f"{title}, L3 = {L3:.0f} mm")
    fig.suptitle("Fig. 8: pose by forward kinematics, L1, L2 ∈ [310, 340] mm", fontsize=11)
    written.append(_save(fig, out / "fig08_fk.png"))
    notes.append(
        (
            "fig08_fk.png",
            "Fig. 8 (pose from leg lengths)",
            "Solved on the assembly mode connected to home; Pz varies because the 3-RPS has one translational DOF.",
        )
    )
    sub = arr[arr[:, 2] == 325.0]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for leg in range(3):
        for r, (base, name) in enumerate(((9, "revolute θr"), (12, "spherical θt"))):
            _fk_contour(fig, axes[r, leg], grid, sub[:, base + leg].reshape(n, n), f"{name} leg {leg + 1} (deg), L3 = 325 mm")
    fig.suptitle("Fig. 10: joint angles by forward kinematics", fontsize=11)
    written.append(_save(fig, out / "fig10_joint_angles_fk.png"))
    notes.append(
        (
            "fig10_joint_angles_fk.png",
            "Fig. 10 (joint angles over the FK grid)",
            "θr: leg against the base plane (82.875° at home); θt: leg against the platform normal (7.125° at home). "
            "The paper's reference vectors in (13), (14) are garbled; the CSV holds all three L3 values.",
        )
    )

    # Fig. 11: joint angles along α = (π/9) sin(πt/36), β = (π/9) cos(πt/36)
    t11 = np.linspace(0.0, 72.0, 289)
    q11, _, _ = _trajectory(t11, True, rate=math.pi / 36.0)
    ja11 = [kin.joint_angles(kin.inverse(float(a), float(b))) for a, b in q11]
    rev = np.array([j.revolute_deg for j in ja11])
    sph = np.array([j.spherical_deg for j in ja11])
    home_j = kin.joint_angles(kin.home)
    written.append(
        _write_csv(
            out / "fig11_joint_angles.csv",
            ["t_s", "rev1_deg", "rev2_deg", "rev3_deg", "sph1_deg", "sph2_deg", "sph3_deg"],
            [[float(ti), *r, *s] for ti, r, s in zip(t11, rev, sph)],
        )
    )
    written.append(
        _leg_lines(
            out / "fig11_joint_angles.png",
            t11,
            {"rev": rev, "drev": rev - home_j.revolute_deg[0], "sph": sph, "dsph": sph - home_j.spherical_deg[0]},
            {"rev": "θr (deg)", "drev": "Δθr (deg)", "sph": "θt (deg)", "dsph": "Δθt (deg)"},
            "Fig. 11: joint angles along α = (π/9)·sin(πt/36), β = (π/9)·cos(πt/36)",
            {"rev": (lim.revolute_min_deg, lim.revolute_max_deg), "sph": (0.0, lim.spherical_max_deg)},
        )
    )
    notes.append(
        (
            "fig11_joint_angles.png",
            "Fig. 11 (joint angles and their change on the circle)",
            "Dash-dotted lines: configured joint limits.",
        )
    )

    # Fig. 15-18, 20, 25: driving forces along α = (π/9) sin t, β = 0
    tf = np.linspace(0.0, 4.0 * math.pi, 161)
    q2, qd2, qdd2 = _trajectory(tf, False)
    h_m = kin.h_mm * 1e-3

    def forces(loads: Loads, speed: float | None) -> np.ndarray:
        return np.array(
            [
                dyn.actuator_forces(np.array([*q, h_m]), np.array([*qd, 0.0]), np.array([*qdd, 0.0]), loads, speed)
                for q, qd, qdd in zip(q2, qd2, qdd2)
            ]
        )

    cases = (
        ("fig15_forces_thrust", "15", Loads(thrust=True, weight=False, buoyancy=False, duct=False), 0.0, "thrust only"),
        ("fig16_forces_weights", "16", Loads(thrust=True, weight=True, buoyancy=False, duct=False), 0.0, "thrust and weights"),
        (
            "fig18_forces_buoyancy",
            "18",
            Loads(thrust=True, weight=True, buoyancy=True, duct=False),
            0.0,
            "thrust, weights and buoyancy",
        ),
        ("fig25_forces_all", "25", Loads(), 2.5, "all loads with the duct at 2.5 m/s"),
    )
    for name, fig_no, loads, speed, label in cases:
        F = forces(loads, speed)
        written.append(
            _write_csv(
                out / f"{name}.csv",
                ["t_s", "alpha_deg", "F1_n", "F2_n", "F3_n"],
                [[float(ti), math.degrees(q[0]), *f] for ti, q, f in zip(tf, q2, F)],
            )
        )
        written.append(
            _leg_lines(
                out / f"{name}.png",
                tf,
                {"F": F},
                {"F": "driving force (N)"},
                f"Fig. {fig_no}: driving forces at α = (π/9)·sin t, β = 0, {label} (inverse dynamics)",
            )
        )
    notes.append(
        (
            "fig15_forces_thrust.png",
            "Fig. 15 (thrust only)",
            f"Inverse dynamics with platform and leg inertia, the thrust ({cfg.platform.thrust_n:g} N) alone, "
            "pushing the platform "
            + ("towards" if cfg.platform.thrust_sign < 0 else "away from")
            + " the base (platform.thrust_sign).",
        )
    )
    notes.append(("fig16_forces_weights.png", "Fig. 16 (with the weights)", "Leg weight at cg_fraction of the leg."))
    notes.append(
        (
            "fig18_forces_buoyancy.png",
            "Fig. 18 (with buoyancy)",
            f"Actuator buoyancy mode '{cfg.actuator.buoyancy_mode}'; platform buoyancy at cb_mm along the normal.",
        )
    )
    notes.append(
        (
            "fig25_forces_all.png",
            "Fig. 25 (all loads, with the duct)",
            "The paper's Fig. 25 comes from its closed-loop Simscape model; this is the inverse-dynamics counterpart "
            "(the closed loop: fig25_forces_closed_loop.png).",
        )
    )

    legs = np.array([kin.legs(float(a), float(b)) for a, b in q2])
    buoy = np.array([[actuator_buoyancy(_displacement(cfg), L * 1e-3)[0] for L in row] for row in legs])
    written.append(
        _write_csv(
            out / "fig17_actuator_buoyancy.csv", ["t_s", "B1_n", "B2_n", "B3_n"], [[float(ti), *b] for ti, b in zip(tf, buoy)]
        )
    )
    written.append(
        _leg_lines(
            out / "fig17_actuator_buoyancy.png",
            tf,
            {"B": buoy},
            {"B": "buoyancy (N)"},
            "Fig. 17: actuator buoyancy from the displaced volume, α = (π/9)·sin t, β = 0",
        )
    )
    notes.append(
        (
            "fig17_actuator_buoyancy.png",
            "Fig. 17 (buoyancy of the actuators)",
            f"Computed from d_r, d_t, l_r and the leg length in water of {cfg.environment.water_density_kg_m3} kg/m³: "
            f"about {buoy.mean():.2f} N; the paper rounds to 4.7 N, which the default 'fixed' mode uses.",
        )
    )

    duct_rows = []
    for ti, q in zip(tf, q2):
        st = dyn.state(np.array([*q, h_m]))
        d = dyn.duct_loads(st, 2.5)
        duct_rows.append(
            [
                float(ti),
                math.degrees(q[0]),
                d.aoa_deg,
                d.lift_n,
                d.drag_n,
                d.moment_nm,
                *d.force_n,
                *(d.moment_vec_nm + np.cross((cfg.duct.center_of_pressure_mm * 1e-3) * st.normal, d.force_n)),
            ]
        )
    written.append(
        _write_csv(
            out / "fig20_duct_loads.csv",
            ["t_s", "alpha_deg", "aoa_deg", "lift_n", "drag_n", "moment_nm", "Fx_n", "Fy_n", "Fz_n", "Mx_nm", "My_nm", "Mz_nm"],
            duct_rows,
        )
    )
    dr = np.array(duct_rows)
    fig, axes = plt.subplots(2, 1, figsize=(7, 6))
    for k, lbl in zip(range(6, 9), ("Fx", "Fy", "Fz")):
        axes[0].plot(dr[:, 0], dr[:, k], label=lbl)
    for k, lbl in zip(range(9, 12), ("Mx", "My", "Mz")):
        axes[1].plot(dr[:, 0], dr[:, k], label=lbl)
    axes[0].set_ylabel("duct force (N)")
    axes[1].set_ylabel("duct moment about P (N·m)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title("Fig. 20: duct force and moment at α = (π/9)·sin t, β = 0, flow 2.5 m/s", fontsize=10)
    written.append(_save(fig, out / "fig20_duct_loads.png"))
    notes.append(
        (
            "fig20_duct_loads.png",
            "Fig. 20 (duct force and moment)",
            "From the configured coefficient tables (illustrative: the paper prints no CFD numbers).",
        )
    )

    ws = Workspace(kin, lim)
    written.append(plot_workspace(ws, out / "workspace.png"))
    notes.append(
        (
            "workspace.png",
            "Section 3.3 (workspace)",
            "The reachable tilt set: stroke, joint-angle limits and the tilt cone; not a circle.",
        )
    )

    summaries = _closed_loop(cfg, out, written, notes) if closed_loop else ()

    index = out / "index.md"
    lines = [
        "# tvc analyze: the paper's analyses",
        "",
        f"Configuration: {cfg.source}",
        "",
        "| file | answers | what differs from the paper |",
        "|---|---|---|",
    ]
    lines += [f"| {f} | {what} | {diff} |" for f, what, diff in notes]
    lines += [
        "",
        "Every PNG has a CSV beside it with the numbers (`fig05_06_tilt_grid.csv` serves Fig. 5 and 6, "
        "`fig08_10_fk_grid.csv` Fig. 8 and 10).",
    ]
    index.write_text("\n".join(lines) + "\n")
    written.append(index)
    return Analysis(written, summaries)


def _displacement(cfg: Config) -> Config:
    return replace(cfg, actuator=replace(cfg.actuator, buoyancy_mode="displacement"))
