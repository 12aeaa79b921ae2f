"""Start and stop a real ``sitl-plant`` process for the over-the-wire tests."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from gcs.demo import free_udp_ports
from gcs.vehicles import VehicleLinks


@dataclass
class Plant:
    process: subprocess.Popen
    gcs_port: int
    vehicle_ports: list
    zenoh_endpoint: str
    stats_file: Path
    log_file: Path

    def stats(self) -> dict:
        return json.loads(self.stats_file.read_text())

    def stop(self) -> dict:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            self.process.wait(timeout=15)
        return self.stats()


@contextlib.contextmanager
def running_plant(tmp_path: Path, *args: str, n: int = 3):
    gcs_port, *ports = free_udp_ports(n + 1)
    endpoint = f"unixsock-stream/{tmp_path / 'zenoh.sock'}"
    stats = tmp_path / "plant_stats.json"
    log = tmp_path / "plant.log"
    cmd = [sys.executable, "-m", "sitl_plant.cli", "--gcs", f"127.0.0.1:{gcs_port}",
           "--vehicle-ports", ",".join(map(str, ports)), "--zenoh-listen", endpoint,
           "--stats-file", str(stats), "-v", *args]
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    plant = Plant(proc, gcs_port, ports, endpoint, stats, log)
    try:
        yield plant
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def connect(plant: Plant, ids=(1, 2, 3), timeout_s: float = 10.0) -> VehicleLinks:
    """A ground-station link bound to the plant's GCS port, with every vehicle heard from."""
    links = VehicleLinks(ids, ("127.0.0.1", plant.gcs_port))
    deadline = time.monotonic() + timeout_s
    while links.missing_heartbeats():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no heartbeat from {links.missing_heartbeats()}; plant log:\n{plant.log_file.read_text()}")
        links.service()
        time.sleep(0.01)
    return links


def pump(links: VehicleLinks, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        links.service()
        time.sleep(0.002)
