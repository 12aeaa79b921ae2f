"""The vehicle claim (gcs/claim.py) on this host: one Zenoh router on a Unix socket the test makes,
ground controllers as its clients, no plant and no vehicles."""

import time

import pytest

from gcs.claim import VehiclesTaken, VehicleClaim
from protocol import zenoh_link

PREFIX = "claim_test"


@pytest.fixture
def router(tmp_path):
    endpoint = f"unixsock-stream/{tmp_path / 'router.sock'}"
    session = zenoh_link.open_session(zenoh_link.router_config([endpoint]))
    clients = []

    def client():
        s = zenoh_link.open_session(zenoh_link.session_config(connect=[endpoint], mode="client"), endpoint)
        clients.append(s)
        return s

    yield client
    for s in clients:
        try:
            s.close()
        except Exception:
            pass
    session.close()


def _until(condition, timeout_s=5.0):
    """Liveliness reaches the router asynchronously: wait for it (an event, not a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_second_ground_controller_is_refused_the_vehicles_the_first_flies_and_nothing_else(router):
    first_session, second_session = router(), router()
    first = VehicleClaim(first_session, PREFIX, [1, 2, 3])
    first.take()
    watcher = VehicleClaim(second_session, PREFIX, [1, 2, 3])
    assert _until(lambda: set(watcher.holders()) == {1, 2, 3})
    second = VehicleClaim(second_session, PREFIX, [3, 4])
    with pytest.raises(VehiclesTaken, match=rf"vehicle\(s\) \[3\] by Zenoh id {first.zid}") as info:
        second.take()
    assert "one gcs per vehicle" in str(info.value)
    assert not second.taken  # it withdrew its own tokens before refusing
    assert _until(lambda: set(VehicleClaim(first_session, PREFIX, [3, 4]).holders()) == set())
    other = VehicleClaim(second_session, PREFIX, [4, 5])  # vehicles nobody flies
    other.take()
    assert other.taken and first.taken


def test_released_or_closed_claims_free_the_vehicles(router):
    first_session, second_session = router(), router()
    first = VehicleClaim(first_session, PREFIX, [1])
    first.take()
    late = VehicleClaim(second_session, PREFIX, [1])
    assert _until(lambda: late.holders() == {1: {first.zid}})
    first.release()
    assert _until(lambda: late.holders() == {})
    late.take()  # now it may fly vehicle 1
    assert late.taken
    crashed_session = router()
    crashed = VehicleClaim(crashed_session, PREFIX, [2])
    crashed.take()
    assert _until(lambda: VehicleClaim(second_session, PREFIX, [2]).holders() == {2: {crashed.zid}})
    crashed_session.close()  # a ground controller that dies: its socket closes, its tokens go at once
    assert _until(lambda: VehicleClaim(second_session, PREFIX, [2]).holders() == {})


def test_plant_presence_counts_a_loss_even_when_the_token_is_back_before_anyone_looks(router):
    """PlantPresence.losses: the ground controller polls ``ready`` once a cycle, and a router restarted
    in 0.8 s took the plant's token away and back while it waited (tests/test_multihost.py)."""
    plant_session, gcs_session = router(), router()
    alive = zenoh_link.keys(PREFIX).alive
    presence = zenoh_link.PlantPresence(gcs_session, PREFIX)
    token = plant_session.liveliness().declare_token(alive)
    assert _until(lambda: presence.ready)
    assert presence.losses == 0
    token.undeclare()
    token = plant_session.liveliness().declare_token(alive)
    assert _until(lambda: presence.losses == 1 and presence.ready)
    presence.close()
