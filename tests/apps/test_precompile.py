"""`handover precompile` (run by make after installing): a short run of the
paper's scenario that leaves the main process's kernels compiled."""

import contextlib
import io
import json
import unittest

from handover.__main__ import main as handover_main
from handover.robot import estimator, model


class TestPrecompile(unittest.TestCase):
    def test_runs_the_kernels_and_says_so(self):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            rc = handover_main(["precompile", "--duration", "0.2"])
        self.assertEqual(rc, 0)
        result = json.loads(out.getvalue().strip().splitlines()[-1])
        self.assertTrue(result["precompiled"])
        self.assertEqual(result["sim_time_s"], 0.2)
        self.assertGreater(result["cpu_s"], 0.0)
        # The plant's and the estimator's kernels ran (compiled, or loaded
        # from the cache).
        for kernel in (model.gtmr_dynamics_rows, estimator._estimator_update_into):
            self.assertGreaterEqual(len(kernel.signatures), 1, kernel)

    def test_a_bad_duration_is_named(self):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), self.assertRaises(SystemExit):
            handover_main(["precompile", "--duration", "-1"])
        self.assertIn("--duration", err.getvalue())


if __name__ == "__main__":
    unittest.main()
