"""The `handover` command (also `python -m handover`).

Each subcommand lives in its own module exposing `add_arguments(parser)` and
`main(args) -> int`; it is imported only when it is run, so `handover --help`
stays fast and one broken subcommand cannot break the others.

Bad input (handover.config.InputError) ends any subcommand with one line,
`handover <command>: error: ...`, and exit status 2; `--debug` (or
HANDOVER_DEBUG=1) shows its traceback. Ctrl-C ends it with status 130 (`run`
and `live` save first: handover.cli.StopRequest). Any other exception is a
bug and shows its traceback.
"""

import importlib
import sys

from handover.cli import (EXIT_INPUT_ERROR, EXIT_INTERRUPTED, ArgumentParser,
                          debug_requested, limit_blas_threads)
from handover.config import InputError

# name -> (module, one-line help)
SUBCOMMANDS = {
    "demo": ("handover.apps.gtmr_demo", "the GTMR plant alone, open loop (tutorial 01; Sec. II-A)"),
    "run": ("handover.apps.run", "one handover from a scenario file: replay, log, metrics, figures"),
    "campaign": ("handover.apps.campaign.cli",
                 "many randomized handovers in parallel (local pool or Ray), with a report"),
    "compare": ("handover.apps.compare",
                "two runs' top views overlaid (Fig. 4) and their key metrics side by side"),
    "live": ("handover.apps.live",
             "the handover in real time, the person driven from the Meshcat page; "
             "saves the replay on Ctrl-C"),
    "precompile": ("handover.apps.precompile",
                   "compiles the inner loops into their cache (make runs it once after "
                   "installing)"),
    "bench": ("handover.apps.bench",
              "the benchmarks (nmpc, perception, loop, machine): figures printed, not tests"),
}


def main(argv=None) -> int:
    limit_blas_threads()
    parser = ArgumentParser(prog="handover", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    name = next((a for a in (sys.argv[1:] if argv is None else argv)
                 if a in SUBCOMMANDS), None)
    for command, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(command, help=help_text)
        if command == name:
            importlib.import_module(module).add_arguments(p)
            p.add_argument("--debug", action="store_true",
                           help="show the traceback of an input error (also: "
                                "HANDOVER_DEBUG=1)")
    args = parser.parse_args(argv)
    prog = f"handover {args.command}"
    try:
        return importlib.import_module(SUBCOMMANDS[args.command][0]).main(args) or 0
    except InputError as e:
        if debug_requested(args):
            raise
        sys.stdout.flush()
        print(f"{prog}: error: {e.one_line()}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        sys.stdout.flush()
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
