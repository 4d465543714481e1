"""Wind with gusts and a drifting GPS/EKF error, both seeded and smooth."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class Wind:
    """Mean wind plus gusts: speed varies between `mean_m_s` and `gust_m_s`, direction wanders ±20°.

    `from_deg` is where the wind blows from (meteorological), 0 = from north.
    """

    def __init__(self, mean_m_s: float, gust_m_s: float, from_deg: float, seed: int) -> None:
        self.mean = max(0.0, mean_m_s)
        self.gust = max(self.mean, gust_m_s)
        self.from_rad = math.radians(from_deg)
        rng = np.random.default_rng(seed)
        self.freqs = rng.uniform(0.02, 0.25, 6)
        self.phases = rng.uniform(0, 2 * math.pi, 6)
        self.dir_freqs = rng.uniform(0.01, 0.05, 2)
        self.dir_phases = rng.uniform(0, 2 * math.pi, 2)

    def velocity(self, t: float) -> F64:
        """Air velocity (north, east) in m/s at time t."""
        if self.gust <= 0.0:
            return np.zeros(2)
        s = float(np.sum(np.sin(2 * math.pi * self.freqs * t + self.phases))) / 6.0  # ~[-1, 1], mostly small
        g = min(1.0, max(0.0, 0.5 + 1.5 * s))  # gust factor, saturating: reaches 1 in gusts, 0 in lulls
        speed = self.mean + (self.gust - self.mean) * g ** 2
        d = self.from_rad + math.radians(20.0) * float(np.sum(np.sin(2 * math.pi * self.dir_freqs * t
                                                                        + self.dir_phases))) / 2.0
        to = d + math.pi
        return np.array([speed * math.cos(to), speed * math.sin(to)])


class GpsDrift:
    """Horizontal error of the autopilot's position estimate: ramps smoothly to an offset of
    `magnitude_m` over `ramp_s` after takeoff, plus small correlated jitter. This is what makes a plain
    RTL land metres off its takeoff point."""

    def __init__(self, magnitude_m: float, ramp_s: float, seed: int, jitter_m: float = 0.02) -> None:
        rng = np.random.default_rng(seed + 7919)
        ang = rng.uniform(0, 2 * math.pi)
        self.offset = magnitude_m * np.array([math.cos(ang), math.sin(ang)])
        self.ramp_s = max(ramp_s, 1e-3)
        self.jitter_m = jitter_m
        self.jf = rng.uniform(0.1, 0.5, (2, 3))
        self.jp = rng.uniform(0, 2 * math.pi, (2, 3))

    def error(self, t: float) -> F64:
        x = min(max(t / self.ramp_s, 0.0), 1.0)
        ramp = x * x * (3 - 2 * x)
        jit = self.jitter_m * np.sum(np.sin(2 * math.pi * self.jf * t + self.jp), axis=1) / math.sqrt(1.5)
        return self.offset * ramp + jit
