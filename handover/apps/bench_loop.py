"""Benchmark: where a simulated second of the whole closed loop goes.

    handover bench loop [--scenario_file diagrams/paper.yaml] [--duration 5] [--scenario_text ...]
                        [--repeat 1]

Builds the scenario's Diagram (no Meshcat), simulates `--duration` seconds as
`handover run` does, and charges the CPU time of each Python callback to the
part of Fig. 2 its system belongs to: the camera's render (the time spent
evaluating the frame the ArUco estimator reads, on every thread of the
process, as Mesa may render on several), the ArUco detection and the trunk
estimate (in the perception worker too, which times them for the bench:
`worker.PROFILE_ENV`), the `PerceptionPipeline`'s requests and, with
`camera.pipeline: worker`, the rest of the worker process's CPU time, the
NMPC, the plant, the robot's sensors and estimator, the person's filter, the
task (planner, supervisor, transfer), the person (walker, input, visual),
the run's monitor; what is left of the process's CPU time is Drake's own C++
(integrator, event dispatch, scene graph, log sinks). Time is exclusive: a
callback's nested callbacks of another part count for that part.

Prints a table of core-seconds per simulated second (and the share of the
whole), each process's sum (the main process, the perception worker), the
render engine, the share of the frames' pixels the camera
rendered (`RoiCamera`'s regions; 100 % for the full-frame `RgbdSensor`: a
figure that does not depend on the machine's load) and how the pipeline's
frames split those pixels by the robot's distance to the person, the wall time and the
real-time factor, and ends with one line of JSON. With `--repeat N`, the
loop runs N times and every figure is the median of the runs (the JSON's
"runs" lists each run's totals): on a shared machine one run's figures are
10-20 % off the next's.

The timers cost what they measure: each wrapped callback reads two clocks
twice (several µs; with the true person, ~11,000 callbacks a simulated
second make the loop take ~60 % more CPU). So each run is followed by the same
loop without them (`measure_plain`), whose CPU time, per-process split and
real-time factor are what `handover run` would take: the table's last line
and the JSON's "uninstrumented" (and `--uninstrumented_only` runs only
that). The numbers depend on the machine and its load; this is not a test.

Before each run, the host is probed as `handover bench machine` does
(`host_probe`, ~2 s): how fast it runs Python alone, and how much more CPU
time the same work takes beside a busy second process. On this project's
virtual machines both drift from one minute to the next (alone 7.5-16 M
iterations per CPU-second, beside busy 0.9-1.9x in one day), and the
loop's core-seconds drift with them. The probe is the host at the run's
start, which a minute's run may outlast: it dates a figure, it does not
correct it. It is printed with each run and is the JSON's "host" (each
run's in "runs"); `--no_host_probe` leaves it out.
"""

import argparse
import bisect
import copy
import functools
import inspect
import json
import math
import os
import statistics
import sys
import time

from handover import cli
from handover.perception.worker import PROFILE_ENV
from handover.utils import process_cpu_seconds


class PartTimer:
    """Exclusive CPU time per part: a stack of the callbacks running, each
    charged its own time, less the time of the nested callbacks it called.

    Thread CPU time for every part but those named in `all_threads`, whose
    callees run on other threads too (the renderer's; OpenCV's detector
    spreads over its own threads, ~35 % more CPU than on one): those are
    charged the process's CPU time. Both clocks are read at every call, so
    a nested callback is taken off its caller in the caller's own clock.
    """

    def __init__(self, all_threads=("render", "detect")):
        self.totals: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._all_threads = set(all_threads)
        self._stack: list[list] = []  # [part, thread0, process0, children (thread, process)]
        self._originals: list[tuple] = []  # (owner, name, value) to restore

    def wrap(self, part: str, function):
        all_threads = part in self._all_threads

        @functools.wraps(function)
        def timed(*args, **kwargs):
            self._stack.append([part, time.thread_time(), process_cpu_seconds(children=False), 0.0, 0.0])
            try:
                return function(*args, **kwargs)
            finally:
                _, thread0, process0, child_thread, child_process = self._stack.pop()
                thread, process = time.thread_time() - thread0, process_cpu_seconds(children=False) - process0
                own = process - child_process if all_threads else thread - child_thread
                self.totals[part] = self.totals.get(part, 0.0) + own
                self.calls[part] = self.calls.get(part, 0) + 1
                if self._stack:
                    self._stack[-1][3] += thread
                    self._stack[-1][4] += process
        return timed

    def instrument(self, part: str, owner, names=None) -> None:
        """Wraps the functions of `owner` (a class or a module) in place: its
        own methods, or those `names`; `restore` undoes it."""
        for name, value in list(vars(owner).items()):
            if names is not None and name not in names:
                continue
            if names is None and (name.startswith("__") or not inspect.isfunction(value)):
                continue
            self._originals.append((owner, name, value))
            setattr(owner, name, self.wrap(part, value))

    def restore(self) -> None:
        """Puts back every function `instrument` wrapped."""
        for owner, name, value in reversed(self._originals):
            setattr(owner, name, value)
        self._originals.clear()


class PixelCounter:
    """The pixels the cropping cameras render, against the full frames':
    `RoiCamera`'s (through `roi_camera.region_render_camera`, once per frame)
    and the `PerceptionPipeline`'s (what its replica renders of each frame's
    request, `pipeline.visible_region`, wherever it is measured; a frame with
    nothing in view counts with none)."""

    #: The bins of the robot's estimated planar distance to the person (m) in
    #: which `by_distance` sums the rendered pixels: the close frames of the
    #: handover render the most.
    DISTANCE_EDGES_M = (1.0, 1.5, 2.5)

    def __init__(self):
        self.rendered = 0
        self.frames = 0
        self._full = 0
        self._by_bin = [0] * (len(self.DISTANCE_EDGES_M) + 1)
        self._originals = []

    def _count(self, camera, region, distance_m=None):
        pixels = int(region[2]) * int(region[3])
        self.rendered += pixels
        self.frames += 1
        self._full += camera.width * camera.height
        if distance_m is not None and math.isfinite(distance_m):
            self._by_bin[bisect.bisect_left(self.DISTANCE_EDGES_M, distance_m)] += pixels

    def install(self) -> None:
        from handover.perception import pipeline, roi_camera

        original = roi_camera.region_render_camera

        @functools.wraps(original)
        def counted(camera, renderer, offset, region):
            self._count(camera, region)
            return original(camera, renderer, offset, region)

        make_request = pipeline.PerceptionPipeline._make_request

        hulls = {}  # the scene's hull points, per pipeline

        @functools.wraps(make_request)
        def counted_request(system, context):
            request = make_request(system, context)
            layout, spec = system.layout, system.setup.spec
            if system not in hulls:
                hulls[system] = spec.hulls()
            rendered = pipeline.visible_region(
                hulls[system], spec.camera_frame, system._region_camera(),
                request[layout.poses].reshape(-1, 12), system.setup.X_BS,
                request[layout.region])
            x_r = request[layout.x_r]
            x_h = system.GetInputPort("x_h").Eval(context)
            self._count(system._camera, (0, 0, 0, 0) if rendered is None else rendered,
                        math.hypot(x_r[0] - x_h[0], x_r[1] - x_h[1]))
            return request

        self._originals = [(roi_camera, "region_render_camera", original),
                           (pipeline.PerceptionPipeline, "_make_request", make_request)]
        roi_camera.region_render_camera = counted
        pipeline.PerceptionPipeline._make_request = counted_request

    def restore(self) -> None:
        for owner, name, value in self._originals:
            setattr(owner, name, value)
        self._originals = []

    def fraction(self) -> float | None:
        """Rendered over full-frame pixels; None: no cropped frame."""
        return self.rendered / self._full if self._full else None

    def by_distance(self) -> dict[str, float]:
        """The share of the rendered pixels in each distance bin (the
        perception pipeline's frames; empty without them), e.g. {"<1.0 m": …}."""
        total = sum(self._by_bin)
        if total == 0:
            return {}
        e = self.DISTANCE_EDGES_M
        names = ([f"<{e[0]} m"] + [f"{a}-{b} m" for a, b in zip(e[:-1], e[1:])]
                 + [f">{e[-1]} m"])
        return {name: round(count / total, 3) for name, count in zip(names, self._by_bin)}


def instrument_perception(timer: PartTimer) -> None:
    """Wraps the camera's render, the detection and the estimate, wherever
    the frames are measured (this process, or the perception worker)."""
    from handover.perception import aruco, pipeline
    from handover.perception.marker_fit import MarkerTrunkEstimator

    timer.instrument("render", aruco.ArucoHumanEstimator, ["_frame"])
    timer.instrument("render", pipeline.SceneReplica, ["render"])
    timer.instrument("estimate", pipeline.FrameMeasurer, ["measure"])
    timer.instrument("detect", MarkerTrunkEstimator, ["detect"])
    timer.instrument("detect", aruco, ["rgba_to_gray"])
    timer.instrument("detect", pipeline, ["region_to_gray"])
    timer.instrument("estimate", MarkerTrunkEstimator, ["estimate_from_detections"])


def worker_part_timer() -> PartTimer:
    """The perception worker's `PartTimer` (`worker.PROFILE_ENV`)."""
    timer = PartTimer()
    instrument_perception(timer)
    return timer


def instrument(timer: PartTimer) -> None:
    """Wraps the callbacks of every Python system of the Diagram, by part."""
    from handover.apps import run
    from handover.control.nmpc import Nmpc
    from handover.human.live_input import LiveHumanInput
    from handover.human.script import ScriptedHumanInput
    from handover.human.transfer import ObjectTransfer
    from handover.human.visual import HumanBodyPositions
    from handover.human.walker import HumanWalker
    from handover.perception import aruco, pipeline
    from handover.perception.human_filter import HumanFilter
    from handover.robot.estimator import RobotEstimator
    from handover.robot.plant import GtmrPlant
    from handover.robot.sensors import RobotSensors
    from handover.task.planner import Planner
    from handover.task.supervisor import PhaseSupervisor

    instrument_perception(timer)
    timer.instrument("camera requests", pipeline.PerceptionPipeline)
    timer.instrument("estimate", aruco.ArucoHumanEstimator,
                           ["_measure", "_discrete_update", "_unrestricted_update"])
    timer.instrument("nmpc", Nmpc)
    timer.instrument("plant", GtmrPlant)
    timer.instrument("robot sensors + estimator", RobotSensors)
    timer.instrument("robot sensors + estimator", RobotEstimator)
    timer.instrument("person's filter", HumanFilter)
    for cls in (Planner, PhaseSupervisor, ObjectTransfer):
        timer.instrument("task", cls)
    for cls in (HumanWalker, ScriptedHumanInput, LiveHumanInput, HumanBodyPositions):
        timer.instrument("person", cls)
    timer.instrument("monitor", run._Progress, ["__call__"])


PARTS = ("render", "detect", "estimate", "camera requests", "perception worker", "nmpc",
         "nmpc worker",
         "plant", "robot sensors + estimator", "person's filter", "task", "person", "monitor")
#: The parts a perception worker process spends (`camera.pipeline: worker`).
WORKER_PARTS = ("render", "detect", "estimate", "perception worker")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    cli.add_scenario_arguments(parser, duration_help="simulated seconds (default: 5)")
    parser.add_argument("--repeat", type=cli.int_at_least(1), default=1,
                        help="runs of the loop, each from the start; the table and the "
                             "JSON give their medians (default: %(default)s). A shared "
                             "machine's speed drifts by 10-20 %% from one minute to the next")
    parser.add_argument("--uninstrumented_only", action="store_true",
                        help="run only the loop without the timers (its CPU time, "
                             "processes and real-time factor; no table of parts)")
    parser.add_argument("--no_host_probe", action="store_true",
                        help="do not probe the host's speed before each run (~2 s each; "
                             "`handover bench machine`)")


def measure(scenario) -> dict:
    """One run of `scenario`'s loop, instrumented: the figures `main` prints
    (the keys of its JSON line, and "calls_per_sim_s" by part)."""
    from handover.apps.run import build_session, simulate

    timer = PartTimer()
    instrument(timer)
    pixels = PixelCounter()
    pixels.install()
    session = None
    os.environ[PROFILE_ENV] = "handover.apps.bench_loop:worker_part_timer"
    try:
        session = build_session(scenario, meshcat=None, progress=False)
        pipeline = session.handover.perception()
        session.handover.start_workers()  # their start-up is not the loop's
        nmpc = session.handover.system("nmpc")
        nmpc_worker0 = nmpc.cpu_seconds()
        # The parts first: their reply carries the worker's CPU time, so the
        # parts are within the worker's total.
        parts0 = pipeline.worker_parts() if pipeline is not None else None
        worker0 = pipeline.cpu_seconds() if pipeline is not None else 0.0
        wall, cpu = simulate(session, scenario.duration)  # the workers' CPU included
        timer.totals["nmpc worker"] = nmpc.cpu_seconds() - nmpc_worker0
        in_nmpc_worker = nmpc.solver_process == "worker"
        if pipeline is not None:
            parts = pipeline.worker_parts()
            worker = pipeline.cpu_seconds() - worker0
            if parts is not None and parts0 is not None:
                # The worker's frames by part; its row keeps the rest (the
                # pipe, unpickling, its loop).
                for part, seconds in parts[0].items():
                    seconds -= parts0[0].get(part, 0.0)
                    timer.totals[part] = timer.totals.get(part, 0.0) + seconds
                    timer.calls[part] = (timer.calls.get(part, 0) + parts[1].get(part, 0)
                                         - parts0[1].get(part, 0))
                    worker -= seconds
            timer.totals["perception worker"] = max(worker, 0.0)
        sim_time = session.simulator.get_context().get_time()
        engine = session.handover.render_engine
        waited_s, waits = pipeline.waited() if pipeline is not None else (0.0, 0)
        in_worker = (pipeline is not None and pipeline.enabled
                     and pipeline.measurer_kind == "worker")
    finally:
        os.environ.pop(PROFILE_ENV, None)
        timer.restore()
        pixels.restore()
        if session is not None:
            session.handover.close()
    per = {part: timer.totals.get(part, 0.0) / sim_time for part in PARTS}
    per["Drake's C++ and the rest"] = max(cpu / sim_time - sum(per.values()), 0.0)
    total = cpu / sim_time
    share = pixels.fraction()
    share = 1.0 if share is None else share  # the full-frame RgbdSensor
    # Each process's share: the slower one bounds the real-time factor.
    worker_total = sum(per[part] for part in WORKER_PARTS) if in_worker else 0.0
    processes = {"main": round(total - worker_total - per["nmpc worker"], 4)}
    if in_worker:
        processes["perception_worker"] = round(worker_total, 4)
    if in_nmpc_worker:
        processes["nmpc_worker"] = round(per["nmpc worker"], 4)
    return {"sim_time_s": sim_time, "wall_time_s": wall, "cpu_s_per_sim_s": total,
            "real_time_factor": sim_time / wall, "process_cpu_s_per_sim_s": processes,
            "render_engine": engine, "rendered_pixel_fraction": share,
            "rendered_pixels_by_distance": pixels.by_distance(),
            "worker_wait_s_per_sim_s": waited_s / sim_time, "worker_waits": waits,
            "frames": pixels.frames, "parts_cpu_s_per_sim_s": per,
            "calls_per_sim_s": {part: timer.calls[part] / sim_time for part in timer.calls}}


def measure_plain(scenario) -> dict:
    """One run of `scenario`'s loop without the timers: its CPU time (the
    workers' included), each process's share and the real-time factor, as
    `handover run --no_meshcat` spends them."""
    from handover.apps.run import build_session, simulate

    session = build_session(scenario, meshcat=None, progress=False)
    try:
        pipeline = session.handover.perception()
        nmpc = session.handover.system("nmpc")
        session.handover.start_workers()  # their start-up is not the loop's
        worker0 = pipeline.cpu_seconds() if pipeline is not None else 0.0
        nmpc0 = nmpc.cpu_seconds()
        wall, cpu = simulate(session, scenario.duration)
        worker = (pipeline.cpu_seconds() - worker0) if pipeline is not None else 0.0
        nmpc_worker = nmpc.cpu_seconds() - nmpc0
        sim_time = session.simulator.get_context().get_time()
    finally:
        session.handover.close()
    processes = {"main": round((cpu - worker - nmpc_worker) / sim_time, 4)}
    if worker > 0:
        processes["perception_worker"] = round(worker / sim_time, 4)
    if nmpc_worker > 0:
        processes["nmpc_worker"] = round(nmpc_worker / sim_time, 4)
    return {"sim_time_s": sim_time, "wall_time_s": wall, "cpu_s_per_sim_s": cpu / sim_time,
            "real_time_factor": sim_time / wall, "process_cpu_s_per_sim_s": processes}


def median_of(runs: list[dict]) -> dict:
    """The runs' figures, each number the median over the runs (dicts of
    numbers key by key); the rest (the engine) from the first run."""
    def med(values):
        first = values[0]
        if isinstance(first, dict):
            return {key: med([v[key] for v in values if key in v]) for key in first}
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            return statistics.median(values)
        return first
    return med(runs)


def print_table(name: str, m: dict, runs: int) -> None:
    """The table of `m` (a `measure` result, or the `median_of` several)."""
    total, per = m["cpu_s_per_sim_s"], m["parts_cpu_s_per_sim_s"]
    which = "" if runs == 1 else f" (medians of {runs} runs)"
    print(f"{name}: {m['sim_time_s']:.2f} s simulated in {m['wall_time_s']:.1f} s wall, "
          f"{total * m['sim_time_s']:.1f} CPU-s "
          f"({total * m['real_time_factor']:.2f} cores); render engine "
          f"{m['render_engine']}{which}")
    print(f"{'part':<28} {'core-s / sim-s':>14} {'share':>7} {'calls / sim-s':>14}")
    for part, value in per.items():
        calls = m["calls_per_sim_s"].get(part)
        print(f"{part:<28} {value:14.3f} {100 * value / total:6.1f}% {calls:14.0f}"
              if calls is not None else
              f"{part:<28} {value:14.3f} {100 * value / total:6.1f}%")
    print(f"{'all':<28} {total:14.3f}  real-time factor {m['real_time_factor']:.2f}")
    print(f"the camera rendered {100 * m['rendered_pixel_fraction']:.1f} % of its frames' pixels")
    by_distance = m["rendered_pixels_by_distance"]
    if by_distance:
        print("of them, by the robot's distance to the person: " + ", ".join(
            f"{name} {100 * v:.0f} %" for name, v in by_distance.items()))
    processes = m["process_cpu_s_per_sim_s"]
    if len(processes) > 1:
        others = ", ".join(f"{name.replace('_', ' ')} {value:.3f}"
                           for name, value in processes.items() if name != "main")
        print(f"main process {processes['main']:.3f}, {others} core-s per simulated s")
    if "perception_worker" in processes:
        print(f"waited for the perception worker {m['worker_wait_s_per_sim_s']:.3f} s per "
              f"simulated s ({m['worker_waits']:.0f} of {m['frames']:.0f} frames)")
    plain = m.get("uninstrumented")
    if plain is not None:
        print_plain(plain, total)


def print_plain(plain: dict, instrumented: float | None = None) -> None:
    """The line of a `measure_plain` result (the figures of a run without
    timers); `instrumented`: the timed run's total, to say what the timers add."""
    split = ", ".join(f"{name.replace('_', ' ')} {value:.3f}"
                      for name, value in plain["process_cpu_s_per_sim_s"].items())
    added = ("" if instrumented is None else
             f"; the timers add {instrumented - plain['cpu_s_per_sim_s']:.3f}")
    print(f"without the timers: {plain['cpu_s_per_sim_s']:.3f} core-s per simulated s "
          f"({split}), real-time factor {plain['real_time_factor']:.2f}{added}")


#: CPU-seconds of each of `host_probe`'s two Python measurements.
HOST_PROBE_S = 0.5


def host_probe(seconds: float = HOST_PROBE_S) -> dict:
    """The host's state now, as `handover bench machine` measures it: its
    Python speed alone [M iterations per CPU-second] and the factor on CPU
    time per unit of work beside a busy second process (1.0: independent
    cores)."""
    from handover.apps.bench_machine import contention_factor
    alone, beside = contention_factor(seconds)
    return {"python_mit_per_cpu_s": round(alone, 3),
            "cpu_time_factor_beside_busy": round(alone / beside, 3)}


def describe_host(host: dict) -> str:
    """One line of a `host_probe` result."""
    return (f"host: Python {host['python_mit_per_cpu_s']:.2f} M iterations per CPU-second "
            f"alone, {host['cpu_time_factor_beside_busy']:.2f}x the CPU time beside a "
            f"busy process")


def main(args) -> int:
    scenario, name = cli.load_scenario_from_args(args)
    if args.duration is None:
        scenario.duration = 5.0
    plain_keys = ("cpu_s_per_sim_s", "real_time_factor", "process_cpu_s_per_sim_s")
    probe = not args.no_host_probe
    if probe:
        plain_keys += ("host",)
    if args.uninstrumented_only:
        plains = []
        for _ in range(args.repeat):
            host = host_probe() if probe else None
            plains.append(measure_plain(copy.deepcopy(scenario)))
            if probe:
                plains[-1]["host"] = host
                print(describe_host(host), flush=True)
        plain = median_of(plains)
        print(f"{name}: {plain['sim_time_s']:.2f} s simulated in {plain['wall_time_s']:.1f} "
              f"s wall" + ("" if len(plains) == 1 else f" (medians of {len(plains)} runs)"))
        print_plain(plain)
        result = {"scenario": name, "sim_time_s": plain["sim_time_s"],
                  "wall_time_s": plain["wall_time_s"],
                  "uninstrumented": {key: plain[key] for key in plain_keys}}
        if len(plains) > 1:
            result["runs"] = [{key: r[key] for key in plain_keys} for r in plains]
        print(json.dumps(result))
        return 0
    runs = []
    for i in range(args.repeat):
        host = host_probe() if probe else None
        runs.append(measure(copy.deepcopy(scenario)))
        # The same loop without the timers, right after (the machine's speed drifts).
        runs[-1]["uninstrumented"] = measure_plain(copy.deepcopy(scenario))
        if probe:
            runs[-1]["host"] = runs[-1]["uninstrumented"]["host"] = host
        if args.repeat > 1:
            r = runs[-1]
            print(f"run {i + 1} of {args.repeat}: {r['cpu_s_per_sim_s']:.3f} core-s per "
                  f"simulated s, real-time factor {r['real_time_factor']:.3f}; without the "
                  f"timers {r['uninstrumented']['cpu_s_per_sim_s']:.3f}, "
                  f"{r['uninstrumented']['real_time_factor']:.3f}"
                  + (f"; {describe_host(host)}" if probe else ""), flush=True)
    m = median_of(runs)
    print_table(name, m, len(runs))
    if probe:
        print(describe_host(m["host"]) + ("" if len(runs) == 1 else " (medians)"))
    keys = ("sim_time_s", "wall_time_s", "cpu_s_per_sim_s", "real_time_factor",
            "process_cpu_s_per_sim_s", "render_engine", "rendered_pixel_fraction",
            "rendered_pixels_by_distance", "worker_wait_s_per_sim_s") + (
                ("host",) if probe else ())
    result = {"scenario": name, **{key: m[key] for key in keys},
              "parts_cpu_s_per_sim_s": {k: round(v, 4)
                                        for k, v in m["parts_cpu_s_per_sim_s"].items()},
              "uninstrumented": {key: m["uninstrumented"][key] for key in plain_keys}}
    if len(runs) > 1:
        result["runs"] = [{**{key: r[key] for key in plain_keys},
                           "uninstrumented": {key: r["uninstrumented"][key]
                                              for key in plain_keys}} for r in runs]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    cli.limit_blas_threads()
    parser = argparse.ArgumentParser(prog="python -m handover.apps.bench_loop",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
