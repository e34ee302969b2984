"""`handover bench`: the benchmarks. They print figures (medians, p95, CPU
time beside wall time) and end with a line of JSON; they are not tests, and
their numbers depend on the machine and its load.

    handover bench nmpc [--steps 200] [--ipopt_steps 200] [--qp_solver daqp|osqp|clarabel]
    handover bench perception [--frames 60] [--width 640] [--height 480] [--scene full|empty|markers]
    handover bench loop [--scenario_file F] [--scenario_name N] [--duration 5] [--scenario_text T]
                         [--repeat 1]
    handover bench machine [--seconds 1.0]
"""

import argparse
import importlib

# name -> (module, one-line help); each module has add_arguments and main.
BENCHMARKS = {
    "nmpc": ("handover.apps.bench_nmpc",
             "time per control step of the RTI and IPOPT, closed loop"),
    "perception": ("handover.apps.bench_perception",
                   "time per camera frame: render, ArUco detection, estimate"),
    "loop": ("handover.apps.bench_loop",
             "core-seconds per simulated second of each part of the closed loop"),
    "machine": ("handover.apps.bench_machine",
                "this machine's speed on the loop's kinds of work, alone and beside a "
                "busy process"),
}


def add_arguments(parser: argparse.ArgumentParser):
    sub = parser.add_subparsers(dest="benchmark", required=True)
    for name, (module, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(p)


def main(args) -> int:
    return importlib.import_module(BENCHMARKS[args.benchmark][0]).main(args) or 0
