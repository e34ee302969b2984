"""Injected faults in bursts: lost camera frames, lost markers, failed solves.

Not in the paper: the robustness families of `handover campaign`
(`marker_dropouts`, `solver_failures`) and tests use them to check that the
system degrades safely. A fault process is a `FaultBursts` configuration:
bursts start as a Poisson process of rate `rate_hz` and each lasts a time
drawn uniformly from `duration_s`; inside a burst each sample (a frame, a
marker, a solve) is faulty with probability `probability`.

Everything is a pure function of (seed, stream, time or sample index), like
the sensors' noise (`robot.sensors.sensor_noise`): the burst windows are
drawn once from the seed (`BurstSchedule`), and the per-sample draw of
sample k from `np.random.default_rng((seed, stream, k))`. So a system that
injects faults keeps no random state in its Context, and a run repeats exactly.
"""

import bisect
import dataclasses
import math

import numpy as np

from handover.config import require, validate_tree

# Streams: independent draws for each kind of fault from one seed.
STREAM_FRAME_LOSS = 101
STREAM_MARKER_LOSS = 102
STREAM_SOLVER_FAILURE = 103


@dataclasses.dataclass
class FaultBursts:
    """Faults in bursts (YAML-loadable). The default, rate_hz 0, injects nothing.

    Attributes:
        rate_hz: mean number of bursts per second (a Poisson process) [1/s].
        duration_s: [min, max] length of a burst, drawn uniformly [s].
        probability: inside a burst, the chance that a sample is faulty.
        start_after_s: no burst starts before this time [s].
    """

    rate_hz: float = 0.0
    duration_s: list[float] = dataclasses.field(default_factory=lambda: [0.1, 0.5])
    probability: float = 1.0
    start_after_s: float = 0.0

    def validate(self):
        require(math.isfinite(self.rate_hz) and 0.0 <= self.rate_hz <= 100.0, "rate_hz",
                self.rate_hz, "a rate in [0, 100] 1/s")
        d = self.duration_s
        require(len(d) == 2 and all(math.isfinite(v) for v in d) and 0.0 < d[0] <= d[1]
                <= 60.0, "duration_s", d, "[min, max] with 0 < min <= max <= 60 s")
        require(math.isfinite(self.probability) and 0.0 <= self.probability <= 1.0,
                "probability", self.probability, "a probability in [0, 1]")
        require(math.isfinite(self.start_after_s) and self.start_after_s >= 0.0,
                "start_after_s", self.start_after_s, "a time >= 0 s")

    @property
    def enabled(self) -> bool:
        return self.rate_hz > 0.0 and self.probability > 0.0


class BurstSchedule:
    """The burst windows of one fault process over [0, horizon_s), from a seed.

    `active(t)` says whether t is inside a burst; `faulty(t, k)` whether
    sample k (taken at t) is faulty: inside a burst, and its own draw below
    `probability`.
    """

    def __init__(self, config: FaultBursts, seed: int, stream: int,
                 horizon_s: float = 3600.0):
        validate_tree(config)
        self.config = config
        self._seed, self._stream = int(seed), int(stream)
        self.starts: list[float] = []
        self.ends: list[float] = []
        if config.enabled:
            rng = np.random.default_rng((self._seed, self._stream))
            t = config.start_after_s
            while True:
                t += rng.exponential(1.0 / config.rate_hz)
                if t >= horizon_s:
                    break
                length = rng.uniform(*config.duration_s)
                self.starts.append(t)
                self.ends.append(t + length)
                t += length  # bursts do not overlap

    def windows(self) -> list[tuple[float, float]]:
        """The bursts, [(start, end)] in s."""
        return list(zip(self.starts, self.ends))

    def active(self, t: float) -> bool:
        """Whether time t [s] is inside a burst."""
        i = bisect.bisect_right(self.starts, t) - 1
        return i >= 0 and t < self.ends[i]

    def faulty(self, t: float, k: int) -> bool:
        """Whether sample k, taken at t [s], is faulty."""
        if not self.active(t):
            return False
        if self.config.probability >= 1.0:
            return True
        return bool(np.random.default_rng((self._seed, self._stream, int(k))).random()
                    < self.config.probability)

    def faulty_subset(self, t: float, k: int, items) -> set:
        """Of `items` (sample k at t), the faulty ones: each independently."""
        items = sorted(items)
        if not items or not self.active(t):
            return set()
        draws = np.random.default_rng((self._seed, self._stream, int(k))).random(len(items))
        return {item for item, u in zip(items, draws) if u < self.config.probability}
