"""Benchmark of the NMPC: time per control step of RTI and IPOPT, closed loop.

The fixed problem (printed figures, not a timed test):
- the paper's collinear quadrotor (`models/robots/quadrotor.yaml`) with its
  0.25 kg tool, simulated by `GtmrPlant` on true states;
- the person starts at the origin facing +x_W and walks straight ahead at
  0.3 m/s (u_h = [0.3, 0, 0, 0], known to the NMPC);
- the robot starts hovering at Ht_p_B = (2.0, 0.6, −0.2) m, facing the
  person, and the motion reference (APPROACH weights) is the hover point
  Ht_p_B = (1.3, 0, −0.3) m facing the person, at every node;
- N = 20, T = 1 s, 100 Hz control, 200 control steps (2 s);
- default configuration otherwise (`NmpcConfig()`), FoV 80° x 60°.

Run as `handover bench nmpc` (or `python -m handover.apps.bench_nmpc`).
It prints median, p95 and max wall time per control step for RTI and for
IPOPT (and the process CPU time, the honest figure on a shared machine),
their iterations, the tracking error, and ends with one JSON line
{"rti_ms_median": …, "rti_ms_p95": …, "rti_ms_max": …, "ipopt_ms_median": …,
"steps": …}. The first (cold-start) step is reported apart, not in the figures.
"""

import os

# One BLAS thread: these matrices are small (at most 400 x 80), and on a
# loaded 2-core machine a multi-threaded BLAS doubles the time per step
# (measured). Effective only when set before numpy is first imported, which
# is the case for `python -m handover.apps.bench_nmpc` and `handover bench nmpc`.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink  # noqa: E402

from handover import frames  # noqa: E402
from handover import cli  # noqa: E402
from handover.control import nmpc  # noqa: E402
from handover.control.weights import NmpcConfig  # noqa: E402
from handover.robot.model import hover_state  # noqa: E402
from handover.robot.plant import GtmrPlant  # noqa: E402
from handover.human.walker import HumanWalker# noqa: E402
from handover.task.motion_plan import motion_reference  # noqa: E402
from handover.phases import Phase  # noqa: E402
from handover.robot.config import load_robot  # noqa: E402

ALPHA_H = np.radians(80.0)  # rad, the benchmark camera's FoV
ALPHA_V = np.radians(60.0)
SHOULDER_HEIGHT = 1.43  # m
START_P_HTB = np.array([2.0, 0.6, -0.2])  # m, in F_Ht
TARGET_P_HTB = np.array([1.3, 0.0, -0.3])  # m, in F_Ht
U_H = np.array([0.3, 0.0, 0.0, 0.0])  # m/s, rad/s


def run_closed_loop(solver: str, steps: int, config: NmpcConfig | None = None) -> dict:
    """Runs the benchmark problem with `solver` ("rti" or "ipopt") for `steps`
    control steps; returns the logs (stats, relative position, time)."""
    params = load_robot("quadrotor").params()
    cfg = config or NmpcConfig()
    cfg.solver = solver
    N = cfg.horizon_steps
    b = DiagramBuilder()
    plant = b.AddNamedSystem("gtmr", GtmrPlant(params))
    x_h0 = np.array([0.0, 0.0, SHOULDER_HEIGHT, 0.0])
    human = b.AddNamedSystem("human", HumanWalker(x_h0))
    b.Connect(b.AddSystem(ConstantVectorSource(U_H)).get_output_port(),
              human.GetInputPort("u_h"))
    controller = b.AddNamedSystem("nmpc", nmpc.Nmpc(params, cfg, alpha_h=ALPHA_H,
                                                    alpha_v=ALPHA_V, side="right"))
    p_ref = np.tile(TARGET_P_HTB, (N + 1, 1))
    reference = motion_reference(p_ref, np.zeros_like(p_ref)).reshape(-1)
    b.Connect(b.AddSystem(ConstantVectorSource(reference)).get_output_port(),
              controller.GetInputPort("reference"))
    b.Connect(b.AddSystem(ConstantVectorSource([float(Phase.APPROACH)])).get_output_port(),
              controller.GetInputPort("phase"))
    b.Connect(plant.GetOutputPort("state"), controller.GetInputPort("x_r"))
    b.Connect(human.GetOutputPort("state"), controller.GetInputPort("x_h"))
    b.Connect(human.GetOutputPort("velocity"), controller.GetInputPort("u_h"))
    b.Connect(controller.GetOutputPort("u_r"), plant.GetInputPort("u_r"))
    dt = cfg.control_period
    sinks = {}
    for name, port in [("x_r", plant.GetOutputPort("state")),
                       ("x_h", human.GetOutputPort("state")),
                       ("stats", controller.GetOutputPort("solve_stats"))]:
        sinks[name] = b.AddSystem(VectorLogSink(port.size(), publish_period=dt))
        b.Connect(port, sinks[name].get_input_port())
    diagram = b.Build()
    simulator = Simulator(diagram)
    ctx = simulator.get_mutable_context()
    p_WB = x_h0[:3] + START_P_HTB
    yaw = np.arctan2(-START_P_HTB[1], -START_P_HTB[0])
    plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(
        hover_state(params, p_WB=p_WB, yaw=yaw))
    wall = time.perf_counter()
    # The log at t = k dt holds the update of (k−1) dt (the sinks publish at
    # the start of the step, before that step's discrete update), so sample
    # 0 is the initial state and samples 1..steps are the updates 0..steps−1.
    simulator.AdvanceTo(steps * dt + 0.5 * dt)
    wall = time.perf_counter() - wall
    logs = {k: s.FindLog(ctx).data().T for k, s in sinks.items()}
    x = np.concatenate([logs["x_r"], logs["x_h"]], axis=1)
    return {"stats": logs["stats"], "p_HtB": frames.trunk_relative_pose(x)[0],
            "t": sinks["x_r"].FindLog(ctx).sample_times(), "wall": wall}


def summarize(name: str, log: dict) -> dict:
    """Figures of one run (the cold-start step excluded from the timing)."""
    col = nmpc.SOLVE_STATS.index
    stats = log["stats"][1:]  # the updates 0..steps−1 (see run_closed_loop)
    times = stats[1:, col("solve_time")] * 1e3
    cpu = stats[1:, col("cpu_time")] * 1e3
    iters = stats[1:, col("iterations")]
    err = np.linalg.norm(log["p_HtB"] - TARGET_P_HTB, axis=1)
    last = log["t"] >= log["t"][-1] - 0.5
    out = {
        "steps": int(len(stats)),
        "ms_median": float(np.median(times)), "ms_p95": float(np.percentile(times, 95)),
        "ms_max": float(np.max(times)), "cpu_ms_median": float(np.median(cpu)),
        "cpu_ms_p95": float(np.percentile(cpu, 95)), "cold_start_ms": float(stats[0, col("solve_time")] * 1e3),
        "iterations_median": float(np.median(iters)), "iterations_max": float(np.max(iters)),
        "failures": int(np.sum(stats[:, col("success")] < 0.5)),
        "relaxed": int(np.sum(stats[:, col("status")] == nmpc.STATUS_RELAXED)),
        "tracking_error_start_m": float(err[0]), "tracking_error_final_m": float(err[-1]),
        "tracking_error_rms_last_0.5s_m": float(np.sqrt(np.mean(err[last] ** 2))),
        "wall_s": log["wall"],
    }
    print(f"{name}: {out['steps']} steps, per step median {out['ms_median']:.2f} ms, "
          f"p95 {out['ms_p95']:.2f} ms, max {out['ms_max']:.2f} ms "
          f"(CPU median {out['cpu_ms_median']:.2f} ms, p95 {out['cpu_ms_p95']:.2f} ms; "
          f"cold start {out['cold_start_ms']:.1f} ms); iterations median "
          f"{out['iterations_median']:.0f}, max {out['iterations_max']:.0f}; failures "
          f"{out['failures']}, relaxed {out['relaxed']}; tracking error "
          f"{out['tracking_error_start_m']:.3f} m -> {out['tracking_error_final_m']:.3f} m "
          f"(RMS last 0.5 s {out['tracking_error_rms_last_0.5s_m']:.3f} m); "
          f"wall {out['wall_s']:.1f} s", flush=True)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # At least 2 steps: the first, a cold start, is not timed with the rest.
    parser.add_argument("--steps", type=cli.int_at_least(2), default=200,
                        help="control steps of the RTI run (default 200)")
    parser.add_argument("--ipopt_steps", type=_zero_or_at_least_2, default=200,
                        help="control steps of the IPOPT run (default 200; 0 skips it)")
    parser.add_argument("--qp_solver", choices=("daqp", "osqp", "clarabel"), default=None,
                        help="the RTI's QP solver (default: NmpcConfig's)")
    parser.add_argument("--qp_tolerance", type=float, default=None,
                        help="the RTI's QP tolerance (default: NmpcConfig's)")
    parser.add_argument("--rti_preparation", choices=("at_update", "ahead"), default=None,
                        help="the RTI's preparation (default: NmpcConfig's); with "
                             "'ahead' (in this process) the step's wall time is the "
                             "feedback's, its CPU time the preparation's and the "
                             "feedback's")


def _zero_or_at_least_2(text: str) -> int:
    """An argparse `type`: 0 (skip the run) or an integer >= 2."""
    value = cli.int_at_least(0)(text)
    if value == 1:
        raise argparse.ArgumentTypeError("1 is invalid: expected 0 (no IPOPT run) or an "
                                         "integer >= 2 (the first step is a cold start)")
    return value


def main(args) -> int:
    def config():
        cfg = NmpcConfig()
        if args.qp_solver is not None:
            cfg.qp_solver = args.qp_solver
        if args.qp_tolerance is not None:
            cfg.qp_tolerance = args.qp_tolerance
        cfg.validate()
        return cfg

    cfg = config()
    if args.rti_preparation is not None:
        cfg.rti_preparation = args.rti_preparation
        cfg.validate()
    print(__doc__.split("\n\n")[1], flush=True)
    # The Nmpc here solves in this process ("auto" places it so).
    split = cfg.placed(free_core=False).rti_preparation == "ahead"
    rti = summarize("RTI split" if split else "RTI",
                    run_closed_loop("rti", args.steps, cfg))
    ipopt = None
    if args.ipopt_steps > 0:
        ipopt = summarize("IPOPT", run_closed_loop("ipopt", args.ipopt_steps, config()))
    print(json.dumps({"rti_ms_median": rti["ms_median"], "rti_ms_p95": rti["ms_p95"],
                      "rti_ms_max": rti["ms_max"],
                      "ipopt_ms_median": None if ipopt is None else ipopt["ms_median"],
                      "steps": rti["steps"]}))
    return 0


if __name__ == "__main__":
    from handover.cli import limit_blas_threads

    limit_blas_threads()
    parser = argparse.ArgumentParser(prog="python -m handover.apps.bench_nmpc",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
