"""The `handover` command (also `python -m handover`).

Each subcommand lives in its own module exposing `add_arguments(parser)` and
`main(args) -> int`; it is imported only when it is run, so `handover --help`
stays fast and one broken subcommand cannot break the others.
"""

import argparse
import importlib
import sys

# name -> (module, one-line help)
SUBCOMMANDS = {
    "demo": ("handover.gtmr_demo", "the GTMR plant alone, open loop (tutorial 01; Sec. II-A)"),
    "run": ("handover.run", "one handover from a scenario file: replay, log, metrics, figures"),
    "campaign": ("handover.campaign",
                 "many randomized handovers in parallel (local pool or Ray), with a report"),
    "compare": ("handover.compare",
                "two runs' top views overlaid (Fig. 4) and their key metrics side by side"),
    "live": ("handover.live",
             "the handover in real time, the person driven from the Meshcat page; "
             "saves the replay on Ctrl-C"),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="handover", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    name = next((a for a in (sys.argv[1:] if argv is None else argv)
                 if a in SUBCOMMANDS), None)
    for command, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(command, help=help_text)
        if command == name:
            importlib.import_module(module).add_arguments(p)
    args = parser.parse_args(argv)
    return importlib.import_module(SUBCOMMANDS[args.command][0]).main(args) or 0


if __name__ == "__main__":
    sys.exit(main())
