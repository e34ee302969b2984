"""`handover bench`: both benchmarks run through the command and end with
their JSON line (a few steps and frames; their timings are not checked)."""

import contextlib
import io
import json
import unittest

from handover.__main__ import main as handover_main


def run_bench(*argv) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = handover_main(["bench", *argv])
    assert rc == 0, rc
    return json.loads(out.getvalue().strip().splitlines()[-1])


class TestBench(unittest.TestCase):
    def test_nmpc(self):
        result = run_bench("nmpc", "--steps", "3", "--ipopt_steps", "0")
        self.assertEqual(result["steps"], 3)
        self.assertGreater(result["rti_ms_median"], 0.0)
        self.assertIsNone(result["ipopt_ms_median"])

    def test_perception(self):
        result = run_bench("perception", "--frames", "2")
        self.assertEqual((result["frames"], result["resolution"]), (2, [640, 480]))
        self.assertEqual(result["valid_fraction"], 1.0)  # the person is in front
        self.assertLess(result["position_error_cm_median"], 5.0)

    def test_bad_flag_is_an_input_error(self):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), self.assertRaises(SystemExit) as e:
            handover_main(["bench", "nmpc", "--steps", "0"])
        self.assertEqual(e.exception.code, 2)
        self.assertIn("--steps", err.getvalue())


if __name__ == "__main__":
    unittest.main()
