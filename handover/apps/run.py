"""`handover run`: one handover from a scenario file, with replay, log, metrics, figures.

    handover run --scenario_file diagrams/paper.yaml [--scenario_name paper]
                 [--seed N] [--duration S] --out DIR

writes DIR/replay.html (the Meshcat recording, offline), DIR/log.npz (the
time series, README), DIR/metrics.json and DIR/figures/.
"""

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import EventStatus

from handover import cli
from handover.apps import figures
from handover.sim.diagram import (HandoverDiagram, MakeHandoverDiagram, SetInitialStates,
                                  run_constants)
from handover.sim.metrics import compute_metrics, derived_series
from handover.perception.marker_fit import MarkerTrunkEstimator
from handover.phases import Phase
from handover.sim.scenarios import Scenario
from handover.utils import atomic_write_text, atomic_writer, process_cpu_seconds

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser):
    cli.add_scenario_arguments(parser)
    parser.add_argument("--out", default=None,
                        help="output folder (default: out/<scenario_name>)")
    parser.add_argument("--no_meshcat", action="store_true",
                        help="no replay.html (faster)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


class _Progress:
    """Prints sim time, real-time factor and phase about once a second.

    The Simulator's monitor, not a system: it reads the Context and keeps
    only what the app writes (the wall-clock pace of the progress line, the
    frame for Fig. 3); nothing in the Diagram reads it, so a cloned Context
    steps the same without it.
    """

    def __init__(self, handover: HandoverDiagram, enabled: bool):
        self._handover = handover
        self._supervisor = handover.system("supervisor")
        # Looked up once: the monitor runs at every control and camera tick.
        self._pipeline = handover.perception()
        self._measurer = (self._pipeline.get_delivered_measurement_output_port()
                          if self._pipeline is not None else
                          handover.system("aruco_estimator").get_measurement_output_port())
        self._measuring = self._measurer.get_system()
        self._enabled = enabled
        self._stop = handover.scenario.stop_when_done
        name = handover.scenario.stop_at_phase
        self._stop_phase = Phase[name] if name is not None else None
        self._t0 = time.perf_counter()
        self._last = -1.0
        self.frame = None  # the camera frame kept for Fig. 3
        self.frame_markers = -1  # the markers seen in it
        # What the monitor reads changes only at the supervisor's and the
        # camera's updates: it looks after a step that followed one of them,
        # not after every integration step.
        self._periods = (handover.scenario.nmpc.control_period,
                         1.0 / handover.scenario.camera.rate_hz)
        self._next_update = 0.0  # the first update not yet looked at

    def _updated_since_last_look(self, t: float) -> bool:
        """Whether an update of the supervisor or the camera ran before t that
        the monitor has not seen (an update at t itself runs at the start of
        the next step, and is seen after it)."""
        if t <= self._next_update + 1e-9:
            return False
        self._next_update = min(math.ceil(t / p - 1e-9) * p for p in self._periods)
        return True

    def __call__(self, root_context):
        t = root_context.get_time()
        if not self._updated_since_last_look(t):
            return EventStatus.DidNothing()
        now = time.perf_counter()
        sup_context = self._supervisor.GetMyContextFromRoot(root_context)
        state = self._supervisor.phase_state(sup_context)
        self._keep_frame(root_context, state.phase)
        if self._enabled and (now - self._last > 1.0):
            self._last = now
            rtf = t / max(now - self._t0, 1e-9)
            sys.stderr.write(f"\r  t = {t:6.2f} s   real-time factor {rtf:4.2f}   "
                             f"phase {state.phase.name:<8}")
            sys.stderr.flush()
        if self._stop and state.done:
            return EventStatus.ReachedTermination(self._supervisor, "retreat done")
        if state.phase == self._stop_phase:
            return EventStatus.ReachedTermination(self._supervisor,
                                                  f"{state.phase.name} began")
        return EventStatus.DidNothing()

    def _keep_frame(self, root_context, phase: Phase):
        """Keeps the first frame that sees the most markers (at least two) in
        APPROACH; `phase`: the supervisor's now."""
        pipeline = self._pipeline
        # The pipeline's: the frame before's, so reading it does not wait.
        m = self._measurer.Eval(self._measuring.GetMyContextFromRoot(root_context))
        n_markers = int(m[5]) if m[4] > 0.5 else 0
        if n_markers > self.frame_markers and (phase == Phase.APPROACH or self.frame is None):
            if pipeline is not None:
                rgb = pipeline.delivered_image(pipeline.GetMyContextFromRoot(root_context))
                if rgb is None:
                    return
            else:
                camera = self._handover.system("camera")
                rgb = np.asarray(camera.color_image_output_port().Eval(
                    camera.GetMyContextFromRoot(root_context)).data)[:, :, :3]
            self.frame = np.array(rgb, copy=True)
            self.frame_markers = n_markers

    def finish(self):
        if self._enabled:
            sys.stderr.write("\n")


def draw_markers(handover: HandoverDiagram, rgb: np.ndarray) -> np.ndarray:
    """The frame with the markers OpenCV detects in it drawn (Fig. 3)."""
    scenario = handover.scenario
    pipeline = MarkerTrunkEstimator(scenario.human, scenario.camera)
    corners = pipeline.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    out = np.ascontiguousarray(rgb.copy())
    if corners:
        ids = np.array(sorted(corners), dtype=np.int32).reshape(-1, 1)
        cv2.aruco.drawDetectedMarkers(
            out, [corners[i].reshape(1, 4, 2).astype(np.float32) for i in ids[:, 0]], ids)
    return out


def nmpc_timing(log: dict) -> dict:
    """Median, p95 and max NMPC time per step [ms] and the count of samples
    after a failed update (its `failures` counter is then at least 1; the
    initial state before the first update, all zeros, is not a failure)."""
    from handover.control.nmpc import SOLVE_STATS
    stats = log["nmpc_stats"]
    t_col = SOLVE_STATS.index("solve_time")
    ok_col = SOLVE_STATS.index("success")
    failed = (stats[:, ok_col] < 0.5) & (stats[:, SOLVE_STATS.index("failures")] >= 1)
    times = stats[:, t_col]
    times = times[np.isfinite(times) & (times > 0)] * 1e3
    return {
        "nmpc_ms_median": float(np.median(times)) if len(times) else None,
        "nmpc_ms_p95": float(np.percentile(times, 95)) if len(times) else None,
        "nmpc_ms_max": float(np.max(times)) if len(times) else None,
        "nmpc_failures": int(np.sum(failed)),
    }


class Session(NamedTuple):
    """A built run, ready to simulate: what `build_session` returns."""

    handover: HandoverDiagram
    simulator: Simulator
    monitor: _Progress  # the progress line and the frame kept for Fig. 3
    meshcat: Meshcat | None  # the viewer the replay is recorded in


def build_session(scenario: Scenario, meshcat: Meshcat | None, progress: bool) -> Session:
    """The Diagram of `scenario` in a Simulator, initial states set, monitor attached.

    Args:
        scenario: the run.
        meshcat: where to draw and record the replay; None: no replay.
        progress: print a progress line on stderr.
    """
    handover = MakeHandoverDiagram(scenario, meshcat=meshcat)
    simulator = Simulator(handover.diagram)
    ResetIntegratorFromFlags(simulator, scenario.simulation.integrator,
                             scenario.simulation.max_step)
    SetInitialStates(handover, simulator.get_mutable_context())
    monitor = _Progress(handover, progress)
    simulator.set_monitor(monitor)
    return Session(handover, simulator, monitor, meshcat)


class Timing(NamedTuple):
    """What a simulation cost: wall-clock seconds, and CPU seconds of the
    process (every thread), of the child processes it waited for, and of the
    perception worker."""

    wall_s: float
    cpu_s: float


def simulate(session: Session, duration: float, *, stop: cli.StopRequest | None = None,
             set_transforms_while_recording: bool = False) -> Timing:
    """Records (if there is a viewer) and simulates to `duration`, until the
    monitor ends the run, or until `stop` is requested (at the next step).
    Returns what it cost.

    Args:
        stop: a Ctrl-C handler (`cli.StopRequest`) the run checks every step.
        set_transforms_while_recording: also draw live in the viewer (costs
            time; a batch run only needs the recording).
    """
    if stop is not None:
        progress_monitor = session.monitor

        def monitor(root_context):
            if stop.requested:
                return EventStatus.ReachedTermination(session.handover.diagram,
                                                      "stopped by Ctrl-C")
            return progress_monitor(root_context)

        session.simulator.set_monitor(monitor)
    visualizer = session.handover.meshcat_visualizer
    if visualizer is not None:
        visualizer.StartRecording(
            set_transforms_while_recording=set_transforms_while_recording)
    session.handover.start_workers()  # their start-up is not the run's

    def cpu_seconds():  # the worker processes' included
        return process_cpu_seconds() + session.handover.worker_cpu_seconds()

    wall0, cpu0 = time.perf_counter(), cpu_seconds()
    session.simulator.Initialize()
    try:
        session.simulator.AdvanceTo(duration)
    finally:
        timing = Timing(time.perf_counter() - wall0, cpu_seconds() - cpu0)
        session.monitor.finish()
    return timing


def log_metrics(log: dict, ctx, wall_time: float | None) -> dict:
    """Every metric a run's (derived) log gives: `compute_metrics` and the
    NMPC's timing; a run and `recompute_metrics` both write these."""
    metrics = compute_metrics(log, ctx, wall_time=wall_time)
    metrics.update(nmpc_timing(log))
    return metrics


def recompute_metrics(out_dir: str | Path, scenario) -> dict:
    """metrics.json of a finished run written again from its log.npz (with
    the derived series derived again) and its scenario, running nothing: a
    metric added or fixed since the run is then in it. The keys the log
    cannot give (wall time, CPU, render engine, seed, interrupted) are kept.
    Returns the metrics."""
    out_dir = Path(out_dir)
    old = json.loads((out_dir / "metrics.json").read_text())
    ctx = run_constants(scenario)
    with np.load(out_dir / "log.npz") as saved:
        log = derived_series({k: saved[k] for k in saved.files}, ctx)
    metrics = dict(old)
    metrics.update(log_metrics(log, ctx, old.get("wall_time_s")))
    atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return metrics


def write_outputs(session: Session, out_dir: str | Path, timing: Timing, *,
                  interrupted: bool = False) -> dict:
    """Writes replay.html (if recorded), log.npz, metrics.json and figures/ of
    a simulated session to `out_dir`. Returns the metrics.

    Each file is written whole or not at all (a temporary file, then renamed),
    so a run killed while writing leaves no half file that looks finished.

    Args:
        interrupted: the run was stopped before its end (Ctrl-C); metrics.json
            says so (`interrupted`, with `sim_time_s` the time reached).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    handover, monitor = session.handover, session.monitor
    scenario = handover.scenario
    if handover.meshcat_visualizer is not None:
        handover.meshcat_visualizer.StopRecording()
        handover.meshcat_visualizer.PublishRecording()
        atomic_write_text(out_dir / "replay.html", session.meshcat.StaticHtml())

    log = derived_series(handover.recorder.arrays(session.simulator.get_context()),
                         handover.constants)
    with atomic_writer(out_dir / "log.npz", "wb") as f:
        np.savez_compressed(f, **log)
    metrics = log_metrics(log, handover.constants, timing.wall_s)
    sim_time = session.simulator.get_context().get_time()
    metrics["cpu_s_per_sim_s"] = timing.cpu_s / sim_time if sim_time > 0 else None
    metrics["render_engine"] = handover.render_engine
    metrics["nmpc_solver_process"] = handover.system("nmpc").solver_process
    metrics["nmpc_rti_preparation"] = handover.system("nmpc").rti_preparation
    metrics["scenario_seed"] = scenario.random_seed
    metrics["interrupted"] = bool(interrupted)
    atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")

    fig_dir = out_dir / "figures"
    figures.fig2_diagram(handover.diagram, fig_dir)
    if len(log["t"]) == 0:
        logger.warning("the run stopped before its first logged sample: no figures of "
                       "its series in %s", fig_dir)
        return metrics
    if monitor.frame is not None:
        figures.fig3_camera(draw_markers(handover, monitor.frame), fig_dir / "fig3_camera.png",
                            f"onboard camera, {max(monitor.frame_markers, 0)} markers")
    figures.fig4_topview([(log, "")], fig_dir / "fig4_topview.png",
                         guard_distance=handover.constants.guard_distance)
    figures.fig5_human_estimate(log, fig_dir / "fig5_human_estimate.png")
    optimum = (None if metrics["constrained_best_p_HsO_m"] is None else
               (metrics["constrained_best_p_HsO_m"], metrics["constrained_best_sum_abs_tau_Nm"]))
    figures.fig6_torque_map(log, scenario.human.body, handover.params.object_mass,
                            fig_dir / "fig6_torque_map.png", optimum=optimum)
    figures.fig7_visibility(log, fig_dir / "fig7_visibility.png")
    return metrics


def run(*, scenario: Scenario, out_dir: str | Path, meshcat: bool | None = None,
        progress: bool = True, stop: cli.StopRequest | None = None) -> dict:
    """Runs one handover and writes its outputs to `out_dir`. Returns the metrics.

    Args:
        scenario: the run.
        out_dir: where replay.html, log.npz, metrics.json and figures/ go
            (made when the outputs are written).
        meshcat: record the replay (default: the scenario's `visualization.meshcat`).
        progress: print a progress line on stderr.
        stop: if given, the run ends at the step after `stop.requested` turns
            true and its outputs are written, marked `interrupted`.
    """
    use_meshcat = scenario.visualization.meshcat if meshcat is None else meshcat
    session = build_session(scenario, Meshcat() if use_meshcat else None, progress)
    try:
        timing = simulate(session, scenario.duration, stop=stop)
        interrupted = stop is not None and stop.requested
        return write_outputs(session, out_dir, timing, interrupted=interrupted)
    finally:
        session.handover.close()


SUMMARY_KEYS = ("success", "interrupted", "sim_time_s", "handover_time_s",
                "min_planar_distance_m", "guard_distance_m", "rotor_force_violations",
                "rotor_rate_violations", "fov_fraction", "real_time_factor", "nmpc_ms_median")


def main(args) -> int:
    logging.basicConfig(level=logging.INFO if not args.quiet else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    scenario, name = cli.load_scenario_from_args(args)
    out = args.out or f"out/{name}"
    cli.check_output_folder(out)
    # The handler first: a Ctrl-C while the Diagram builds still saves a (short) run.
    with cli.StopRequest() as stop:
        metrics = run(scenario=scenario, out_dir=out, meshcat=not args.no_meshcat,
                      progress=not args.quiet, stop=stop)
    print(json.dumps({k: metrics.get(k) for k in SUMMARY_KEYS}))
    replay = "replay.html, " if (Path(out) / "replay.html").exists() and not args.no_meshcat else ""
    print(f"wrote {out}/{replay}log.npz, metrics.json, figures/")
    if metrics["interrupted"]:
        print(f"interrupted at t = {metrics['sim_time_s']:.2f} s of {scenario.duration:g} s",
              file=sys.stderr)
        return cli.EXIT_INTERRUPTED
    return 0
