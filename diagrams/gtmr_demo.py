"""Flies the GTMR open loop and saves a Meshcat replay (hardware_sim style).

    python diagrams/gtmr_demo.py --scenario_name gtmr_hexarotor --out out

The work is done by `handover.apps.gtmr_demo.run(scenario=...)`, the same function the
`handover demo` subcommand calls; this script is its command line.
"""

import argparse
import sys

from handover.cli import limit_blas_threads
from handover.apps.gtmr_demo import (GtmrDemoScenario, add_arguments,  # noqa: F401 (re-exported)
                                main as _main, run)


def main(argv=None) -> int:
    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return _main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
