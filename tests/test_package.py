import os
import subprocess
import sys
import unittest


def blas_threads(env_value=None) -> str:
    env = dict(os.environ)
    env.pop("HANDOVER_BLAS_THREADS", None)
    if env_value is not None:
        env["HANDOVER_BLAS_THREADS"] = env_value
    code = ("import handover, numpy, threadpoolctl; "
            "print([i['num_threads'] for i in threadpoolctl.threadpool_info() "
            "if i['user_api'] == 'blas'])")
    return subprocess.run([sys.executable, "-c", code], env=env, check=True,
                          capture_output=True, text=True).stdout.strip()


class TestBlasThreads(unittest.TestCase):
    def test_importing_handover_limits_blas_to_one_thread(self):
        self.assertEqual(blas_threads(), "[1]")

    @unittest.skipIf((os.cpu_count() or 1) < 2, "OpenBLAS caps threads at the cores")
    def test_the_limit_is_configurable(self):
        self.assertEqual(blas_threads("2"), "[2]")


if __name__ == "__main__":
    unittest.main()
