"""The end of a flight as a unit, no sockets (gcs/landing.py EndSequence): the return begins at the
trajectory's end or on Ctrl-C, the vehicles are disarmed only with the payload within 5 cm of the
stand and slower than 0.2 m/s, held over it up to ``land_wait`` otherwise, and disarmed then all
the same, saying the payload will drop."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from gcs import landing
from gcs.landing import LANDING_SPEED_M_S, LANDING_TOLERANCE_M, EndSequence
from gcs.trajectory import ReturnToRest, Then, figure_eight

STAND = np.array([1.0, 4.8, 0.0])


class Ending(EndSequence):
    """The loop's attributes EndSequence uses, and nothing else."""

    def __init__(self, **config):
        self.config = SimpleNamespace(**{"duration_s": 20.0, "return_s": 4.0, "hold_s": 1.0, "land_wait_s": 10.0,
                                         **config})
        self.trajectory = figure_eight()
        self.stand = STAND.copy()
        self.estimate = None
        self.ending = self.return_requested = self.waiting_over_stand = False
        self.disarm_at = None
        self.links, self.ids, self.counts = object(), [1, 2, 3], {}
        self.said = []

    def _say(self, t, text, error=False):
        self.said.append((t, text, error))

    def payload_at(self, offset_m: float, speed_m_s: float = 0.0) -> None:
        self.estimate = (0.0, SimpleNamespace(x0=STAND + [0.0, 0.0, -offset_m], v0=np.array([speed_m_s, 0.0, 0.0])))


@pytest.fixture
def disarms(monkeypatch):
    calls = []
    monkeypatch.setattr(landing, "disarm_all", lambda links, ids: calls.append(list(ids)) or [])
    return calls


def test_the_return_starts_at_the_trajectorys_end_and_goes_to_the_stand(disarms):
    end = Ending()
    assert end._end_sequence(19.99) is False and not end.ending
    assert end._end_sequence(20.0) is False
    assert end.ending and end.disarm_at == 25.0  # 4 s back, 1 s held
    assert isinstance(end.trajectory, Then) and isinstance(end.trajectory.second, ReturnToRest)
    np.testing.assert_allclose(end.trajectory.at(24.0).position, STAND, atol=1e-12)
    assert disarms == [] and end.said == []


def test_ctrl_c_ends_the_trajectory_where_it_is(disarms):
    end = Ending()
    end.return_requested = True
    assert end._end_sequence(7.5) is False
    assert end.ending and end.disarm_at == 12.5 and end.trajectory.switch_s == 7.5
    assert "trajectory ended at 7.50 s (interrupted)" in end.said[0][1]


@pytest.mark.parametrize("offset, speed, over", [
    (0.0, 0.0, True), (LANDING_TOLERANCE_M * 0.9, 0.0, True), (LANDING_TOLERANCE_M * 1.1, 0.0, False),
    (0.0, LANDING_SPEED_M_S * 0.9, True), (0.0, LANDING_SPEED_M_S * 1.1, False)])
def test_the_payload_is_over_the_stand_within_5_cm_and_below_0_2_m_s(offset, speed, over):
    end = Ending()
    end.payload_at(offset, speed)
    assert end._over_stand() is over
    assert Ending()._stand_offset() == float("inf")  # no estimate yet: never over the stand


def test_disarmed_at_once_when_settled_on_the_stand(disarms):
    end = Ending()
    end._end_sequence(20.0)
    end.payload_at(0.01, 0.05)
    assert end._end_sequence(24.99) is False and disarms == []  # still returning
    assert end._end_sequence(25.0) is True and disarms == [[1, 2, 3]]
    assert end._end_sequence(25.005) is True and disarms == [[1, 2, 3]]  # once: then it waits for the plant's word
    assert end.said == []


def test_held_over_the_stand_until_it_settles_then_disarmed(disarms):
    end = Ending()
    end._end_sequence(20.0)
    end.payload_at(0.2)
    assert end._end_sequence(25.0) is False and end._end_sequence(30.0) is False and disarms == []
    assert [text for _, text, _ in end.said] == ["payload not settled on the stand yet; holding over it up to 10 s "
                                                 "before disarming"]  # said once
    end.payload_at(0.02)
    assert end._end_sequence(30.005) is True and disarms == [[1, 2, 3]]


def test_after_land_wait_disarmed_all_the_same_saying_it_will_drop(disarms):
    end = Ending(land_wait_s=3.0)
    end._end_sequence(20.0)
    end.payload_at(0.3)
    assert end._end_sequence(27.99) is False and disarms == []
    assert end._end_sequence(28.0) is True and disarms == [[1, 2, 3]]
    t, text, error = end.said[-1]
    assert error and text == "disarming with the payload 0.30 m from the stand: it will drop"


def test_a_disarm_the_vehicles_refuse_is_logged_not_raised(monkeypatch, caplog):
    from gcs.vehicles import VehicleError

    def refuse(links, ids):
        raise VehicleError("vehicle 2 refused to disarm: DENIED")

    monkeypatch.setattr(landing, "disarm_all", refuse)
    end = Ending()
    end._disarm_all()
    assert "vehicle 2 refused to disarm" in caplog.text and end.counts == {}
    monkeypatch.setattr(landing, "disarm_all", lambda links, ids: [2])
    end._disarm_all()
    assert end.counts == {"forced_disarms": 1}
