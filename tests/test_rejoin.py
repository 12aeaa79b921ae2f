"""The rejoin of a lost PX4 (gcs.rejoin) as a state machine, without sockets: the flight loop's lost-vehicle,
rejoin and end-sequence mixins on stand-in links whose vehicles answer mode commands as a PX4 does
(``Commander::handle_command``: ACCEPTED and the mode in the next HEARTBEAT) or refuse them. The flights
themselves, emulated and on the real firmware: tests/test_faults.py, tests/test_firmware_in_the_loop.py."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from gcs.autopilots.px4 import PX4
from gcs.control import Controller
from gcs.flight import FlyConfig
from gcs.internal_forces import null_space_projector
from gcs.landing import EndSequence
from gcs.lost_vehicles import LostVehicleHold
from gcs.rejoin import INTERNAL_FADE_S, PRESTREAM_S, REJOIN_AFTER_S, REJOIN_GIVE_UP_S, LostVehicleRejoin
from gcs.trajectory import Hover
from gcs.vehicles import RESULT_NAMES, VehicleLinks, VehicleTelemetry
from protocol import zenoh_link
from protocol.mavlink_link import PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, mavlink, px4_custom_mode
from protocol.system import load_system

SYSTEM = load_system("lee2014_px4")
HOLD = px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER)
OFFBOARD = px4_custom_mode(PX4_OFFBOARD, 0)
PERIOD_S = 0.005


def held_links(system, spread_n: float = 3.0) -> np.ndarray:
    """Link directions (n, 3) NED of a level payload at rest whose links share its weight with internal
    forces (of a null-space vector of P) pulling ``spread_n`` N outwards, as vehicles that stopped apart:
    not the minimum-norm allocation's directions."""
    p = system.allocation
    weight = np.concatenate([-system.payload_mass * system.gravity * np.array([0.0, 0.0, 1.0]), np.zeros(3)])
    outwards = system.attach * [1.0, 1.0, 0.0]
    outwards = spread_n * outwards / np.linalg.norm(outwards, axis=1)[:, None]
    internal = null_space_projector(system) @ outwards.ravel()
    mu = (np.linalg.pinv(p) @ weight + internal).reshape(system.n, 3)
    return -mu / np.linalg.norm(mu, axis=1)[:, None]


class Vehicles:
    """Stand-in for gcs.vehicles.VehicleLinks: three armed PX4s in Hold that answer DO_SET_MODE at once,
    ACCEPTED, or ``refuse[vid]`` for the modes in ``refused_modes``. ``second_ack[vid]``: as PX4, the
    MAVLink receiver's ACCEPTED at once, then the commander's own answer (that result) a few cycles
    later. ``ignores_hold``: an ACCEPTED Hold that does not take. A vehicle's mode (``modes``) is seen
    only in a HEARTBEAT: one asked for (REQUEST_MESSAGE) or its 1 Hz beat, except from those in
    ``no_heartbeats`` (a lossy radio)."""

    def __init__(self):
        now = time.monotonic_ns()
        self.vehicles = {vid: VehicleTelemetry(vid, custom_mode=HOLD, armed=True, last_heartbeat_ns=now) for vid in (1, 2, 3)}
        self.modes = {vid: HOLD for vid in (1, 2, 3)}  # what each flies
        self.sent: list[tuple] = []  # (vehicle, (main, sub)) of each DO_SET_MODE
        self.refuse: dict[int, int] = {}
        self.refused_modes = {(PX4_OFFBOARD, 0)}
        self.second_ack: dict[int, int] = {}
        self.ignores_hold: set[int] = set()
        self.later: list[list] = []  # [cycles to go, vehicle, result, mode]
        self.no_heartbeats: set[int] = set()
        self.cycles = 0

    def send_command(self, vid, command, *params):
        assert command == mavlink.MAV_CMD_DO_SET_MODE and params[0] == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = (int(params[1]), int(params[2]))
        self.sent.append((vid, mode))
        result = self.refuse.get(vid, mavlink.MAV_RESULT_ACCEPTED) if mode in self.refused_modes else 0
        if vid in self.second_ack:
            self._answer(vid, mavlink.MAV_RESULT_ACCEPTED, None)
            self.later.append([3, vid, self.second_ack[vid], mode])
        else:
            self._answer(vid, result, mode)

    def _answer(self, vid, result, mode):
        self.vehicles[vid].acks[mavlink.MAV_CMD_DO_SET_MODE] = (result, time.monotonic_ns())
        if result == mavlink.MAV_RESULT_ACCEPTED and mode is not None:
            if not (vid in self.ignores_hold and mode == (PX4_AUTO, PX4_AUTO_LOITER)):
                self.modes[vid] = px4_custom_mode(*mode)

    def cycle(self):
        self.cycles += 1
        for entry in list(self.later):
            entry[0] -= 1
            if entry[0] == 0:
                self.later.remove(entry)
                self._answer(*entry[1:])
        if self.cycles % 200 == 0:  # 1 Hz at 200 cycles a second
            for vid in self.vehicles:
                self.heartbeat(vid)

    def heartbeat(self, vid):
        if vid not in self.no_heartbeats:
            v = self.vehicles[vid]
            v.custom_mode, v.last_heartbeat_ns = self.modes[vid], time.monotonic_ns()

    def request_message(self, vid, message_id):
        assert message_id == 0  # a HEARTBEAT, at once
        self.heartbeat(vid)

    send_mode = VehicleLinks.send_mode  # the real ones, on this stand-in's send_command and acks
    mode_answer_since = VehicleLinks.mode_answer_since

    def refusal(self, vid, result):
        return RESULT_NAMES[result]


class Loop(LostVehicleHold, LostVehicleRejoin, EndSequence):
    """The state gcs.loop.FlightLoop keeps for these mixins, after vehicle 2 was lost at 5 s and 1 and 3
    handed to Hold."""

    def __init__(self, **config):
        self.config = FlyConfig(system=SYSTEM, lost_after_s=1.0, **config)
        self.system, self.last_phase = SYSTEM, zenoh_link.PHASE_FLYING
        self.ids = [1, 2, 3]
        self.links = Vehicles()
        self.autopilots = {vid: PX4() for vid in self.ids}
        self.full_ctrl = Controller(SYSTEM)
        self.ctrl = self.full_ctrl.degraded([1])
        self.lost, self.autopilot_hold, self.hold_confirmed = {2}, [1, 3], {1, 3}
        self.lost_force = np.zeros((1, 3))
        self.back_since, self.back_reported, self.rejoin, self.rejoins_given_up = {}, set(), None, 0
        self.held_wait_said = False
        self.return_requested = self.end_held_requested = self.ending = False
        self.disarm_at = None
        self.ahead = "prepared"
        self.stand = np.array([0.0, 4.2, -0.5])
        self.held_at = np.array([0.95, -4.1, -0.54])
        self.estimate = (11.0, SimpleNamespace(x0=self.held_at, R0=np.eye(3), q=held_links(SYSTEM)))
        self.internal = None
        self.trajectory = Hover(position=tuple(self.held_at + 0.3))  # the payload law's hold, not where it hangs
        self.lost_events = [dict(vehicles=[2], at_s=5.0, remaining=[1, 3])]
        self.counts = dict(hold_commands=0, rejoin_commands=0)
        self.hold_commanded_at, self.hold_first_sent_ns, self.hold_refusals, self.handed_at = {}, {}, set(), 5.0
        self.events: list[tuple] = []

    def _say(self, t, text, error=False):
        self.events.append((round(t, 3), text))

    def fly(self, until_s: float, silent=(), t0: float = 11.0, silent_for_s: float = 5.0):
        """Control cycles from ``t0``: every vehicle's telemetry fresh, or ``silent_for_s`` old for those in ``silent``."""
        t = t0
        while t < until_s:
            ages = {f"vehicle {vid}": (silent_for_s if vid in silent else 0.0) for vid in self.ids}
            self.links.cycle()
            self._check_lost(t, ages)
            self._check_rejoin(t, ages)
            t = round(t + PERIOD_S, 6)
        return t


def test_the_rejoin_commands_hold_then_streams_the_full_law_then_offboard_for_all_and_returns_home():
    loop = Loop()
    loop.return_requested = True  # a Ctrl-C before the loss: once rejoined, the next one goes on with the return
    loop.fly(11.0 + REJOIN_AFTER_S)
    assert loop.links.sent == [] and loop.rejoin is None  # back, but not for long enough yet
    loop.fly(12.0 + 0.1, t0=12.0)
    assert loop.links.sent == [(2, (PX4_AUTO, PX4_AUTO_LOITER))]  # the one that came back first
    assert loop.lost == {2} and loop.ctrl.lost == (1,)  # nothing streamed to it before its Hold is its own
    loop.fly(12.25, t0=12.1)
    assert loop.rejoin.step == "prestream"
    assert loop.lost == set() and loop.ctrl is loop.full_ctrl and loop.lost_force is None and loop.ahead is None
    assert loop.trajectory == Hover(position=tuple(loop.held_at), yaw_rad=0.0)  # held where it is, not at the hold
    assert loop.links.sent == [(2, (PX4_AUTO, PX4_AUTO_LOITER))]
    # taken over where the links hang: internal forces held in full until the OFFBOARD command
    held = loop.internal.at(12.25)
    assert np.abs(SYSTEM.allocation @ held.ravel()).max() < 1e-9 and np.abs(held).max() > 1.0
    t = loop.fly(12.2 + PRESTREAM_S + 0.02, t0=12.25)
    offboard_at = loop.internal.start_s
    assert offboard_at == pytest.approx(12.2 + PRESTREAM_S, abs=0.011)  # faded from the OFFBOARD command on
    np.testing.assert_allclose(loop.internal.at(offboard_at + INTERNAL_FADE_S / 2), held / 2, atol=1e-12)
    assert loop.internal.at(offboard_at + INTERNAL_FADE_S) is None
    assert sorted(loop.links.sent[1:]) == [(1, (PX4_OFFBOARD, 0)), (2, (PX4_OFFBOARD, 0)), (3, (PX4_OFFBOARD, 0))]
    assert loop.rejoin is None and loop.autopilot_hold == [] and loop.ending  # all in OFFBOARD: the return
    distance = np.linalg.norm(loop.held_at - loop.stand)
    duration = loop.disarm_at - loop.config.hold_s - loop.lost_events[0]["rejoined_at_s"]
    assert duration == pytest.approx(2.4609375 * distance / 1.5)  # the move's peak speed 1.5 m/s
    np.testing.assert_allclose(loop.trajectory.at(t + duration).position, loop.stand, atol=1e-9)
    np.testing.assert_allclose(loop.trajectory.at(t).position, loop.held_at, atol=1e-9)
    assert loop.lost_events[0]["rejoin_commands"] == 4 and "rejoin_given_up" not in loop.lost_events[0]
    assert not loop.return_requested


def test_a_refused_offboard_is_reported_resent_and_the_rejoin_given_up_with_hold_for_all_and_never_tried_again():
    loop = Loop()
    loop.links.refuse[3] = mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # "Switching to Offboard is currently not available"
    offboard_at = 12.0 + 0.2 + PRESTREAM_S
    loop.fly(offboard_at + REJOIN_GIVE_UP_S + 0.1)
    refusals = [text for _, text in loop.events if "refused" in text]
    assert refusals == ["vehicle 3: mode command refused in rejoin step 'offboard': temporarily rejected"]
    to_3 = [mode for vid, mode in loop.links.sent if vid == 3]
    assert to_3.count((PX4_OFFBOARD, 0)) == pytest.approx(REJOIN_GIVE_UP_S / 0.5, abs=1)  # resent every 0.5 s
    assert to_3[-1] == (PX4_AUTO, PX4_AUTO_LOITER)  # given up: back to Hold, every vehicle
    assert {vid for vid, mode in loop.links.sent[-3:]} == {1, 2, 3}
    assert all(loop.links.vehicles[vid].custom_mode == HOLD for vid in (1, 2, 3))
    assert loop.lost == {2} and loop.ctrl.lost == (1,) and loop.autopilot_hold == [1, 3] and not loop.ending
    assert loop.internal is None  # the full law's entry, gone with it
    assert "not confirmed" in loop.lost_events[0]["rejoin_given_up"]
    sent = len(loop.links.sent)
    loop.fly(30.0, t0=20.0)  # the link still up: one try a flight
    assert loop.rejoin is None and len(loop.links.sent) == sent


def test_a_vehicle_silent_again_before_the_stream_gives_the_rejoin_up_with_nothing_changed():
    loop = Loop()
    loop.links.refused_modes = set()
    loop.fly(12.1)  # Hold commanded to vehicle 2
    loop.fly(12.15, t0=12.1, silent={2})
    assert loop.rejoin is None and loop.lost == {2} and loop.autopilot_hold == [1, 3] and loop.ctrl.lost == (1,)
    assert loop.links.sent == [(2, (PX4_AUTO, PX4_AUTO_LOITER))]  # no Hold to all: nobody left it
    assert "silent again" in loop.lost_events[0]["rejoin_given_up"]


def test_a_vehicle_silent_again_in_offboard_is_lost_again_and_the_others_handed_to_hold():
    loop = Loop()
    loop.links.refuse[3] = mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # the OFFBOARD step stays open
    t = loop.fly(12.8)
    loop.fly(t + 1.1, t0=t, silent={2})
    assert loop.rejoin is None and loop.lost == {2} and loop.autopilot_hold == [1, 3]
    assert len(loop.lost_events) == 2 and loop.lost_events[1]["vehicles"] == [2]
    assert loop.links.sent[-2:] == [(1, (PX4_AUTO, PX4_AUTO_LOITER)), (3, (PX4_AUTO, PX4_AUTO_LOITER))]


@pytest.mark.parametrize("why", ["no_rejoin", "interrupted"])
def test_no_rejoin_with_no_rejoin_or_after_ctrl_c(why):
    loop = Loop(rejoin=why != "no_rejoin")
    loop.end_held_requested = why == "interrupted"
    loop.fly(20.0)
    assert loop.links.sent == [] and loop.rejoin is None and loop.lost == {2}


@pytest.mark.parametrize("disarm_sent", [False, True])
def test_a_px4_lost_in_the_return_hands_the_others_to_hold_unless_the_disarm_is_out(disarm_sent):
    """On the degraded law the return crashes as any of its holds does (emulated px4, 6 s figure-eight, vehicle 2
    cut 1 s into the return and lost at 8.0 s: crashed at 11.8 s; handed over: held, 2026-12-25). Once the
    disarm is sent there is nothing to hand over."""
    loop = Loop()
    loop.lost, loop.autopilot_hold, loop.hold_confirmed, loop.lost_events = set(), [], set(), []
    loop.ctrl = loop.full_ctrl
    loop.ending, loop.disarm_at = True, (None if disarm_sent else 11.0)
    loop.fly(8.1, t0=8.0, silent={2})
    [lost] = loop.lost_events
    assert lost["vehicles"] == [2] and loop.ctrl.lost == (1,)
    if disarm_sent:
        assert loop.links.sent == [] and loop.autopilot_hold == [] and lost["action"].startswith("none")
    else:
        assert sorted(loop.links.sent) == [(1, (PX4_AUTO, PX4_AUTO_LOITER)), (3, (PX4_AUTO, PX4_AUTO_LOITER))]
        assert loop.autopilot_hold == [1, 3] and "handed to their autopilots' hold" in lost["action"]


def test_a_refused_hold_is_reported_once_and_resent():
    loop = Loop()
    loop.lost, loop.autopilot_hold, loop.hold_confirmed, loop.lost_events = set(), [], set(), []
    loop.ctrl = loop.full_ctrl
    for vid, v in loop.links.vehicles.items():
        v.custom_mode = loop.links.modes[vid] = OFFBOARD
    loop.links.refuse[3], loop.links.refused_modes = mavlink.MAV_RESULT_DENIED, {(PX4_AUTO, PX4_AUTO_LOITER)}
    t = loop.fly(6.01, t0=6.0, silent={2})  # lost at once (5 s silent), 1 and 3 commanded Hold
    for _ in range(400):  # 2 s of cycles handing them over
        loop._keep_handing_to_hold(t)
        t = round(t + PERIOD_S, 6)
    assert [text for _, text in loop.events if "refused" in text] == ["vehicle 3 refused Hold: denied"]
    assert loop.hold_confirmed == {1} and [vid for vid, _ in loop.links.sent].count(3) == 5  # every 0.5 s


def test_an_accepted_hold_then_refused_by_px4s_commander_streams_nothing_and_the_rejoin_is_given_up():
    """PX4's MAVLink receiver says ACCEPTED at once and its commander its own result after: the ACCEPTED
    must stand ACK_SETTLE_S before the stream, or a refused Hold would let the failsafe's clear."""
    loop = Loop()
    loop.links.second_ack[2] = mavlink.MAV_RESULT_DENIED
    loop.fly(12.0 + REJOIN_GIVE_UP_S + 0.1)
    assert loop.lost == {2} and loop.ctrl.lost == (1,)  # never streamed to
    assert "vehicle 2: mode command refused in rejoin step 'hold': denied" in [text for _, text in loop.events]
    assert "not confirmed" in loop.lost_events[0]["rejoin_given_up"]


def test_offboard_is_confirmed_only_by_a_heartbeat_sent_after_the_command():
    """Vehicle 2's last HEARTBEAT, from before its loss, showed OFFBOARD; none reach us since (a lossy
    radio), so nothing confirms its switch: resent, and given up at REJOIN_GIVE_UP_S."""
    loop = Loop()
    loop.links.vehicles[2].custom_mode = OFFBOARD
    loop.links.no_heartbeats = {2}
    loop.fly(12.0 + 0.2 + PRESTREAM_S + 3.0)
    assert loop.rejoin is not None and loop.rejoin.step == "offboard" and not loop.ending  # not on the old one
    assert [mode for vid, mode in loop.links.sent if vid == 2].count((PX4_OFFBOARD, 0)) >= 5  # resent
    loop.fly(12.0 + 0.2 + PRESTREAM_S + REJOIN_GIVE_UP_S + 0.1, t0=12.0 + 0.2 + PRESTREAM_S + 3.0)
    assert loop.rejoin is None and "not confirmed" in loop.lost_events[0]["rejoin_given_up"]


def test_a_hold_that_did_not_take_shows_in_the_streams_heartbeat_and_offboard_comes_for_all_at_once():
    loop = Loop()
    loop.links.modes[2] = OFFBOARD  # its failsafe cleared (as PX4's does with the offboard signal back)
    loop.links.ignores_hold = {2}
    loop.fly(12.3)
    assert loop.lost_events[0]["rejoined_at_s"] < 12.2 + PRESTREAM_S  # OFFBOARD for all at once, not after 0.5 s
    assert any("in OFFBOARD before the command" in text for _, text in loop.events)


def test_a_pilots_land_in_the_stream_step_gives_the_rejoin_up_and_vehicle_1_gets_no_hold():
    loop = Loop()
    t = loop.fly(12.3)
    assert loop.rejoin.step == "prestream"
    loop.links.modes[1] = px4_custom_mode(PX4_AUTO, 6)  # AUTO.LAND, from the pilot
    loop.links.heartbeat(1)
    sent = len(loop.links.sent)
    t = loop.fly(t + 0.01, t0=t)
    assert loop.rejoin is None and "[1] not armed or out of Hold" in loop.lost_events[0]["rejoin_given_up"]
    assert sorted(loop.links.sent[sent:]) == [(2, (PX4_AUTO, PX4_AUTO_LOITER)), (3, (PX4_AUTO, PX4_AUTO_LOITER))]
    for _ in range(400):  # 2 s of the hold's resends: none to vehicle 1
        loop._keep_handing_to_hold(t)
        t = round(t + PERIOD_S, 6)
    assert 1 not in [vid for vid, _ in loop.links.sent[sent:]]


def test_the_rejoin_waits_for_the_others_holds_to_be_confirmed_and_does_not_count_that():
    loop = Loop()
    loop.hold_confirmed = {1}  # vehicle 3's HEARTBEAT has not shown its Hold yet
    loop.fly(14.0)
    assert loop.links.sent == [] and loop.rejoins_given_up == 0
    loop.hold_confirmed.add(3)
    loop.fly(14.1, t0=14.0)
    assert loop.links.sent == [(2, (PX4_AUTO, PX4_AUTO_LOITER))]


def test_a_keeps_handing_to_hold_needs_a_heartbeat_from_after_the_command():
    """Vehicles 1 and 3 showed Hold in a HEARTBEAT before the handover (say, a Hold they had since left):
    only one sent after the command confirms it; vehicle 3's never comes, and its command is resent."""
    loop = Loop()
    loop.lost, loop.autopilot_hold, loop.hold_confirmed, loop.lost_events = set(), [], set(), []
    loop.ctrl = loop.full_ctrl
    loop.links.modes = {1: OFFBOARD, 2: OFFBOARD, 3: OFFBOARD}  # flying; their last HEARTBEATs said Hold
    loop.links.no_heartbeats = {3}
    t = loop.fly(6.01, t0=6.0, silent={2})
    for _ in range(400):
        loop._keep_handing_to_hold(t)
        t = round(t + PERIOD_S, 6)
    assert loop.hold_confirmed == {1} and [vid for vid, _ in loop.links.sent].count(3) == 5


@pytest.mark.parametrize("confirmed, handed_at, at, over", [
    ({1, 3}, 18.5, 19.0, True),  # at its time, both confirmed
    ({1}, 18.5, 19.0, False),  # vehicle 3 not yet: up to HELD_END_AFTER_S after the handover
    ({1}, 18.5, 20.5, True),
    ({1, 3}, 5.0, 18.0, False),  # before its time
])
def test_a_held_flight_ends_at_its_time_once_each_hold_is_confirmed(confirmed, handed_at, at, over):
    loop = Loop(rejoin=False)  # 20 s trajectory, 4 s return, 1 s hold: due at 25 s; here as if due at 19 s
    loop.config.duration_s = 14.0
    loop.hold_confirmed, loop.handed_at = set(confirmed), handed_at
    assert loop._held_flight_over(at) == over


@pytest.mark.parametrize("why_not", [None, "given up", "ctrl-c", "no wait"])
def test_a_held_flight_that_could_still_rejoin_waits_past_its_time_for_the_link(why_not):
    """Due at 19 s (as above): with vehicle 2 still lost and a rejoin possible it waits --held-wait more
    (said once), unless the rejoin was given up, Ctrl-C asked for the end, or the wait is 0."""
    loop = Loop(held_wait_s=0.0 if why_not == "no wait" else 30.0)
    loop.config.duration_s = 14.0
    if why_not == "given up":
        loop.rejoins_given_up = 1
    elif why_not == "ctrl-c":
        loop.end_held_requested = True
    assert loop._held_flight_over(18.9) == (why_not == "ctrl-c")  # Ctrl-C ends it at once
    if why_not is not None:
        assert loop._held_flight_over(19.0) and not loop.events
        return
    assert not loop._held_flight_over(19.0) and not loop._held_flight_over(48.9)
    assert loop._held_flight_over(49.0)
    [(at, said)] = loop.events
    assert at == 19.0 and "waiting up to 30 s for vehicle(s) [2]" in said


@pytest.mark.parametrize("change", ["landing", "rebooted"])
def test_no_rejoin_over_a_mode_the_pilot_chose_or_a_vehicle_not_armed(change):
    loop = Loop()
    if change == "landing":
        loop.links.modes[1] = loop.links.vehicles[1].custom_mode = px4_custom_mode(PX4_AUTO, 6)  # AUTO.LAND, the pilot's
    else:
        loop.links.vehicles[2].armed = False  # it came back after a reboot
    loop.fly(14.0)
    assert loop.links.sent == [] and loop.rejoin is None and loop.rejoins_given_up == 1
    why = loop.lost_events[0]["rejoin_given_up"]
    assert f"[{1 if change == 'landing' else 2}] not armed or out of Hold" in why, why


def test_a_short_gap_in_the_hold_step_is_ridden_through_and_silence_in_the_stream_is_a_loss_again():
    loop = Loop()
    loop.links.second_ack[2] = 0  # ACCEPTED twice: the step takes ACK_SETTLE_S at least
    t = loop.fly(12.05)
    t = loop.fly(12.35, t0=t, silent={2}, silent_for_s=0.3)  # a radio's gap, shorter than lost_after_s
    assert loop.rejoin is not None and loop.rejoins_given_up == 0
    t = loop.fly(12.5, t0=t)
    assert loop.rejoin.step == "prestream" and loop.lost == set()
    loop.fly(t + 0.1, t0=t, silent={2})  # now silent for lost_after_s, before OFFBOARD was commanded: lost again
    assert loop.rejoin is None and loop.lost == {2} and loop.ctrl.lost == (1,) and loop.autopilot_hold == [1, 3]
    assert "lost again" in loop.lost_events[0]["rejoin_given_up"] and len(loop.lost_events) == 2
    assert loop.rejoins_given_up == 1
    sent = len(loop.links.sent)
    loop.fly(20.0, t0=13.0)  # back again for good: one try a flight
    assert loop.rejoin is None and (PX4_OFFBOARD, 0) not in [mode for _, mode in loop.links.sent[sent:]]
    assert (PX4_OFFBOARD, 0) not in [mode for _, mode in loop.links.sent]


def test_links_that_do_not_hang_as_at_rest_are_taken_over_with_the_laws_own_directions_and_said():
    loop = Loop()
    q = held_links(SYSTEM)
    q[1] = -q[1]  # link 2 as if it pushed: no tensions hold the payload with these directions
    loop.estimate = (11.0, SimpleNamespace(x0=loop.held_at, R0=np.eye(3), q=q))
    loop.fly(12.25)
    assert loop.rejoin.step == "prestream" and loop.internal is None
    assert any("do not hang as a payload at rest" in text for _, text in loop.events)
