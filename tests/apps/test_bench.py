"""`handover bench`: the benchmarks run through the command and end with
their JSON line (a few steps and frames; their timings are not checked), and
the loop benchmark's accounting of CPU time by part."""

import contextlib
import io
import json
import time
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

    def test_nmpc_names_the_step_it_timed(self):
        # The default ("auto") solves the whole step in this process.
        for flags, name in (((), "RTI: "), (("--rti_preparation", "ahead"), "RTI split: ")):
            with self.subTest(flags=flags):
                out = io.StringIO()
                with contextlib.redirect_stdout(out):
                    rc = handover_main(["bench", "nmpc", "--steps", "2", "--ipopt_steps", "0",
                                        *flags])
                self.assertEqual(rc, 0)
                lines = [line for line in out.getvalue().splitlines() if line.startswith("RTI")]
                self.assertEqual(len(lines), 1, lines)
                self.assertTrue(lines[0].startswith(name), lines[0])

    def test_perception(self):
        result = run_bench("perception", "--frames", "2")
        self.assertEqual((result["frames"], result["resolution"]), (2, [640, 480]))
        self.assertEqual(result["valid_fraction"], 1.0)  # the person is in front
        self.assertLess(result["position_error_cm_median"], 5.0)

    def test_loop(self):
        from handover.perception import roi_camera
        from handover.perception.aruco import ArucoHumanEstimator
        frame, render = ArucoHumanEstimator._frame, roi_camera.region_render_camera
        result = run_bench("loop", "--duration", "0.1", "--scenario_text",
                           "{camera: {pipeline: main}}")
        self.assertIs(ArucoHumanEstimator._frame, frame)  # the wrappers are gone
        self.assertIs(roi_camera.region_render_camera, render)
        self.assertEqual(result["render_engine"], "RenderEngineVtk")
        # The first frame is whole (the filter has no person yet), the next
        # ones are cropped around the markers.
        self.assertTrue(0.0 < result["rendered_pixel_fraction"] < 1.0, result)
        parts = result["parts_cpu_s_per_sim_s"]
        self.assertGreater(parts["render"], 0.0)  # 6 frames rendered
        self.assertGreater(parts["nmpc"], 0.0)
        self.assertTrue(all(v >= 0.0 for v in parts.values()), parts)
        self.assertAlmostEqual(sum(parts.values()), result["cpu_s_per_sim_s"], delta=1e-3)
        self.assertEqual(result["process_cpu_s_per_sim_s"], {  # one process
            "main": round(result["cpu_s_per_sim_s"], 4)})
        # The host probed before the run: its speed alone, and the factor on
        # CPU time beside a busy process (about 1 or more).
        host = result["host"]
        self.assertEqual(set(host), {"python_mit_per_cpu_s", "cpu_time_factor_beside_busy"})
        self.assertGreater(host["python_mit_per_cpu_s"], 0.0)
        self.assertGreater(host["cpu_time_factor_beside_busy"], 0.5)
        self.assertEqual(result["uninstrumented"]["host"], host)

    def test_loop_with_the_perception_worker(self):
        # The worker times its render, detect and estimate for the bench; the
        # rest of its CPU time is a part of its own; all of it in the whole.
        import os
        from handover.perception.worker import PROFILE_ENV
        result = run_bench("loop", "--duration", "0.2", "--no_host_probe", "--scenario_text",
                           "{camera: {pipeline: worker}}")
        self.assertNotIn("host", result)
        self.assertNotIn(PROFILE_ENV, os.environ)  # only the bench's worker times
        parts = result["parts_cpu_s_per_sim_s"]
        self.assertGreater(parts["perception worker"], 0.0)
        for part in ("render", "detect", "estimate"):  # in the worker
            self.assertGreater(parts[part], 0.0, part)
        self.assertGreater(parts["camera requests"], 0.0)
        self.assertTrue(0.0 < result["rendered_pixel_fraction"] < 1.0, result)
        # The robot starts beyond 2.5 m from the person: all its pixels are far.
        self.assertEqual(result["rendered_pixels_by_distance"],
                         {"<1.0 m": 0.0, "1.0-1.5 m": 0.0, "1.5-2.5 m": 0.0, ">2.5 m": 1.0})
        self.assertGreaterEqual(result["worker_wait_s_per_sim_s"], 0.0)
        self.assertAlmostEqual(sum(parts.values()), result["cpu_s_per_sim_s"], delta=1e-3)
        # Each process's sum: the worker's parts there, the rest here.
        processes = result["process_cpu_s_per_sim_s"]
        worker = sum(parts[p] for p in ("render", "detect", "estimate", "perception worker"))
        self.assertAlmostEqual(processes["perception_worker"], worker, delta=1e-3)
        self.assertAlmostEqual(processes["main"] + processes["perception_worker"],
                               result["cpu_s_per_sim_s"], delta=1e-3)
        self.assertGreater(processes["main"], parts["nmpc"])
        # The same loop without the timers: its total and its two processes.
        plain = result["uninstrumented"]
        split = plain["process_cpu_s_per_sim_s"]
        self.assertEqual(set(split), {"main", "perception_worker"})
        self.assertTrue(all(v > 0.0 for v in split.values()), split)
        self.assertAlmostEqual(sum(split.values()), plain["cpu_s_per_sim_s"], delta=1e-3)
        self.assertGreater(plain["real_time_factor"], 0.0)

    def test_loop_without_the_timers_only(self):
        import statistics
        # The true person: the NMPC's preparation in its worker (`auto`),
        # or, as asked here for one of the runs, all in this process.
        for text, processes in (("{estimation: {human: ground_truth}}", {"main", "nmpc_worker"}),
                                ("{estimation: {human: ground_truth}, "
                                 "nmpc: {solver_process: main}}", {"main"})):
            with self.subTest(text=text):
                result = run_bench("loop", "--duration", "0.1", "--uninstrumented_only",
                                   "--repeat", "2", "--scenario_text", text)
                # Each run's host probe, and their medians.
                hosts = [r["host"]["python_mit_per_cpu_s"] for r in result["runs"]]
                self.assertEqual(result["uninstrumented"]["host"]["python_mit_per_cpu_s"],
                                 statistics.median(hosts))
                self.assertNotIn("parts_cpu_s_per_sim_s", result)
                plain = result["uninstrumented"]
                self.assertEqual(set(plain["process_cpu_s_per_sim_s"]), processes)
                self.assertAlmostEqual(sum(plain["process_cpu_s_per_sim_s"].values()),
                                       plain["cpu_s_per_sim_s"], delta=1e-3)
                self.assertEqual(len(result["runs"]), 2)

    def test_loop_repeated_gives_the_medians_of_its_runs(self):
        import statistics
        result = run_bench("loop", "--duration", "0.1", "--repeat", "3", "--no_host_probe",
                           "--scenario_text", "{estimation: {human: ground_truth}}")
        runs = result["runs"]
        self.assertEqual(len(runs), 3)
        for key in ("cpu_s_per_sim_s", "real_time_factor"):
            self.assertEqual(result[key], statistics.median(r[key] for r in runs))
        self.assertEqual(result["process_cpu_s_per_sim_s"]["main"],
                         statistics.median(r["process_cpu_s_per_sim_s"]["main"] for r in runs))
        self.assertGreater(result["parts_cpu_s_per_sim_s"]["nmpc"], 0.0)

    def test_median_of_takes_each_number_key_by_key(self):
        from handover.apps.bench_loop import median_of
        runs = [{"a": 1.0, "b": {"x": 5, "y": 0.5}, "engine": "vtk"},
                {"a": 3.0, "b": {"x": 1, "y": 0.25}, "engine": "vtk"},
                {"a": 2.0, "b": {"x": 2, "y": 1.0}, "engine": "vtk"}]
        self.assertEqual(median_of(runs), {"a": 2.0, "b": {"x": 2, "y": 0.5}, "engine": "vtk"})

    def test_machine(self):
        result = run_bench("machine", "--seconds", "0.05")
        for key in ("python_mit_per_cpu_s", "python_mit_per_cpu_s_beside_busy",
                    "numpy_small_us", "blas_80_us"):
            self.assertGreater(result[key], 0.0, key)
        self.assertAlmostEqual(result["cpu_time_factor_beside_busy"],
                               result["python_mit_per_cpu_s"]
                               / result["python_mit_per_cpu_s_beside_busy"], delta=0.01)

    def test_part_timer_charges_each_part_its_exclusive_time(self):
        from handover.apps.bench_loop import PartTimer

        def spin(seconds):
            t0 = time.thread_time()
            while time.thread_time() - t0 < seconds:
                pass

        timer = PartTimer(all_threads=())
        inner = timer.wrap("inner", lambda: spin(0.02))
        outer = timer.wrap("outer", lambda: (spin(0.03), inner()))
        outer()
        self.assertEqual(timer.calls, {"outer": 1, "inner": 1})
        self.assertGreaterEqual(timer.totals["inner"], 0.02)
        self.assertGreaterEqual(timer.totals["outer"], 0.03)
        self.assertLess(timer.totals["outer"], 0.03 + 0.015)  # inner's time not in it

    def test_bad_flag_is_an_input_error(self):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), self.assertRaises(SystemExit) as e:
            handover_main(["bench", "nmpc", "--steps", "0"])
        self.assertEqual(e.exception.code, 2)
        self.assertIn("--steps", err.getvalue())
        err = io.StringIO()
        with contextlib.redirect_stderr(err), self.assertRaises(SystemExit) as e:
            handover_main(["bench", "loop", "--repeat", "0"])
        self.assertEqual(e.exception.code, 2)
        self.assertIn("--repeat: 0 is invalid", err.getvalue())
        for flag in ("--steps", "--ipopt_steps"):  # the first step is a cold start
            err = io.StringIO()
            with contextlib.redirect_stderr(err), self.assertRaises(SystemExit) as e:
                handover_main(["bench", "nmpc", flag, "1"])
            self.assertEqual(e.exception.code, 2)
            self.assertIn(f"{flag}: 1 is invalid", err.getvalue())


if __name__ == "__main__":
    unittest.main()
