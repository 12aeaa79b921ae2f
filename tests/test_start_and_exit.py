"""How a flight's two processes start and end: the ground controller's Zenoh session opened before
its plant listens, and the plant's command leaving without Python's teardown (docs/performance.md,
"Start-up and exit")."""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import time

import zenoh

from protocol import zenoh_link

from .sitl_helpers import plant_command


def test_a_session_that_does_not_wait_for_peers_connects_once_its_peer_listens(tmp_path):
    """``wait_for_peers=False`` (the ground controller's session): open returns with nobody listening,
    and samples flow once the peer comes up, as they do for a session that waited."""
    endpoint = f"unixsock-stream/{tmp_path / 'zenoh.sock'}"
    eager = zenoh_link.session_config(connect=[endpoint], wait_for_peers=False)
    assert eager.get_json("open/return_conditions/connect_scouted") == "false"
    # The default still waits (zenoh's own default), and client mode is left to its connect timeout.
    assert zenoh_link.session_config(connect=[endpoint]).get_json("open/return_conditions/connect_scouted") == "null"
    client = zenoh_link.session_config(connect=[endpoint], mode="client", wait_for_peers=False)
    assert client.get_json("open/return_conditions/connect_scouted") == "null"
    received: queue.Queue = queue.Queue()
    with zenoh.open(eager) as early:
        subscriber = early.declare_subscriber("start/**", lambda sample: received.put(bytes(sample.payload.to_bytes())))
        with zenoh.open(zenoh_link.session_config(listen=[endpoint])) as late:
            publisher = late.declare_publisher("start/sample")
            deadline = time.monotonic() + 20.0  # connected within 0.5 s (CONNECT_RETRY); 20 s for a stalled machine
            got = None
            while got is None and time.monotonic() < deadline:
                publisher.put(b"up")
                try:
                    got = received.get(timeout=0.05)
                except queue.Empty:
                    pass
        subscriber.undeclare()
    assert got == b"up"


def _plant(tmp_path, *args):
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", 0))  # where its telemetry goes (read by nobody)
    try:
        stats = tmp_path / "plant_stats.json"
        cmd = plant_command("127.0.0.1:%d" % ground.getsockname()[1], stats, "--lockstep",
                            "--zenoh-listen", f"unixsock-stream/{tmp_path / 'zenoh.sock'}", *args)
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300), stats
    finally:
        ground.close()


def test_the_plant_command_exits_with_its_code_and_loses_none_of_its_output(tmp_path):
    """``python -m sitl_plant.cli`` ends with ``os._exit`` (sitl_plant.cli.entry): its exit code is main's,
    its log is all there (flushed), its stats file complete."""
    run, stats = _plant(tmp_path, "--duration", "0.3")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "plant up: 3 vehicles" in run.stdout + run.stderr
    written = json.loads(stats.read_text())
    assert written["sim_time_s"] >= 0.3 and written["outcome"], written
    refused, _ = _plant(tmp_path, "--gcs-sysid", "0")
    assert refused.returncode == 2
    assert "--gcs-sysid 0: a MAVLink system id is 1-255" in refused.stderr
