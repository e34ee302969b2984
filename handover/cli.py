"""What every subcommand of `handover` shares: one way to fail on bad input,
checked flag values, the scenario flags (--scenario_file, --scenario_name,
--scenario_text, --seed, --duration) and the scenario they name, an output
folder checked before anything runs, and Ctrl-C that stops a run at its next
step so that its outputs are saved.

Bad input (an `InputError`, a bad flag) ends a command with one line on
stderr, `handover <command>: error: ...`, and exit status 2, before any
output folder is created and before anything is simulated (`__main__.main`
prints it; `--debug` or HANDOVER_DEBUG=1 shows the traceback). Ctrl-C ends a
command with status 130.
"""

import argparse
import dataclasses
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path

from handover.config import InputError, validate_tree

EXIT_INPUT_ERROR = 2  # argparse's status for a usage error
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell's convention

DEBUG_ENV = "HANDOVER_DEBUG"


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line on stderr (the
    program, the message, where help is) and exit status 2."""

    def error(self, message):
        self.exit(EXIT_INPUT_ERROR, f"{self.prog}: error: {' '.join(message.split())} "
                                    f"(see {self.prog} --help)\n")


def int_at_least(low: int):
    """An argparse `type`: an integer >= `low`, or a message naming the value."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is invalid: expected an integer "
                                             f">= {low}")
        return value
    parse.__name__ = f"integer >= {low}"
    return parse


def positive_seconds(text: str) -> float:
    """An argparse `type`: a finite duration > 0 s."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (0.0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"{value} is invalid: expected a duration > 0 s")
    return value


def port_number(text: str) -> int:
    """An argparse `type`: a TCP port, 1 … 65535."""
    value = int_at_least(1)(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"{value} is invalid: expected a port <= 65535")
    return value


def add_scenario_arguments(parser: argparse.ArgumentParser, *, seed: bool = True,
                           duration_help: str = "simulated seconds (default: the "
                                                "scenario's)"):
    """--scenario_file, --scenario_name, --scenario_text, --duration and (if
    `seed`) --seed, read by `load_scenario_from_args`."""
    parser.add_argument("--scenario_file", default="diagrams/paper.yaml",
                        help="YAML file of scenarios (default: %(default)s)")
    parser.add_argument("--scenario_name", default=None,
                        help="the scenario in the file (default: the file's first)")
    parser.add_argument("--scenario_text", default=None,
                        help="YAML overriding fields of the scenario, e.g. "
                             "'{estimation: {human: ground_truth}}'")
    if seed:
        parser.add_argument("--seed", type=int_at_least(0), default=None,
                            help="the random seed (an integer >= 0)")
    parser.add_argument("--duration", type=positive_seconds, default=None,
                        help=duration_help)


def load_scenario_from_args(args):
    """The scenario the flags of `add_scenario_arguments` name, and its name:
    (Scenario, str).

    Raises:
        InputError: the file, the name, the text or a flag is bad (naming it).
    """
    # Imported here: `handover --help` imports this module, and need not load
    # the simulation's modules.
    from handover.sim.scenarios import LoadScenario, scenario_names
    name = args.scenario_name or scenario_names(args.scenario_file)[0]
    scenario = LoadScenario(filename=args.scenario_file, scenario_name=name)
    if args.scenario_text:
        scenario = LoadScenario(data=args.scenario_text, defaults=scenario,
                                source="--scenario_text")
    flags = {}
    if getattr(args, "seed", None) is not None:
        flags["random_seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        flags["duration"] = args.duration
    if flags:
        scenario = dataclasses.replace(scenario, **flags)
        try:
            validate_tree(scenario)
        except InputError as e:
            raise e.with_source(f"{args.scenario_file}, {name!r} with "
                                f"{', '.join(flags)} from the command line")
    return scenario, name


def check_output_folder(path: str | Path, flag: str = "--out") -> Path:
    """Checks that `path` is, or can be made, a folder we can write in, and
    creates nothing: a command calls it before anything runs, so bad input
    leaves no folder behind.

    Raises:
        InputError: naming `flag`, the path, and why not.
    """
    path = Path(path)

    def fail(why: str):
        return InputError(f"{flag} {str(path)!r}: {why}")

    existing = path
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise fail(f"{existing} is a file, not a folder" if existing != path
                   else "is a file, not a folder")
    try:  # the real test: a file made and removed where the outputs would go
        fd, probe = tempfile.mkstemp(prefix=".handover_probe_", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise fail(f"cannot write in {existing} ({e.strerror})") from None
    return path


class StopRequest:
    """Ctrl-C (SIGINT) asks the run to end after the current step, so its
    outputs are saved; a second Ctrl-C aborts at once (KeyboardInterrupt).

    A context manager: the handler is installed on entry (main thread only:
    Python delivers signals there) and the previous one restored on exit.

    Args:
        what: the message printed at the first Ctrl-C, after "stopping: ".
    """

    def __init__(self, what: str = "saving the replay and the log (Ctrl-C again to "
                                   "abort without saving)"):
        self.requested = False
        self._what = what
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False

    def request(self):
        """What the first Ctrl-C does (also for a caller that stops the run)."""
        if not self.requested:
            self.requested = True
            sys.stderr.write(f"\nstopping: {self._what}\n")
            sys.stderr.flush()

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.request()


def debug_requested(args) -> bool:
    """Whether input errors should show their traceback (--debug, HANDOVER_DEBUG)."""
    return bool(getattr(args, "debug", False)) or os.environ.get(DEBUG_ENV, "") not in (
        "", "0")


BLAS_THREADS_ENV = "HANDOVER_BLAS_THREADS"


def limit_blas_threads() -> None:
    """Limits numpy's BLAS to one thread (or to $HANDOVER_BLAS_THREADS; 0
    leaves BLAS alone) for this process; the commands call it first.

    Every matrix here is small (the RTI's condensed QP is 80 x 80), so BLAS
    threads only contend with the simulator, the renderer and each other: on
    2 cores with a second job running, the RTI step took 41 ms with
    OpenBLAS's 2 threads and 14 ms with one. A library import does not
    change a process-wide setting: scripts that simulate call this
    themselves (the tutorials and the test suite do).
    """
    limit = int(os.environ.get(BLAS_THREADS_ENV, "1"))
    if limit > 0:
        import numpy  # noqa: F401  (loads its BLAS, which the limit then finds)
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=limit, user_api="blas")
