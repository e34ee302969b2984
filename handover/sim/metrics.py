"""What a run achieved: series derived from `log.npz`, and `metrics.json`.

Everything here is computed from the logged time series, with the same
functions the NMPC optimizes (ocp_terms, human_arm, human_ergonomics), so a
metric means what the controller's term means. No Drake system lives here.
"""

import dataclasses

import numpy as np

from handover import frames
from handover.frames import YM_P
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.control import ocp_terms
from handover.robot.model import P_WB, Q_WB, GtmrParams, gamma_slice, state_size
from handover.robot.rotors import rotor_rate_bounds

from handover.phases import Phase
from handover.rotations import quat_conjugate, quat_multiply, wrap_angle, yaw_rotation


@dataclasses.dataclass(frozen=True)
class RunConstants:
    """The constants a log is read with (from the scenario)."""

    params: GtmrParams
    alpha_h: float  # horizontal FoV [rad]
    alpha_v: float  # vertical FoV [rad]
    receiving: human_arm.ReceivingArm
    guard_distance: float  # d_g [m]
    ergonomics: human_ergonomics.ErgonomicsConfig
    # The OCP's hard margins (`NmpcConfig`): d_hr ≥ d_g + guard_margin,
    # d_ho ≥ d_ref + handover_margin, FoV half-angles α/2 − fov_margin.
    guard_margin: float = 0.0
    handover_margin: float = 0.0
    fov_margin: float = 0.0


def derived_series(log: dict, ctx: RunConstants) -> dict:
    """Adds the series a reader wants but the Diagram does not carry.

    From the TRUE states: `c_beta` (cβ, III-D), `in_fov` (1 where (19) holds),
    `d_hr` (the planar distance of (11) [m]), `d_camera` (|S_p_Ht|, the
    camera's distance to the trunk [m]), `p_HsO` (the object in the
    receiving shoulder frame [m]) and `tau_h` (the receiving arm's joint
    torques to hold the object there, (15) [N m]); `gamma` (the rotor forces
    [N]), `p_WO` (the object [m]) and `p_W_reference` (node 0 of the
    planner's reference put in W with the person's ESTIMATED pose, as the
    NMPC sees it [m]).
    """
    x = np.concatenate([log["x_r_true"], log["x_h_true"]], axis=1)
    p = ctx.params
    p_SHt, _ = frames.trunk_in_camera(x, p.p_BS, p.R_BS)
    _, _, c_beta = ocp_terms.visibility_output(x, p.p_BS, p.R_BS)
    g, _ = ocp_terms.fov_constraints(p_SHt, ctx.alpha_h, ctx.alpha_v)
    d2, _ = ocp_terms.planar_distance_squared(x)
    p_HsO, _ = frames.object_in_shoulder(x, p.p_BO, ctx.receiving.p_HtHs, frames.R_HtHs)
    tau, _ = human_ergonomics.torques_at_object(p_HsO, p.object_mass, ctx.receiving.arm,
                                                ctx.ergonomics)
    out = dict(log)
    if "reference" in log:
        p_ref = log["reference"][:, YM_P]
        x_h_est = log["x_h_est"]
        out["p_W_reference"] = frames.trunk_to_world(x_h_est, p_ref)
    out.update(
        c_beta=c_beta, in_fov=np.all(g >= 0.0, axis=1).astype(float), d_hr=np.sqrt(d2),
        d_camera=np.linalg.norm(p_SHt, axis=1),
        p_HsO=p_HsO, tau_h=tau, gamma=log["x_r_true"][:, gamma_slice(p.n)],
        p_WO=log["object_pose"][:, :3])
    return out


# A person not measured for longer than this is "unseen" (6 frames at 60 Hz) [s].
UNSEEN_AFTER_S = 0.1
# The phases in which the robot is close, in front of the person.
NEAR_PHASES = (Phase.REACH, Phase.WAIT, Phase.TRANSFER)


def unseen_fraction_near(log: dict) -> float | None:
    """The fraction of REACH, WAIT and TRANSFER during which the camera had
    not measured the person for more than `UNSEEN_AFTER_S` (the filter's
    `time_since_measurement`); None if the run never got near."""
    if "human_filter_status" not in log or "phase" not in log:
        return None
    near = np.isin(log["phase"][:, 0], [float(p) for p in NEAR_PHASES])
    if not near.any():
        return None
    return float(np.mean(log["human_filter_status"][near, 1] > UNSEEN_AFTER_S))


def approach_path_rmse(log: dict) -> float | None:
    """How faithfully the robot flew the path planned relative to the person
    (IV-C, Fig. 4: without prediction "the motion of the AR reflects with less
    fidelity the original planned path") [m].

    The root mean square, over APPROACH, of the distance between Ht_p_B of
    eq. (7), from the TRUE states, and node 0 of the planner's reference (the
    path's point for now, in F_Ht). None if the run has no APPROACH sample or
    no reference.
    """
    if "reference" not in log or "phase" not in log:
        return None
    approach = log["phase"][:, 0] == float(Phase.APPROACH)
    if not approach.any():
        return None
    x = np.concatenate([log["x_r_true"], log["x_h_true"]], axis=1)[approach]
    p_HtB, _, _, _ = frames.trunk_relative_pose(x)
    return _rmse(p_HtB - log["reference"][approach][:, YM_P])


#: A jump of the reference's position from one log sample to the next that
#: only a new plan makes [m]: a plan moves its point at most at the cruise
#: speed (~5 mm a 10 ms sample), and a replan starts at the robot, more than
#: `PlannerConfig.replan_distance` (1 m) from the old point.
REPLAN_JUMP_M = 0.25


def approach_replans(log: dict) -> int | None:
    """How often APPROACH planned its path again because the robot fell too
    far behind it (`task.planner.Planner`'s replanning, `replan_distance`):
    the other face of `approach_path_rmse`, which each replan resets. Counted
    from the reference: jumps of its position by more than `REPLAN_JUMP_M`
    between consecutive APPROACH samples. None without a reference."""
    if "reference" not in log or "phase" not in log:
        return None
    approach = log["phase"][:, 0] == float(Phase.APPROACH)
    both = approach[1:] & approach[:-1]
    step = np.linalg.norm(np.diff(log["reference"][:, YM_P], axis=0), axis=1)
    return int(np.count_nonzero(both & (step > REPLAN_JUMP_M)))


#: Edges of the bins of the camera's distance to the trunk for the person's
#: estimate error (Fig. 5) [m].
DISTANCE_BIN_EDGES_M = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0)


def estimate_error_by_distance(log: dict, edges=DISTANCE_BIN_EDGES_M) -> dict:
    """Fig. 5 against the distance: the person's estimate (the filter's x_h,
    what the NMPC reads) against the truth, binned by the true distance from
    the camera to the trunk (`d_camera` of `derived_series`), over the
    samples at which the camera measures the person (the filter's last
    measurement at most `UNSEEN_AFTER_S` old: a coasting filter's error says
    nothing of the markers' detection). The paper: far away the markers are
    harder to detect precisely, and the estimate is worse.

    Returns:
        {"edges_m": the bin edges, "count": samples per bin,
        "position_rmse_m", "yaw_rmse_deg": per bin, None where a bin is
        empty}; the lists are flat, so a campaign's table gets a column per
        bin, and bins pool exactly (count x rmse² is each bin's sum of squares).
    """
    edges = np.asarray(edges, dtype=float)
    if "human_filter_status" in log:
        status = log["human_filter_status"]
        seen = (status[:, 0] > 0.5) & (status[:, 1] <= UNSEEN_AFTER_S)
    else:
        seen = np.ones(len(log["t"]), dtype=bool)
    d = log["d_camera"][seen]
    e_p = log["x_h_est"][seen, :3] - log["x_h_true"][seen, :3]
    e_psi = wrap_angle(log["x_h_est"][seen, 3] - log["x_h_true"][seen, 3])
    which = np.digitize(d, edges) - 1  # bin i holds edges[i] <= d < edges[i + 1]
    count, rmse_p, rmse_psi = [], [], []
    for i in range(len(edges) - 1):
        rows = which == i
        count.append(int(rows.sum()))
        rmse_p.append(_rmse(e_p[rows]) if rows.any() else None)
        rmse_psi.append(float(np.degrees(_rmse(e_psi[rows]))) if rows.any() else None)
    return {"edges_m": edges.tolist(), "count": count, "position_rmse_m": rmse_p,
            "yaw_rmse_deg": rmse_psi}


@dataclasses.dataclass(frozen=True)
class TorqueOptimum:
    """The least Σ|τ_h| the OCP's constraints allow (`constrained_torque_optimum`)."""

    sum_abs_tau_Nm: float
    p_HsO: np.ndarray  # the tool there, in the receiving shoulder frame [m]
    yaw_WB: float  # a yaw of the level robot that puts it there [rad]


def constrained_torque_optimum(x_h: np.ndarray, ctx: RunConstants, resolution: float = 0.005,
                               yaw_steps: int = 72) -> TorqueOptimum | None:
    """Fig. 6 against the right reference: the smallest Σ|τ_h| (15) over the
    tool positions the OCP lets the robot reach for the person at x_h, and
    where. The arm at rest is not one of them.

    Candidates: the points of the arm plane (z_Hs = 0, where the hand takes
    the tool) on a `resolution` grid, in the front workspace with (23g)
    (c_ho ≥ (a1 − a2)²) and the domain of (18) (d_ho ≥ d_ref +
    handover_margin). A candidate is allowed if a level robot at some yaw of
    `yaw_steps` (its tool at the candidate, so its body at p_WO − R_z p_BO)
    keeps the guard's domain (d_hr ≥ d_g + guard_margin, (11)) and sees the
    trunk inside the OCP's FoV ((19), half-angles α/2 − fov_margin). The
    torques are `human_ergonomics.torques_at_object`'s, as for the achieved
    torque (`derived_series`). Level: a hovering multi-rotor holds its tool
    still only level (a tilted-rotor one could tilt; not searched).

    Returns:
        The optimum (the least Σ|τ_h| among the allowed candidates), or None
        if no candidate is allowed.
    """
    p = ctx.params
    arm, erg = ctx.receiving.arm, ctx.ergonomics
    x_min = erg.d_ref + ctx.handover_margin
    r_in, r_out = human_arm.workspace_radii(arm)
    xs = np.arange(max(x_min, 0.0), r_out + 0.5 * resolution, resolution)
    ys = np.arange(-r_out, r_out + 0.5 * resolution, resolution)
    if len(xs) == 0:
        return None
    P = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    P = P[human_arm.in_front_workspace(P, arm)
          & (P[:, 0] ** 2 + P[:, 1] ** 2 >= human_ergonomics.c_ho_lower_bound(arm))]
    if len(P) == 0:
        return None
    p_HsO = np.column_stack([P, np.zeros(len(P))])
    total = np.abs(human_ergonomics.torques_at_object(p_HsO, p.object_mass, arm,
                                                      erg).value).sum(axis=-1)
    order = np.argsort(total, kind="stable")
    yaws = 2.0 * np.pi * np.arange(yaw_steps) / yaw_steps
    q_WB = np.column_stack([np.cos(yaws / 2), np.zeros((yaw_steps, 2)), np.sin(yaws / 2)])
    R_WB = yaw_rotation(yaws)
    x_h = np.asarray(x_h, dtype=float)
    half_h = ctx.alpha_h - 2 * ctx.fov_margin
    half_v = ctx.alpha_v - 2 * ctx.fov_margin
    d_min = ctx.guard_distance + ctx.guard_margin
    nx_r = state_size(p.n)
    for start in range(0, len(order), 256):  # the cheapest first, a block at a time
        block = order[start:start + 256]
        p_HtO = ctx.receiving.trunk_from_shoulder(p_HsO[block])
        p_WO = frames.trunk_to_world(x_h, p_HtO)  # (b, 3)
        p_WB = p_WO[:, None, :] - np.einsum("yij,j->yi", R_WB, p.p_BO)[None, :, :]
        x = np.zeros(p_WB.shape[:2] + (nx_r + 4,))
        x[..., P_WB] = p_WB
        x[..., Q_WB] = q_WB
        x[..., nx_r:] = x_h
        d2, _ = ocp_terms.planar_distance_squared(x)
        p_SHt, _ = frames.trunk_in_camera(x, p.p_BS, p.R_BS)
        g, _ = ocp_terms.fov_constraints(p_SHt, half_h, half_v)
        ok = (d2 >= d_min ** 2) & np.all(g >= 0.0, axis=-1)
        hit = np.nonzero(ok.any(axis=1))[0]
        if len(hit):
            i = hit[0]
            k = block[i]
            return TorqueOptimum(float(total[k]), p_HsO[k].copy(),
                                 float(yaws[np.argmax(ok[i])]))
    return None


def reach_time(log: dict) -> float | None:
    """When the robot first reached the person: the time of the first REACH
    sample [s]; None if it never did."""
    if "phase" not in log:
        return None
    reach = np.flatnonzero(log["phase"][:, 0] == float(Phase.REACH))
    return float(log["t"][reach[0]]) if len(reach) else None


def attitude_error(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """The angle of the rotation between two attitudes [rad], (..., 4) -> (...)."""
    dq = quat_multiply(quat_conjugate(q_a), q_b)
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., 1:], axis=-1), np.abs(dq[..., 0]))


def _rmse(e: np.ndarray) -> float:
    """Root mean square of the error norms of the finite rows of e, (T,) or (T, k)."""
    if len(e) == 0:  # a run stopped before its first sample
        return float("nan")
    rows = np.asarray(e, dtype=float).reshape(len(e), -1)
    rows = rows[np.all(np.isfinite(rows), axis=1)]
    if len(rows) == 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(rows ** 2, axis=1))))


def bound_violations(values: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                     tol: float) -> tuple[int, float]:
    """(samples with any entry outside [lower − tol, upper + tol], worst excess)."""
    excess = np.maximum(values - upper, lower - values)
    worst = float(np.nanmax(excess)) if excess.size else 0.0
    count = int(np.sum(np.any(excess > tol, axis=-1)))
    return count, max(worst, 0.0)


def compute_metrics(log: dict, ctx: RunConstants, *, wall_time: float | None = None) -> dict:
    """`metrics.json` of a run, from its (derived) log (the README groups its keys).

    Args:
        log: `derived_series` of the recorded arrays.
        ctx: the constants of the run.
        wall_time: seconds the run took on the wall clock.
    """
    t = log["t"]
    p = ctx.params
    grasped = log["grasped"][:, 0] > 0.5
    success = bool(grasped[-1]) if len(grasped) else False
    i_grasp = int(np.argmax(grasped)) if grasped.any() else None
    gamma_count, gamma_worst = bound_violations(log["gamma"], p.gamma_min, p.gamma_max,
                                                1e-6)
    u_r = log["u_r"]
    # (20b) at each sample's true thrusts.
    rate_count, rate_worst = bound_violations(u_r, *rotor_rate_bounds(log["gamma"], p), 1e-6)
    arm = ctx.receiving.arm
    tmap = human_ergonomics.torque_map(arm, p.object_mass, resolution=0.01)
    best = float(np.min(tmap.total[tmap.reachable]))
    optimum = (constrained_torque_optimum(log["x_h_true"][i_grasp], ctx)
               if i_grasp is not None else None)
    achieved = float(np.abs(log["tau_h"][i_grasp]).sum()) if i_grasp is not None else None
    x_r_t, x_r_e = log["x_r_true"], log["x_r_est"]
    tilt, rate = ocp_terms.tilt_and_rate(x_r_t)
    # The person's estimate counts from the filter's first measurement on.
    seen = (log["human_filter_status"][:, 0] > 0.5 if "human_filter_status" in log
            else np.ones(len(t), dtype=bool))
    x_h_t, x_h_e = log["x_h_true"][seen], log["x_h_est"][seen]
    sim_time = float(t[-1]) if len(t) else 0.0
    metrics = {
        "success": success,
        "handover_time_s": float(t[i_grasp]) if i_grasp is not None else None,
        "min_planar_distance_m": float(np.min(log["d_hr"])) if len(t) else None,
        "guard_distance_m": ctx.guard_distance,
        "guard_violations": int(np.sum(log["d_hr"] < ctx.guard_distance)),
        "rotor_force_violations": gamma_count,
        "rotor_force_worst_excess_N": gamma_worst,
        "rotor_rate_violations": rate_count,
        "rotor_rate_worst_excess_N_per_s": rate_worst,
        "plant_clamp_count": int(np.nanmax(log["saturation"][:, :2].sum(axis=1)))
        if "saturation" in log and len(t) else 0,
        # The flight envelope (`ocp_terms.flight_envelope`) and the floor
        # (z = 0 in W): a robot that throws itself over is not a safe one.
        "max_tilt_deg": float(np.degrees(tilt.max())) if len(t) else None,
        "max_body_rate_rad_s": float(rate.max()) if len(t) else None,
        "min_height_m": float(np.min(x_r_t[:, P_WB][:, 2])) if len(t) else None,
        "fov_fraction": float(np.mean(log["in_fov"])) if len(t) else None,
        "mean_c_beta": float(np.mean(log["c_beta"])) if len(t) else None,
        "unseen_fraction_near": unseen_fraction_near(log),
        "approach_path_rmse_m": approach_path_rmse(log),
        "approach_replans": approach_replans(log),
        "reach_time_s": reach_time(log),
        "tau_h_at_transfer_Nm": log["tau_h"][i_grasp].tolist() if i_grasp is not None
        else None,
        "sum_abs_tau_at_transfer_Nm": achieved,
        "best_sum_abs_tau_in_workspace_Nm": best,
        # The reference Fig. 6's claim is measured against: the least torque
        # the OCP's constraints allow for the person as they stood.
        "constrained_best_sum_abs_tau_Nm": optimum.sum_abs_tau_Nm if optimum else None,
        "constrained_best_p_HsO_m": optimum.p_HsO.tolist() if optimum else None,
        "tau_gap_to_constrained_Nm": achieved - optimum.sum_abs_tau_Nm
        if optimum and achieved is not None else None,
        "rmse_human_position_m": _rmse(x_h_e[:, :3] - x_h_t[:, :3]),
        "rmse_human_yaw_deg": float(np.degrees(_rmse(wrap_angle(x_h_e[:, 3] - x_h_t[:, 3])))),
        "human_error_by_distance": estimate_error_by_distance(log),
        "rmse_robot_position_m": _rmse(x_r_e[:, P_WB] - x_r_t[:, P_WB]),
        "rmse_robot_attitude_deg": float(np.degrees(_rmse(
            attitude_error(x_r_e[:, Q_WB], x_r_t[:, Q_WB])))),
        "sim_time_s": sim_time,
        "wall_time_s": wall_time,
        "real_time_factor": sim_time / wall_time if wall_time else None,
    }
    return metrics
