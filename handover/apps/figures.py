"""The paper's figures (Sec. IV), drawn from a run's log.

Each `figN_*` function takes the derived log of `metrics.derived_series` (and
what else it needs), writes one PNG and returns its path. matplotlib runs
with the Agg backend: no display is needed.
"""

import logging
import shutil
import subprocess
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover.human import arm as human_arm  # noqa: E402
from handover.human import ergonomics as human_ergonomics  # noqa: E402
from handover.phases import Phase  # noqa: E402

logger = logging.getLogger(__name__)

_PHASE_COLORS = {Phase.APPROACH: "#dbe9f6", Phase.REACH: "#fde2c8", Phase.WAIT: "#e3f1d9",
                 Phase.TRANSFER: "#f6d5e5", Phase.RETREAT: "#eeeeee",
                 Phase.SEARCH: "#fff3b0"}


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def shade_phases(ax, t: np.ndarray, phase: np.ndarray):
    """Colours the background of a time plot by phase, with a legend entry each."""
    if len(t) == 0:
        return
    phase = np.round(phase).astype(int)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(phase)) + 1])
    ends = np.concatenate([starts[1:], [len(t) - 1]])
    seen = set()
    for s, e in zip(starts, ends):
        p = Phase(phase[s])
        ax.axvspan(t[s], t[e], color=_PHASE_COLORS[p], zorder=0,
                   label=p.name.lower() if p not in seen else None)
        seen.add(p)


def fig2_diagram(diagram, folder: Path) -> Path:
    """Fig. 2: the Diagram's graph, as Graphviz text (.dot) and, when the
    `dot` program is installed, as SVG. Returns the best file written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    dot_path = folder / "fig2_diagram.dot"
    dot_path.write_text(diagram.GetGraphvizString(max_depth=1))
    if shutil.which("dot") is None:
        logger.info("Graphviz `dot` not installed: wrote %s only", dot_path)
        return dot_path
    svg_path = folder / "fig2_diagram.svg"
    subprocess.run(["dot", "-Tsvg", str(dot_path), "-o", str(svg_path)], check=True)
    return svg_path


def fig3_camera(image_rgb: np.ndarray, path: Path, title: str = "") -> Path:
    """Fig. 3: one onboard camera frame (with the detected markers drawn)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    ax.imshow(image_rgb)
    ax.set_axis_off()
    ax.set_title(title or "onboard camera")
    return _save(fig, path)


# Fig. 4's colours: the paper's runs (1) blue and (2) orange, the person red.
TOPVIEW_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")
PERSON_COLORS = ("#d62728", "#8c1c1c", "#e377c2", "#7f7f7f")


def draw_run_topview(ax, log: dict, *, label: str = "", color: str = TOPVIEW_COLORS[0],
                     reference: bool = True, person: bool = True,
                     person_color: str = PERSON_COLORS[0], person_label: str | None = None,
                     guard_distance: float | None = None):
    """Draws one run's paths in the x-y plane of W on `ax` (Fig. 4).

    The robot's true path from a square (start) to a triangle (end); if
    `reference`, node 0 of the planner's reference in W (`p_W_reference`,
    dashed light blue) during APPROACH, the phase where the motion task (22a)
    is weighed; if `person`, the person's true path from a circle (start) to
    a star (end) with their final heading; if `guard_distance` (d_g of (11)
    [m]), the guard circle round the person where the robot came closest
    (dotted, the robot's position then a cross).

    Args:
        log: the derived log of `metrics.derived_series`.
        label: the run's name in the legend ("" for a single run).
        person_label: the person's legend entry (default: "person <label>").
    """
    x_r, x_h = log["x_r_true"], log["x_h_true"]
    suffix = f" {label}".rstrip()
    if reference and "p_W_reference" in log:
        ref = log["p_W_reference"]
        ok = np.all(np.isfinite(ref), axis=1)
        if "phase" in log:
            ok &= np.round(log["phase"][:, 0]).astype(int) == int(Phase.APPROACH)
        # NaN breaks the line where the reference is not drawn.
        shown = np.where(ok[:, None], ref[:, :2], np.nan)
        ax.plot(shown[:, 0], shown[:, 1], color="#8ecae6", lw=1.2, ls="--",
                label=f"reference{suffix} (node 0)")
    ax.plot(x_r[:, 0], x_r[:, 1], color=color, lw=1.8, label=f"robot{suffix}")
    ax.plot(x_r[0, 0], x_r[0, 1], "s", color=color, ms=7)
    ax.plot(x_r[-1, 0], x_r[-1, 1], "^", color=color, ms=8)
    if person:
        ax.plot(x_h[:, 0], x_h[:, 1], color=person_color, lw=1.8,
                label=person_label or f"person{suffix}")
        ax.plot(x_h[0, 0], x_h[0, 1], "o", color=person_color, ms=7)
        ax.plot(x_h[-1, 0], x_h[-1, 1], "*", color=person_color, ms=11)
        psi = x_h[-1, 3]
        ax.arrow(x_h[-1, 0], x_h[-1, 1], 0.4 * np.cos(psi), 0.4 * np.sin(psi),
                 color=person_color, width=0.01, head_width=0.08)
    if guard_distance is not None and len(x_r):
        d = np.hypot(x_r[:, 0] - x_h[:, 0], x_r[:, 1] - x_h[:, 1])
        k = int(np.argmin(d))
        theta = np.linspace(0.0, 2.0 * np.pi, 120)
        ax.plot(x_h[k, 0] + guard_distance * np.cos(theta),
                x_h[k, 1] + guard_distance * np.sin(theta), color=color, lw=1.0, ls=":",
                label=f"guard d_g = {guard_distance:.2f} m{suffix}, "
                      f"closest {d[k]:.2f} m")
        ax.plot(x_r[k, 0], x_r[k, 1], "x", color=color, ms=8)


def finish_topview(ax, path: Path, title: str = "") -> Path:
    """Equal axes, labels, grid and legend of a top view; saves its figure."""
    ax.set_aspect("equal")
    ax.set_xlabel("x_W [m]")
    ax.set_ylabel("y_W [m]")
    ax.set_title(title or "top view (square: start, triangle: end)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(ax.figure, path)


def fig4_topview(runs: list[tuple[dict, str]], path: Path,
                 guard_distance: float | None = None) -> Path:
    """Fig. 4: top view of the robot and person paths, one or more runs.

    Args:
        runs: (derived log, label) pairs; the first run's person and reference
            are drawn (the runs share the scripted person).
        guard_distance: d_g [m] to draw round the person, per run; None: not drawn.
    """
    fig, ax = plt.subplots(figsize=(6.5, 6.0))
    for i, (log, label) in enumerate(runs):
        draw_run_topview(ax, log, label=label, color=TOPVIEW_COLORS[i % len(TOPVIEW_COLORS)],
                         reference=(i == 0), person=(i == 0),
                         guard_distance=guard_distance)
    return finish_topview(ax, path)


def fig5_human_estimate(log: dict, path: Path) -> Path:
    """Fig. 5: the estimated (solid) and true (dashed) person position and yaw."""
    t = log["t"]
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True)
    names = ["x_Ht [m]", "y_Ht [m]", "ψ_Ht [deg]"]
    for k, ax in enumerate(axes):
        scale = np.degrees(1.0) if k == 2 else 1.0
        idx = 3 if k == 2 else k
        shade_phases(ax, t, log["phase"][:, 0])
        ax.plot(t, scale * log["x_h_true"][:, idx], "k--", lw=1.2, label="true")
        ax.plot(t, scale * log["x_h_est"][:, idx], color="#1f77b4", lw=1.4,
                label="estimated")
        ax.set_ylabel(names[k])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("the person seen through the onboard camera")
    return _save(fig, path)


def fig6_torque_map(log: dict, body: human_arm.HumanBodyConfig, object_mass: float,
                    path: Path, phases=(Phase.REACH, Phase.WAIT, Phase.TRANSFER),
                    optimum=None) -> Path:
    """Fig. 6: the object's path over Σ|τ_h| in the receiving arm's plane.

    The colour map is `human_ergonomics.torque_map` (the torques of (15) at each
    point, the workspace's outside shown projected); the path is the object's
    (x_Hs, y_Hs) during the given phases: the last stretch of them from the
    square to the triangle, earlier ones (a REACH left for APPROACH) dashed.
    `optimum`, (p_HsO [m], Σ|τ_h| [N m]) or None, is marked with a star: the
    least torque the OCP's constraints allow at the transfer
    (`metrics.constrained_torque_optimum`).
    """
    arm = body.arm()
    r = arm.reach
    tmap = human_ergonomics.torque_map(arm, object_mass, x_range=(-0.2, r + 0.4),
                                       y_range=(-r - 0.1, r + 0.1), resolution=0.01)
    fig, ax = plt.subplots(figsize=(6.5, 6.0))
    shown = np.where(tmap.reachable, tmap.total, np.nan)
    mesh = ax.pcolormesh(tmap.x, tmap.y, shown, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="Σ|τ_h| [N m]")
    theta = np.linspace(-np.pi / 2, np.pi / 2, 100)
    r_in, r_out = human_arm.workspace_radii(arm)
    for radius in (r_in, r_out):
        ax.plot(radius * np.cos(theta), radius * np.sin(theta), "w-", lw=0.8)
    in_phase = np.isin(np.round(log["phase"][:, 0]).astype(int), [int(p) for p in phases])
    # Each stretch of consecutive samples in the phases is its own line (a
    # person who walks off during REACH sends the robot back to APPROACH):
    # the last one, which ends the handover, bold from square to triangle.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], in_phase.astype(int), [0]])))
    stretches = [log["p_HsO"][a:b] for a, b in zip(edges[0::2], edges[1::2])]
    for k, p in enumerate(stretches[:-1]):
        ax.plot(p[:, 0], p[:, 1], "--", color="#ff9999", lw=1.0,
                label="earlier reach" if k == 0 else None)
    if stretches:
        p = stretches[-1]
        ax.plot(p[:, 0], p[:, 1], color="#ff4d4d", lw=1.8, label="object p_O")
        ax.plot(p[0, 0], p[0, 1], "s", color="#ff4d4d", ms=7)
        ax.plot(p[-1, 0], p[-1, 1], "^", color="#ff4d4d", ms=8)
        ax.legend(loc="upper right", fontsize=8)
    if optimum is not None:
        (x_opt, y_opt, *_), value = optimum
        ax.plot(x_opt, y_opt, "*", color="white", mec="black", ms=13,
                label=f"constrained optimum, {value:.1f} N m")
        ax.legend(loc="upper right", fontsize=8)
    ax.plot(0, 0, "wo", ms=6)
    ax.set_aspect("equal")
    ax.set_xlim(tmap.x[0], tmap.x[-1])
    ax.set_ylim(tmap.y[0], tmap.y[-1])
    ax.set_xlabel("x_Hs [m] (forward)")
    ax.set_ylabel("y_Hs [m] (up)")
    ax.set_title("object over the arm's joint-torque map")
    return _save(fig, path)


def fig7_visibility(log: dict, path: Path) -> Path:
    """Fig. 7: cβ over time (1: the trunk on the optical axis), by phase."""
    t = log["t"]
    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    shade_phases(ax, t, log["phase"][:, 0])
    ax.plot(t, log["c_beta"], color="#1f77b4", lw=1.5, label="cβ")
    ax.set_ylim(min(0.5, float(np.nanmin(log["c_beta"])) - 0.02) if len(t) else 0.5, 1.01)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("cβ")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8, ncol=4)
    ax.set_title("visibility of the trunk")
    return _save(fig, path)
