"""Start-up: the ground controller waits for a plant that is getting ready, not for a fixed time.

On a fresh clone numba's cache is cold, and the plant and the ground controller each compile
their kernels before they can fly (tens of seconds on 2 cores). A fixed 15 s connect wait raced
that compilation, and Zenoh's reconnect back-off (up to 4 s) raced it again after the plant came
up: `make demo` failed before the flight (issue 16).
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from gcs.flight import ConnectionTimeout, FlyConfig
from gcs.ground_station import wait_for_everything
from protocol.system import load_system

SYSTEM = load_system("lee2014")


@dataclass
class FakePresence:
    ready: bool = False
    starting: bool = False


@dataclass
class FakeVehicle:
    attitude: np.ndarray | None = None


@dataclass
class FakeEndpoint:
    address: tuple = ("127.0.0.1", 14550)


@dataclass
class FakeLinks:
    """Vehicles that are heard from once ``heard`` is set."""

    heard: bool = False
    vehicles: dict = field(default_factory=lambda: {v: FakeVehicle() for v in (1, 2, 3)})
    endpoint: FakeEndpoint = field(default_factory=FakeEndpoint)
    reference: object = field(default_factory=lambda: SimpleNamespace(observe=lambda: None))
    unknown_systems: set = field(default_factory=set)  # nobody else on the network
    streams_asked: int = 0

    def service(self) -> int:
        if self.heard:
            for v in self.vehicles.values():
                v.attitude = np.eye(3)
        return 0

    def missing_heartbeats(self) -> list[int]:
        return [] if self.heard else list(self.vehicles)

    def request_timesync(self, system_ids) -> None:
        pass

    def ask_streams(self, system_id, rates_hz) -> None:
        self.streams_asked += 1

    def unsynced(self) -> list[int]:
        return []  # clocks are not what these tests are about (tests/test_clocks.py)


class FakeInputs:
    """A plant that says it is starting for ``starting_s``, then is ready and publishing."""

    def __init__(self, links: FakeLinks, starting_s: float, announces: bool = True):
        self.links, self.starting_s, self.announces = links, starting_s, announces
        self.presence = FakePresence(starting=announces)
        self.start = time.monotonic()
        self.samples = (None, None)

    def poll(self) -> bool:
        if time.monotonic() - self.start >= self.starting_s:
            self.presence.ready, self.presence.starting = True, False
            self.links.heard = True
            self.samples = ("payload", "links")
        return False

    def latest(self):
        return self.samples


def _config(**kw) -> FlyConfig:
    return FlyConfig(system=SYSTEM, progress=False, **kw)


def test_the_connect_wait_goes_on_while_the_plant_says_it_is_starting():
    links = FakeLinks()
    inputs = FakeInputs(links, starting_s=1.0)
    started = time.monotonic()
    wait_for_everything(_config(connect_timeout_s=0.2), links, inputs)
    assert time.monotonic() - started >= 1.0  # five connect timeouts' worth, and no error


def test_a_plant_this_process_started_is_waited_for_until_it_is_ready():
    # No token at all yet (its Zenoh link is still coming up): the process is known to be starting.
    links = FakeLinks()
    inputs = FakeInputs(links, starting_s=0.8, announces=False)
    wait_for_everything(_config(connect_timeout_s=0.2), links, inputs, plant_gone=lambda: None)
    assert links.heard


def test_without_a_starting_plant_the_connect_timeout_still_ends_the_wait():
    links = FakeLinks()
    inputs = FakeInputs(links, starting_s=60.0, announces=False)
    with pytest.raises(ConnectionTimeout) as info:
        wait_for_everything(_config(connect_timeout_s=0.2), links, inputs)
    text = str(info.value)
    assert "after 0.2 s" in text and "no HEARTBEAT from vehicle id(s) [1, 2, 3]" in text
    assert "no plant on Zenoh either (no liveliness token payload_sitl/alive" in text


def test_a_plant_that_exits_ends_the_wait_at_once_with_its_reason():
    links = FakeLinks()
    inputs = FakeInputs(links, starting_s=60.0)
    started = time.monotonic()
    with pytest.raises(ConnectionTimeout, match="sitl-plant exited with code 2 .cannot bind"):
        wait_for_everything(_config(connect_timeout_s=30.0), links, inputs,
                             plant_gone=lambda: "sitl-plant exited with code 2 (cannot bind UDP 127.0.0.1:14560)")
    assert time.monotonic() - started < 5.0


def test_a_plant_that_never_gets_ready_is_given_up_after_the_startup_timeout():
    links = FakeLinks()
    inputs = FakeInputs(links, starting_s=60.0)
    with pytest.raises(ConnectionTimeout, match="did not get ready within 0.5 s .liveliness token payload_sitl/alive"):
        wait_for_everything(_config(connect_timeout_s=0.1, startup_timeout_s=0.5), links, inputs)


def test_the_demo_flies_from_a_cold_numba_cache(cold_lockstep_demo):
    """`gcs demo` as a newcomer runs it on a fresh clone: nothing compiled yet, in either process."""
    run, out = cold_lockstep_demo.run, cold_lockstep_demo.out
    plant_log = (out / "plant.log").read_text() if (out / "plant.log").exists() else ""
    assert run.returncode == 0, run.stdout + run.stderr + plant_log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "landed", summary
    assert summary["setpoints_rejected"] == 0 and summary["setpoints_accepted"] == summary["setpoints_sent"]
    # Both processes compiled from nothing: the empty cache now holds both kernels.
    cached = cold_lockstep_demo.compiled_kernels()
    assert {"control_kernel", "plant_kernel"} <= cached, sorted(cached)
    compile_s = float(re.search(r"kernels ready in ([0-9.]+) s", plant_log).group(1))
    print(f"plant kernels compiled in {compile_s:.1f} s")
