"""Many vehicles (issue 13): the packaged lee2014_n6, lee2014_n12 and lee2014_n24 systems.

Their derivation (docs/scale.md, and each file's header): lee2014's vehicles, links and gains; a
payload of 0.5 kg per vehicle (lee2014's 1.5 kg / 3), a uniform box 0.2 m high with the attachment
points on its top edges, 1 m apart; the payload attitude gains scaled with the box's inertia.

The flights are the paper's 20 s figure-eight in lockstep over the wire (``gcs demo --lockstep``:
plant and ground controller in two processes, MAVLink over UDP, payload and links over Zenoh),
judged over the last 10 s, [10, 20] s, as tests/test_sitl.py judges lee2014; shorter flights cannot
be: the start transient lasts past 2 s (a 12 s flight judged over [2, 12] s gave 40 mm RMS at n = 6,
31 mm at n = 12). Two layouts of the ground station's UDP ports:

- shared: every vehicle on the ground station's one ``--bind`` socket (the default);
- per_vehicle: each vehicle on a connection of its own (``udpout:`` to that vehicle's own plant
  port, as a ground station reaches ArduPilot SITL instances on their own ports).

The plant always gives each vehicle a UDP socket of its own (``--vehicle-ports``, one per vehicle,
each bound; there is no mode where the plant's vehicles share one port).

Wall times measured (2 cores shared with another engineer's test runs, load average 2 to 7; warm
numba cache), one flight each, start-up and landing included: n = 6 about 38 s in either layout,
n = 12 56 s (shared) and 68 s (per_vehicle); the two flown here add about 100 s to the suite.
lee2014_n24 is not flown here: one flight took 80 s (docs/scale.md).
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np
import pytest

from gcs.demo import DemoConfig, run_demo
from protocol.mavlink_connections import parse_connection
from protocol.system import box_inertia, load_system

from .sitl_helpers import free_udp_ports

LEE = load_system("lee2014")
SCALED = {6: "lee2014_n6", 12: "lee2014_n12", 24: "lee2014_n24"}
SHARE_KG = 0.5    # payload per vehicle, lee2014's 1.5 kg / 3
PITCH_M = 1.0     # nearest attachment points; a vehicle of this airframe spans 0.70 m along x and y
# cond(P) measured (P in SI, moment rows in metres): lee2014 3.158, n = 6: 2.042, n = 12: 1.996,
# n = 24: 3.496. It grows with the payload's size in metres, not with the number of vehicles.
CONDITION_BOUND = 10.0


@pytest.mark.parametrize("n", sorted(SCALED))
def test_packaged_systems_follow_the_scaling_rule(n):
    s = load_system(SCALED[n])
    assert s.n == n and s.name == SCALED[n]
    assert s.payload_mass == pytest.approx(SHARE_KG * n)
    # the attachment points on the top edges of a box 0.2 m high, 1 m apart, and its inertia a uniform box's
    half = np.abs(s.attach[:, :2]).max(axis=0)
    np.testing.assert_allclose(s.attach[:, 2], -0.1)
    on_edge = np.isclose(np.abs(s.attach[:, 0]), half[0]) | np.isclose(np.abs(s.attach[:, 1]), half[1])
    assert on_edge.all()
    np.testing.assert_allclose(s.attach.mean(axis=0)[:2], 0.0, atol=1e-12)  # centred: no payload moment at hover
    np.testing.assert_allclose(s.payload_inertia, box_inertia(s.payload_mass, (2 * half[0], 2 * half[1], 0.2)))
    gaps = [np.linalg.norm(a - b) for a, b in itertools.combinations(s.attach, 2)]
    assert min(gaps) == pytest.approx(PITCH_M)
    # vehicles, links, limits and the vehicles' attitude loop: lee2014's
    for name in ("vehicle_mass", "link_length", "max_thrust", "max_moment", "yaw_reference", "thrust_expo"):
        mine_v = getattr(s, name)
        np.testing.assert_array_equal(mine_v, np.broadcast_to(getattr(LEE, name)[0], mine_v.shape), name)
    np.testing.assert_array_equal(s.vehicle_inertia, np.broadcast_to(LEE.vehicle_inertia[0], (n, 3, 3)))
    assert s.attitude_gains == LEE.attitude_gains and s.vehicle_ids.tolist() == list(range(1, n + 1))
    # controller: lee2014's, the payload attitude gains scaled by the inertia about x
    mine, lee = s.controller_gains, LEE.controller_gains
    assert (mine.k_x0, mine.k_v0, mine.k_q, mine.k_omega, mine.k_i0) == (lee.k_x0, lee.k_v0, lee.k_q, lee.k_omega, lee.k_i0)
    ratio = s.payload_inertia[0, 0] / LEE.payload_inertia[0, 0]
    assert mine.k_R0 == pytest.approx(ratio * lee.k_R0, rel=1e-4)
    assert mine.k_Omega0 == pytest.approx(ratio * lee.k_Omega0, rel=1e-4)
    # no payload attitude axis faster than lee2014's fastest (roll, 4.34 rad/s); the gains are written to 5 digits
    fastest = np.sqrt(lee.k_R0 / LEE.payload_inertia[0, 0])
    assert np.sqrt(mine.k_R0 / np.diag(s.payload_inertia)).max() <= fastest * (1 + 1e-4)


def test_allocation_condition_stays_modest_as_n_grows():
    conditions = {3: LEE.allocation_condition}
    conditions |= {n: load_system(name).allocation_condition for n, name in SCALED.items()}
    print("cond(P) by n:", {n: round(c, 3) for n, c in conditions.items()})
    assert all(np.linalg.matrix_rank(load_system(name).allocation) == 6 for name in SCALED.values())
    assert max(conditions.values()) < CONDITION_BOUND, conditions


def _per_vehicle_ports(system, ports):
    """The system with each vehicle on a UDP connection of its own, to its own port of the plant."""
    return dataclasses.replace(system, connections=tuple(parse_connection(f"udpout:127.0.0.1:{p}") for p in ports))


# RMS over [10, 20] s measured in both layouts (identical to the digit): n = 6 0.128 mm, n = 12 0.147 mm.
# The test holds each to three times that, as well as to issue 13's 1 mm.
MEASURED_RMS_M = {6: 0.128e-3, 12: 0.147e-3}


# Two flights cover both sizes and both layouts (all four combinations were flown: docs/scale.md).
@pytest.mark.parametrize("n, layout", [(6, "per_vehicle"), (12, "shared")])
def test_many_vehicles_fly_the_figure_eight_in_lockstep(tmp_path, n, layout):
    name = SCALED[n]
    system = load_system(name)
    plant_args = ()
    if layout == "per_vehicle":
        ports = free_udp_ports(n)
        system = _per_vehicle_ports(system, ports)
        plant_args = ("--vehicle-ports", ",".join(map(str, ports)))  # after the demo's own: this one counts
    start = time.monotonic()
    summary = run_demo(DemoConfig(system=system, system_name=name, duration_s=20.0, lockstep=True, out=tmp_path,
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  plots=False, progress=False, plant_args=plant_args))
    wall = time.monotonic() - start
    states = np.load(tmp_path / "states.npz")
    after_2s = states["t"] >= 2.0
    # x_i = x0 + R0 rho_i - l_i q_i (protocol.state.vehicle_positions), at every logged tick: (K, n, 3)
    positions = (states["x0"][:, None] + np.einsum("kab,nb->kna", states["R0"], system.attach)
                 - system.link_length[None, :, None] * states["q"])
    gap = min(np.linalg.norm(positions[:, i] - positions[:, j], axis=1).min()
              for i, j in itertools.combinations(range(n), 2))
    print(f"{name} {layout}: RMS {summary['payload_position_rms_m'] * 1e3:.3f} mm over {summary['window_s']} s, "
          f"min tension after 2 s {states['tension'][after_2s].min():.2f} N, closest vehicles {gap:.3f} m, "
          f"cond(P) {summary['allocation_condition']:.3f}, wall {wall:.1f} s")
    assert summary["outcome"] == "landed", summary
    assert tuple(summary["window_s"]) == (10.0, 20.0)
    assert summary["payload_position_rms_m"] <= 1e-3, summary
    assert summary["payload_position_rms_m"] <= 3 * MEASURED_RMS_M[n], summary
    assert states["tension"][after_2s].min() > 0.0
    assert summary["setpoints_rejected"] == 0 and summary["lockstep_timeouts"] == 0, summary
    assert summary["allocation_condition"] == pytest.approx(system.allocation_condition)
    assert gap > 0.7  # a vehicle spans 0.70 m along x and y (noses aligned): the vehicles never touch
