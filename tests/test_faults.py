"""The injected-fault processes (handover/faults.py)."""

import dataclasses
import math
import unittest

import numpy as np

from handover.config import ConfigError
from handover.faults import BurstSchedule, FaultBursts


class TestBurstSchedule(unittest.TestCase):
    def test_disabled_by_default(self):
        dut = BurstSchedule(FaultBursts(), seed=1, stream=7)
        self.assertEqual(dut.windows(), [])
        self.assertFalse(any(dut.faulty(t, k) for k, t in enumerate(np.linspace(0, 100, 999))))

    def test_rate_and_durations(self):
        cfg = FaultBursts(rate_hz=0.5, duration_s=[0.2, 1.0], start_after_s=3.0)
        horizon = 4000.0
        dut = BurstSchedule(cfg, seed=3, stream=7, horizon_s=horizon)
        windows = dut.windows()
        lengths = np.array([b - a for a, b in windows])
        self.assertTrue(np.all((lengths >= 0.2) & (lengths <= 1.0)))
        self.assertGreaterEqual(windows[0][0], 3.0)
        starts = np.array([a for a, _ in windows])
        self.assertTrue(np.all(starts[1:] >= np.array([b for _, b in windows])[:-1]))
        # A renewal process: a gap Exp(1/rate) then a burst U(0.2, 1): its
        # mean cycle is 1/rate + 0.6 s. The count's standard deviation is
        # under sqrt(count); allow 4 of them.
        expected = (horizon - 3.0) / (1.0 / cfg.rate_hz + 0.6)
        self.assertLess(abs(len(windows) - expected), 4.0 * math.sqrt(expected))
        # active() agrees with the windows.
        a, b = windows[5]
        self.assertTrue(dut.active(a + 1e-9) and dut.active(0.5 * (a + b)))
        self.assertFalse(dut.active(b) or dut.active(a - 1e-9))

    def test_pure_function_of_seed_and_stream(self):
        cfg = FaultBursts(rate_hz=2.0, probability=0.5)
        one = BurstSchedule(cfg, seed=4, stream=1, horizon_s=100.0)
        self.assertEqual(one.windows(), BurstSchedule(cfg, 4, 1, 100.0).windows())
        self.assertNotEqual(one.windows(), BurstSchedule(cfg, 4, 2, 100.0).windows())
        self.assertNotEqual(one.windows(), BurstSchedule(cfg, 5, 1, 100.0).windows())
        ts = np.arange(0, 100.0, 0.01)
        draws = [one.faulty(t, k) for k, t in enumerate(ts)]
        self.assertEqual(draws, [one.faulty(t, k) for k, t in enumerate(ts)])

    def test_probability_inside_bursts(self):
        cfg = FaultBursts(rate_hz=1.0, duration_s=[0.5, 0.5], probability=0.3)
        dut = BurstSchedule(cfg, seed=8, stream=3, horizon_s=2000.0)
        ts = np.arange(0, 2000.0, 1.0 / 60.0)
        inside = [(k, t) for k, t in enumerate(ts) if dut.active(t)]
        fraction = np.mean([dut.faulty(t, k) for k, t in inside])
        n = len(inside)
        self.assertLess(abs(fraction - 0.3), 4.0 * math.sqrt(0.3 * 0.7 / n))
        outside = [(k, t) for k, t in enumerate(ts[:5000]) if not dut.active(t)]
        self.assertFalse(any(dut.faulty(t, k) for k, t in outside))
        # Subsets: each item independently, none outside a burst.
        k, t = inside[0]
        items = range(200)
        lost = BurstSchedule(dataclasses.replace(cfg, probability=1.0), 8, 3,
                             2000.0).faulty_subset(t, k, items)
        self.assertEqual(lost, set(items))
        k_out, t_out = outside[0]
        self.assertEqual(dut.faulty_subset(t_out, k_out, items), set())
        sizes = [len(dut.faulty_subset(t, k, items)) for k, t in inside[:50]]
        self.assertLess(abs(np.mean(sizes) - 60.0), 4.0 * math.sqrt(200 * 0.21 / 50))

    def test_bad_values_name_the_field(self):
        for field, value in (("rate_hz", -1.0), ("duration_s", [0.5, 0.1]),
                             ("duration_s", [0.0, 1.0]), ("probability", 1.5),
                             ("start_after_s", float("nan"))):
            with self.assertRaisesRegex(ConfigError, field):
                dataclasses.replace(FaultBursts(), **{field: value}).validate()


if __name__ == "__main__":
    unittest.main()
