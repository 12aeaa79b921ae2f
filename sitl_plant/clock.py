"""Each emulated vehicle's own boot clock: booted before the plant, running at its own rate.

A real autopilot stamps its telemetry with its own time since boot (ArduPilot
``AP_HAL::millis()``, ``GCS_Common.cpp`` ``send_attitude_quaternion``; PX4
``hrt_absolute_time()``, ``streams/ATTITUDE_QUATERNION.hpp``), and no two vehicles
booted at the same moment or share an oscillator. So each vehicle here reads

    boot_s = offset_s + sim_time * (1 + drift)

with its own ``offset_s`` (seconds it had been up when the plant started) and
``drift`` (its crystal's rate error). The Zenoh samples keep the plant's clock
(``sim_time``): nothing the ground station receives lets it take the clocks as one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Boot offsets: the vehicles were switched on 20 s to 10 min before the flight; a crystal's rate
# error is tens of ppm (ArduPilot's and PX4's boards use 20-50 ppm parts; 100 ppm is a poor one).
OFFSET_RANGE_S = (20.0, 600.0)
DRIFT_RANGE = (-100e-6, 100e-6)


@dataclass(frozen=True, slots=True)
class BootClock:
    offset_s: float
    drift: float

    def boot_s(self, sim_time: float) -> float:
        return self.offset_s + sim_time * (1.0 + self.drift)

    def boot_ms(self, sim_time: float) -> int:
        """``time_boot_ms`` as an autopilot sends it: whole milliseconds, truncated."""
        return int(math.floor(self.boot_s(sim_time) * 1e3 + 1e-9))

    def boot_us(self, sim_time: float) -> int:
        return int(math.floor(self.boot_s(sim_time) * 1e6 + 1e-6))

    def sim_time(self, boot_s: float) -> float:
        """The plant time at which this clock reads ``boot_s``."""
        return (boot_s - self.offset_s) / (1.0 + self.drift)


def vehicle_clocks(n: int, seed: int) -> list[BootClock]:
    """``n`` clocks with random boot offsets and drifts (reproducible for a seed)."""
    rng = np.random.default_rng([seed, 0xC10C])
    return [BootClock(float(rng.uniform(*OFFSET_RANGE_S)), float(rng.uniform(*DRIFT_RANGE))) for _ in range(n)]
