"""The command line's one error path and its interrupts.

Bad input: exit status 2, one line on stderr naming the field or the file,
no traceback, no output folder left behind, nothing simulated. Ctrl-C during
`handover run`: the outputs are written, marked `interrupted`, exit 130; a
second Ctrl-C aborts. (Ctrl-C in `handover campaign`: test_campaign.py.)
"""

import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from handover import cli
from handover.apps import run as batch
from handover.__main__ import main as handover_main
from handover.config import ConfigFileError, InputError
from handover.utils import atomic_write_text, atomic_writer
from interrupts import SigintAt

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "diagrams" / "paper.yaml"
CAMPAIGN = ROOT / "diagrams" / "campaign.yaml"


def run_cli(*argv) -> tuple[int, str, str]:
    """`handover ARGV` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = handover_main([str(a) for a in argv])
        except SystemExit as e:  # argparse's usage errors
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


class TestBadInput(unittest.TestCase):
    """Each class of bad input the issue lists, through the real `main`."""

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.root = Path(self.tmp.name)
        self.out = self.root / "out"

    def tearDown(self):
        self.tmp.cleanup()

    def write(self, name: str, text: str) -> Path:
        path = self.root / name
        path.write_text(text)
        return path

    def assert_input_error(self, argv, *expected: str, command: str = "run"):
        """Exit 2, one stderr line `handover <command>: error: ...` holding each
        of `expected`, no traceback, and no output folder."""
        with mock.patch.object(batch, "build_session",
                               side_effect=AssertionError("simulated bad input")):
            rc, _, err = run_cli(command, *argv, "--out", self.out)
        self.assertEqual(rc, 2, err)
        lines = err.strip().splitlines()
        self.assertEqual(len(lines), 1, err)
        self.assertTrue(lines[0].startswith(f"handover {command}: error: "), lines[0])
        self.assertNotIn("Traceback", err)
        for text in expected:
            self.assertIn(text, lines[0])
        self.assertFalse(self.out.exists(), "an output folder was left behind")
        return lines[0]

    def test_missing_scenario_file(self):
        self.assert_input_error(["--scenario_file", self.root / "nope.yaml"], "nope.yaml",
                                "no such")

    def test_yaml_syntax_names_line_and_column(self):
        bad = self.write("syntax.yaml", "paper:\n  duration: [1\n")
        line = self.assert_input_error(["--scenario_file", bad], "syntax.yaml",
                                       "YAML syntax error")
        self.assertRegex(line, r"line 3, column 1.*line 2, column 13")

    def test_unknown_key_names_its_path_and_the_valid_keys(self):
        bad = self.write("unknown.yaml", "paper:\n  robot: {name: quadrotor, masss: 1}\n")
        self.assert_input_error(["--scenario_file", bad], "robot.masss", "unknown key",
                                "object_mass")

    def test_wrong_type_names_the_field(self):
        bad = self.write("type.yaml", "paper:\n  camera: {rate_hz: three}\n")
        self.assert_input_error(["--scenario_file", bad], "camera.rate_hz", "'three'",
                                "a number")

    def test_invalid_value_names_the_field_and_what_is_valid(self):
        bad = self.write("mass.yaml", "paper:\n  robot: {name: quadrotor, object_mass: -1}\n")
        self.assert_input_error(["--scenario_file", bad], "robot.object_mass", "-1",
                                ">= 0")

    def test_one_body_of_the_person(self):
        self.assert_input_error(["--scenario_file", PAPER, "--scenario_text",
                                 "{nmpc: {body: {height_m: 1.6}}}"], "nmpc.body", "human.body")

    def test_scenario_text_is_named_as_the_source(self):
        self.assert_input_error(["--scenario_file", PAPER, "--scenario_text",
                                 "{duration: x}"], "--scenario_text", "duration")

    def test_unknown_scenario_lists_the_valid_ones(self):
        self.assert_input_error(["--scenario_file", PAPER, "--scenario_name", "no_such"],
                                "'no_such'", "'paper'", "'hexarotor'")

    def test_unknown_robot_lists_the_robots(self):
        bad = self.write("robot.yaml", "paper:\n  robot: {name: octorotor}\n")
        self.assert_input_error(["--scenario_file", bad], "robot.name", "octorotor",
                                "'quadrotor'", "'hexarotor'")

    def test_flag_values_out_of_range(self):
        self.assert_input_error(["--scenario_file", PAPER, "--duration", "0"], "--duration")
        self.assert_input_error(["--scenario_file", PAPER, "--seed", "-3"], "--seed")
        self.assert_input_error(["--scenario_file", PAPER, "--seed", "x"], "--seed")
        for flag in ("--episodes", "--workers"):
            self.assert_input_error(["--scenario_file", PAPER, flag, "0"], flag,
                                    command="campaign")
        self.assert_input_error(["--scenario_file", PAPER, "--port", "70000"], "--port",
                                command="live")

    def test_campaign_file_and_family(self):
        self.assert_input_error(["--scenario_file", PAPER, "--campaign_file",
                                 self.root / "none.yaml"], "none.yaml", command="campaign")
        bad = self.write("ranges.yaml", "campaign: {human_height_m: [1.9, 1.6]}\n")
        self.assert_input_error(["--scenario_file", PAPER, "--campaign_file", bad],
                                "human_height_m", command="campaign")
        self.assert_input_error(["--scenario_file", PAPER, "--family", "nope"], "--family",
                                "walk_into", command="campaign")
        self.assert_input_error(["--scenario_file", PAPER, "--report_only"], "--out",
                                "no campaign there", command="campaign")

    def test_an_output_folder_that_cannot_be_made(self):
        a_file = self.write("a_file", "")
        for out in (a_file / "sub", a_file):
            rc, _, err = run_cli("run", "--scenario_file", PAPER, "--out", out)
            self.assertEqual(rc, 2)
            self.assertEqual(len(err.strip().splitlines()), 1, err)
            self.assertIn("--out", err)
            self.assertIn("not a folder", err)
        with self.assertRaisesRegex(InputError, "cannot write"):
            cli.check_output_folder("/proc/no_such_folder/out")
        # A folder that can be made is not made by the check.
        self.assertEqual(cli.check_output_folder(self.out / "a" / "b"), self.out / "a" / "b")
        self.assertFalse(self.out.exists())
        self.assertEqual(os.listdir(self.root), ["a_file"])  # the probe file is gone

    def test_compare_and_demo_share_the_path(self):
        rc, _, err = run_cli("compare", self.root / "no_run_a", self.root / "no_run_b")
        self.assertEqual(rc, 2)
        self.assertRegex(err, r"^handover compare: error: .*no_run_a: no such run folder")
        self.assert_input_error(["--scenario_file", self.root / "none.yaml"], "none.yaml",
                                command="demo")
        run_dir = self.root / "half_written"
        run_dir.mkdir()
        (run_dir / "log.npz").write_bytes(b"PK\x03\x04 not a whole zip")
        rc, _, err = run_cli("compare", run_dir, run_dir)
        self.assertEqual(rc, 2)
        self.assertRegex(err, r"^handover compare: error: .*log.npz: not a readable log")
        self.assertEqual(len(err.strip().splitlines()), 1, err)

    def test_debug_shows_the_traceback(self):
        argv = ["run", "--scenario_file", str(self.root / "nope.yaml"), "--out",
                str(self.out)]
        with self.assertRaises(ConfigFileError):
            handover_main(argv + ["--debug"])
        with mock.patch.dict(os.environ, {cli.DEBUG_ENV: "1"}), \
                self.assertRaises(ConfigFileError):
            handover_main(argv)

    def test_a_bug_keeps_its_traceback(self):
        """An unexpected exception is not an input error: not swallowed."""
        with mock.patch.object(batch, "run", side_effect=ZeroDivisionError("a bug")), \
                self.assertRaises(ZeroDivisionError):
            handover_main(["run", "--scenario_file", str(PAPER), "--out", str(self.out)])

    def test_the_installed_command_prints_one_line(self):
        """The real entry point in a fresh process: status 2 and one line."""
        proc = subprocess.run([sys.executable, "-m", "handover", "run", "--scenario_file",
                               str(PAPER), "--scenario_name", "no_such", "--out",
                               str(self.out)], capture_output=True, text=True, timeout=120)
        self.assertEqual(proc.returncode, 2, proc.stderr)
        self.assertEqual(proc.stderr.count("\n"), 1, proc.stderr)
        self.assertIn("no_such", proc.stderr)
        self.assertFalse(self.out.exists())


@pytest.mark.slow
class TestRunInterrupt(unittest.TestCase):
    """Ctrl-C during `handover run` (a real SIGINT at a simulated time)."""

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.out = Path(self.tmp.name) / "run"

    def tearDown(self):
        self.tmp.cleanup()

    def run_with_sigint_at(self, t: float, times: int, *extra):
        build = batch.build_session

        def build_with_sigint(*args, **kwargs):
            session = build(*args, **kwargs)
            return session._replace(monitor=SigintAt(session.monitor, t, times))

        with mock.patch.object(batch, "build_session", side_effect=build_with_sigint):
            return run_cli("run", "--scenario_file", PAPER, "--scenario_name", "paper",
                           "--duration", "30", "--quiet", "--out", self.out, *extra)

    def test_ctrl_c_saves_and_says_interrupted(self):
        rc, out, err = self.run_with_sigint_at(0.3, times=1)
        self.assertEqual(rc, cli.EXIT_INTERRUPTED, err)
        self.assertIn("stopping", err)
        self.assertIn("interrupted at t = 0.3", err)
        for name in ("replay.html", "log.npz", "metrics.json", "figures/fig4_topview.png"):
            self.assertTrue((self.out / name).is_file(), name)
        m = json.loads((self.out / "metrics.json").read_text())
        self.assertTrue(m["interrupted"])
        t = np.load(self.out / "log.npz")["t"]
        self.assertAlmostEqual(m["sim_time_s"], t[-1], places=9)
        self.assertGreaterEqual(t[-1], 0.3)
        self.assertLess(t[-1], 0.35)  # stopped at the next step, far from 30 s
        self.assertTrue(json.loads(out.splitlines()[0])["interrupted"])
        self.assertEqual([p.name for p in self.out.glob(".*.tmp")], [])

    def test_ctrl_c_with_the_perception_worker_saves_and_stops_it(self):
        before = set(perception_workers())  # other tests' sessions not yet collected
        rc, _, err = self.run_with_sigint_at(0.3, 1, "--no_meshcat", "--scenario_text",
                                             "{camera: {pipeline: worker}}")
        self.assertEqual(rc, cli.EXIT_INTERRUPTED, err)
        self.assertNotIn("Traceback", err)
        self.assertTrue(json.loads((self.out / "metrics.json").read_text())["interrupted"])
        self.assertEqual(set(perception_workers()) - before, set())

    def test_second_ctrl_c_aborts_at_once(self):
        rc, _, err = self.run_with_sigint_at(0.1, times=2)
        self.assertEqual(rc, cli.EXIT_INTERRUPTED)
        self.assertIn("handover run: interrupted", err)
        self.assertNotIn("Traceback", err)
        self.assertFalse((self.out / "metrics.json").exists())

    def test_a_run_that_ends_is_not_interrupted(self):
        rc, _, err = run_cli("run", "--scenario_file", PAPER, "--scenario_name", "paper",
                             "--duration", "0.05", "--quiet", "--no_meshcat",
                             "--out", self.out)
        self.assertEqual(rc, 0, err)
        self.assertFalse(json.loads((self.out / "metrics.json").read_text())["interrupted"])


def perception_workers() -> list[int]:
    """The pids of this process's children that are perception workers."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if not entry.name.isdigit():
                continue
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            state = stat.rsplit(")", 1)[1].split()[0]
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and state != "Z" and b"handover.perception.worker" in cmdline:
            found.append(int(entry.name))
    return found


class TestAtomicWrite(unittest.TestCase):
    def test_whole_or_not_at_all(self):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "result.json"
            atomic_write_text(path, "old")
            with self.assertRaises(KeyboardInterrupt):
                with atomic_writer(path) as f:
                    f.write("half a")
                    raise KeyboardInterrupt
            self.assertEqual(path.read_text(), "old")
            new = Path(tmp) / "new.json"
            with self.assertRaises(RuntimeError):
                with atomic_writer(new) as f:
                    f.write("half")
                    raise RuntimeError
            self.assertFalse(new.exists())
            self.assertEqual(sorted(os.listdir(tmp)), ["result.json"])  # no temporaries
            atomic_write_text(path, "new")
            self.assertEqual(path.read_text(), "new")
            self.assertEqual(oct(path.stat().st_mode & 0o777),
                             oct(0o666 & ~_umask()))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


if __name__ == "__main__":
    unittest.main()
