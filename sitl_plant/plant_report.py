"""The plant's report (``--stats-file``): outcome, counters, latency, timings, per vehicle and firmware.

A mixin of :class:`sitl_plant.server.PlantServer`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class PlantReport:
    """PlantServer's report (see the module docstring)."""


    def report(self) -> dict:
        lat = np.array(self.stats.latency_ms)
        return {
            "outcome": self.stats.outcome,
            "sim_time_s": self.sim_time,
            "flight_started_s": self.stats.flight_started_s,
            "flight_ended_s": self.stats.flight_ended_s,
            "flight_wall_s": self.stats.flight_wall_s,
            "release_thrust_ratio": self.stats.release_thrust_ratio,
            "ticks": self.stats.ticks,
            "overruns": self.stats.overruns,
            "lockstep_timeout_s": self.lockstep_timeout_s if self.config.lockstep else None,
            "lockstep_timeouts": self.stats.lockstep_timeouts,
            "lockstep_timeout_at_s": self.stats.lockstep_timeout_at_s[:100],
            "lockstep_resyncs": self.stats.lockstep_resyncs,
            "ticks_without_setpoint": self.stats.ticks_without_setpoint,
            "slack_ticks": self.stats.slack_ticks,
            "inbox_overflows": self.stats.inbox_overflows,
            "handler_errors": self.stats.handler_errors,
            "slack_events": self.slack_events.tolist(),
            "latency_ms": {
                "count": int(lat.size),
                "min": float(lat.min()) if lat.size else None,  # a link's fixed delay shows here, whatever the load
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
            "impairment": self._impairment_report(),
            "physics_step_ms": _percentiles(self._step_ns, 1e-6),
            "setpoint_timeline": [[tick, i, sent, arrival] for (tick, i), (sent, arrival) in self._first_arrival.items()],
            "telemetry_tick_ms": _percentiles(self._tick_ns, 1e-6),
            "vehicles": [{**v.report(), "bad_datagrams": self.endpoints[i].counters.bad_datagrams,
                          **({"link_guard": self.guards[i].report()} if self.guards[i] is not None else {}),
                          **({"signing": self.signings[i].report()} if self.signings[i] is not None else {})}
                         for i, v in enumerate(self.vehicles)],
            "firmware": [fleet.report() for fleet in self.firmware_fleets],
        }

    def _impairment_report(self) -> dict | None:
        if self._uplinks is None:
            return None
        ids = [int(v) for v in self.system.vehicle_ids]
        report = self.impairment_plan.as_dict(ids)
        report["counters"] = {
            **{f"vehicle {v} up": self._uplinks[i].counters.as_dict() for i, v in enumerate(ids)},
            **{f"vehicle {v} down": self._downlinks[i].counters.as_dict() for i, v in enumerate(ids)},
            "zenoh": self._zenoh_impaired.counters.as_dict(),
        }
        return report

    def _write_stats(self):
        if self.config.stats_file:
            Path(self.config.stats_file).write_text(json.dumps(self.report(), indent=2))


def _percentiles(values, scale=1.0) -> dict:
    if not values:
        return {"count": 0}
    a = np.asarray(values, dtype=float) * scale
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
