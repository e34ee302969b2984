"""`handover live`: the handover in real time, the person driven from the Meshcat page.

    handover live --scenario_file diagrams/paper.yaml [--scenario_name paper]
                  [--port N] [--duration S] [--out DIR]

Builds the Diagram of `handover run` with `human_input: live`: the person's
u_h comes from a gamepad on the Meshcat page, or from the page's sliders
(`human.walker.LiveHumanInput`). Meshcat is served on localhost (the URL is
printed), the simulator paces itself to real time (target rate 1.0; on a
machine too slow for that it runs as fast as it can), and the run goes on
until Ctrl-C, --duration, or the scenario's own end (`stop_when_done`,
`stop_at_phase`). Then DIR gets what `handover run` writes: replay.html (the
recording of the whole session), log.npz, metrics.json and figures/.
"""

import argparse
import dataclasses
import json
import logging
import math
from pathlib import Path

from pydrake.geometry import Meshcat, MeshcatParams

from handover import cli
from handover.apps import run as batch
from handover.sim.scenarios import Scenario

logger = logging.getLogger(__name__)

REALTIME_RATE = 1.0  # sim seconds per wall-clock second the simulator aims at


def live_scenario(scenario: Scenario, duration: float | None) -> Scenario:
    """`scenario` with the person on the page's controls, lasting `duration`
    seconds (None: until stopped), its cropped frames measured in the
    perception worker unless it says where (`camera.pipeline` other than
    "none"): live, the wall clock matters more than matching a batch run."""
    camera = scenario.camera
    if camera.crop.enabled and camera.pipeline == "none":
        camera = dataclasses.replace(camera, pipeline="worker")
    return dataclasses.replace(scenario, human_input="live", camera=camera,
                               duration=math.inf if duration is None else duration)


def start(scenario: Scenario, port: int | None = None,
          progress: bool = True) -> batch.Session:
    """Serves Meshcat on localhost (printing its URL) and builds the run of
    `scenario` paced to real time; `finish` simulates it. Between the two a
    script may set the page's controls (`session.meshcat.SetSliderValue`).

    Args:
        scenario: the run; its `human_input` should be "live" (`live_scenario`).
        port: Meshcat's port; None: the first free one from 7000.
        progress: print a progress line on stderr.
    """
    viewer = Meshcat(MeshcatParams(host="localhost", port=port))
    print(f"Meshcat: {viewer.web_url()}  (drive the person with a gamepad or the "
          f"page's sliders; Ctrl-C ends the run and saves it)", flush=True)
    session = batch.build_session(scenario, viewer, progress)
    session.simulator.set_target_realtime_rate(REALTIME_RATE)
    return session


def finish(session: batch.Session, out_dir: str | Path, stop: cli.StopRequest) -> dict:
    """Simulates a `start`ed session until `stop` is requested or its scenario
    ends, then writes its outputs to `out_dir`. Returns the metrics."""
    # Live: the page shows the run as it happens, and records it too.
    try:
        timing = batch.simulate(session, session.handover.scenario.duration, stop=stop,
                                set_transforms_while_recording=True)
        return batch.write_outputs(session, out_dir, timing, interrupted=stop.requested)
    finally:
        session.handover.close()


def live(*, scenario: Scenario, out_dir: str | Path, port: int | None = None,
         progress: bool = True) -> dict:
    """Runs `scenario` live (see the module's doc) and writes its outputs to
    `out_dir`; Ctrl-C ends it. Returns the metrics. Arguments as `start`'s."""
    # The handler first: a Ctrl-C while the Diagram builds still saves a (short) run.
    with cli.StopRequest() as stop:
        return finish(start(scenario, port, progress), out_dir, stop)


def pace_message(real_time_factor: float | None) -> str:
    """Whether the run kept pace with the wall clock, in one line."""
    if real_time_factor is None or not math.isfinite(real_time_factor):
        return "the run's pace is unknown (it did not advance)"
    if real_time_factor >= 0.95 * REALTIME_RATE:
        return f"kept pace with the wall clock (real-time factor {real_time_factor:.2f})"
    return (f"ran behind the wall clock: real-time factor {real_time_factor:.2f}, one "
            f"simulated second took {1.0 / max(real_time_factor, 1e-9):.1f} s "
            f"(where the time goes: handover bench loop)")


def add_arguments(parser: argparse.ArgumentParser):
    cli.add_scenario_arguments(parser, duration_help="simulated seconds (default: until "
                               "Ctrl-C; the scenario's duration is not used live)")
    parser.add_argument("--port", type=cli.port_number, default=None,
                        help="Meshcat's port on localhost (default: the first free one "
                             "from 7000)")
    parser.add_argument("--out", default=None,
                        help="output folder (default: out/<scenario_name>_live)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


def main(args) -> int:
    logging.basicConfig(level=logging.INFO if not args.quiet else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    duration, args.duration = args.duration, None  # None here: until Ctrl-C
    scenario, name = cli.load_scenario_from_args(args)
    out = args.out or f"out/{name}_live"
    cli.check_output_folder(out)
    metrics = live(scenario=live_scenario(scenario, duration), out_dir=out, port=args.port,
                   progress=not args.quiet)
    keys = ("success", "min_planar_distance_m", "guard_distance_m", "fov_fraction",
            "sim_time_s", "real_time_factor")
    print(json.dumps({k: metrics.get(k) for k in keys}))
    print(pace_message(metrics.get("real_time_factor")))
    print(f"wrote {out}/replay.html, log.npz, metrics.json, figures/")
    return 0
