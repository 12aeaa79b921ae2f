"""The plant process's cost per physics step, per autopilot profile (``make bench``).

One physics step of ``sitl_plant.server.PlantServer`` in flight: every vehicle's autopilot
inner loop (its profile's compiled kernel and, for ardupilot and px4, its rotors) and the
coupled model's RKMK4 step, with the Python around them. Printed beside the kernel alone
(``CompiledPlant.step``) and beside the path the plant took before the profiles (the ideal
law in numpy, ``attitude_moment``, per-vehicle setpoints gathered in Python, then the step),
for n = 3 by default; medians of repeated runs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from protocol import zenoh_link
from protocol.state import resting_state
from protocol.system import load_system, thrust_from_normalized
from sitl_plant.autopilots import ardupilot_kernel
from sitl_plant.autopilots.ideal import TRACK
from sitl_plant.autopilots.ideal_law import AttitudeSetpoint, attitude_moment
from sitl_plant.autopilots.px4_kernel import MODE_OFFBOARD
from sitl_plant.integrator import CompiledPlant
from sitl_plant.server import PlantConfig, PlantServer


def _flying_server(profile: str) -> PlantServer:
    system = load_system("lee2014").with_autopilots(profile)
    server = PlantServer(PlantConfig(system=system, vehicle_ports=(0,) * system.n,
                                     initial_state=resting_state(system.n, x0=(0.0, 0.0, -5.0))))
    server.plant = CompiledPlant(system)
    for fleet in server.fleets:
        if profile == "ideal":
            fleet.demand["mode"] = TRACK
            fleet.demand["R_c"] = np.eye(3)
            fleet.demand["throttle"] = 0.3
            for autopilot in fleet.autopilots:
                autopilot._armed = True
        elif profile == "ardupilot":
            m = fleet.memory
            m["armed"], m["armed_for_s"], m["auto_armed"], m["land_complete"] = 1, 10.0, 1, 0
            m["spool"] = m["spool_desired"] = ardupilot_kernel.THROTTLE_UNLIMITED
            m["mode"], m["use_thrust"], m["thrust"] = ardupilot_kernel.MODE_ANGLE, 1, 0.3
        else:
            m = fleet.memory
            m["armed"], m["mode"], m["attitude_enabled"], m["thrust_sp"] = 1, MODE_OFFBOARD, 1, 0.3
    server.phase = zenoh_link.PHASE_FLYING
    return server


def _median_us(fn, repeats: int, calls: int, reset=None) -> float:
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            if reset is not None:
                reset()
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return float(np.median(samples))


def measure(repeats: int = 7, calls: int = 500) -> dict:
    rows = {}
    for profile in ("ideal", "ardupilot", "px4"):
        server = _flying_server(profile)
        start = server.state
        def reset(server=server, start=start):
            server.state, server.phase = start, zenoh_link.PHASE_FLYING
        rows[profile] = _median_us(server._physics_step, repeats, calls, reset)
    system = load_system("lee2014")
    plant = CompiledPlant(system)
    state = resting_state(system.n, x0=(0.0, 0.0, -5.0))
    thrust, moment = np.full(system.n, 12.0), np.zeros((system.n, 3))
    rows["kernel alone"] = _median_us(lambda: plant.step(state, thrust, moment, 1e-3), repeats, calls)

    def before():  # the pre-profile plant: setpoints gathered per vehicle in Python, the numpy law, the step
        parts = [(np.eye(3), np.zeros(3), 0.3) for _ in range(system.n)]
        setpoint = AttitudeSetpoint(np.array([p[0] for p in parts]), np.array([p[1] for p in parts]),
                                    np.array([p[2] for p in parts]))
        armed = np.ones(system.n, dtype=bool)
        f = np.where(armed, thrust_from_normalized(system, setpoint.throttle), 0.0)
        mom = np.where(armed[:, None], attitude_moment(system, state, setpoint), 0.0)
        plant.step(state, f, mom, 1e-3)

    rows["before: numpy ideal law + step"] = _median_us(before, repeats, calls)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    rows = measure(args.repeats, args.calls)
    print(f"Plant physics step at n = 3, median of {args.repeats} runs of {args.calls} steps:")
    print("| path | us per step |\n|---|---:|")
    for name, us in rows.items():
        print(f"| {name} | {us:.1f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "plant_step.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
