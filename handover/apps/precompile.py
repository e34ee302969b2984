"""`handover precompile`: compiles the inner loops into numba's cache.

    handover precompile [--duration 3]

The kernels of `handover.jit` compile on their first call, ~40 CPU-s for all
of them on this project's 2-core machines, and keep their machine code in
__pycache__ beside their modules (`cache=True`). Left to the first run, that
time lands inside its simulation: a fresh clone's first `make demo` would
report about twice its CPU per simulated second. `make` runs this once after
installing, so the set-up pays it. It simulates a few seconds of the paper's
handover (camera, perception worker, NMPC, estimators: every kernel's common
call), writes nothing, and prints what it took. A kernel edited later
compiles again on its first call; running this again refreshes the cache.
"""

import argparse
import dataclasses
import json
import logging
import time

from handover import cli
from handover.utils import diagrams_dir, process_cpu_seconds

#: The scenario whose run calls the kernels (the demo's).
SCENARIO_FILE = "paper.yaml"
SCENARIO_NAME = "paper"


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--duration", type=cli.positive_seconds, default=3.0,
                        help="simulated seconds of the paper's run (default: %(default)s)")


def warm_later_kernels(session) -> None:
    """Calls the kernels that a few simulated seconds of the paper do not:
    the NMPC's terms in every phase's weights (the ergonomic ones from REACH
    on) and the run's metrics of its log."""
    import numpy as np

    from handover.control.ocp import OcpParameters
    from handover.phases import Phase
    from handover.sim.metrics import compute_metrics, derived_series

    handover = session.handover
    context = session.simulator.get_context()
    log = derived_series(handover.recorder.arrays(context), handover.constants)
    compute_metrics(log, handover.constants)
    nmpc = handover.system("nmpc")
    x0 = np.concatenate([log["x_r_est"][-1], log["x_h_est"][-1]])
    u_h = log["u_h_est"][-1]
    for ev in (nmpc.evaluator, nmpc.evaluator.without_object()):
        X, U = ev.hover_guess(x0, u_h)
        reference = log["reference"][-1].reshape(ev.N + 1, -1)
        for phase in Phase:
            ev.residuals(X, U, OcpParameters(x0, u_h, reference, phase), ev.receiving_arm(x0))


def main(args) -> int:
    from handover.apps.run import build_session, simulate
    from handover.sim.scenarios import LoadScenario

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    wall0, cpu0 = time.perf_counter(), process_cpu_seconds()
    scenario = LoadScenario(filename=diagrams_dir() / SCENARIO_FILE,
                            scenario_name=SCENARIO_NAME)
    scenario = dataclasses.replace(scenario, duration=args.duration)
    session = build_session(scenario, meshcat=None, progress=False)
    try:
        simulate(session, scenario.duration)
        warm_later_kernels(session)
    finally:
        session.handover.close()
    print(json.dumps({"precompiled": True, "sim_time_s": args.duration,
                      "wall_s": round(time.perf_counter() - wall0, 1),
                      # the perception worker's included: it has ended
                      "cpu_s": round(process_cpu_seconds() - cpu0, 1)}))
    return 0
