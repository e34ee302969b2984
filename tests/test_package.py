import os
import subprocess
import sys
import unittest

BLAS_INFO = ("import numpy, threadpoolctl; "
             "print([i['num_threads'] for i in threadpoolctl.threadpool_info() "
             "if i['user_api'] == 'blas'])")


def blas_threads(setup: str, env_value=None) -> str:
    """BLAS's thread counts in a fresh process after `setup`."""
    env = dict(os.environ)
    env.pop("HANDOVER_BLAS_THREADS", None)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(name, None)
    if env_value is not None:
        env["HANDOVER_BLAS_THREADS"] = env_value
    return subprocess.run([sys.executable, "-c", f"{setup}; {BLAS_INFO}"], env=env,
                          check=True, capture_output=True, text=True).stdout.strip()


class TestBlasThreads(unittest.TestCase):
    def test_the_commands_limit_blas_to_one_thread(self):
        limit = "from handover.cli import limit_blas_threads; limit_blas_threads()"
        self.assertEqual(blas_threads(limit), "[1]")

    @unittest.skipIf((os.cpu_count() or 1) < 2, "OpenBLAS caps threads at the cores")
    def test_importing_handover_leaves_blas_alone_and_the_limit_is_configurable(self):
        plain = blas_threads("pass")
        self.assertNotEqual(plain, "[1]")  # the premise: BLAS would use the cores
        self.assertEqual(blas_threads("import handover.control.nmpc"), plain)
        limit = "from handover.cli import limit_blas_threads; limit_blas_threads()"
        self.assertEqual(blas_threads(limit, "2"), "[2]")
        self.assertEqual(blas_threads(limit, "0"), plain)


if __name__ == "__main__":
    unittest.main()
