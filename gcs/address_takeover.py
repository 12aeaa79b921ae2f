"""A vehicle heard from a new address on a UDP socket: followed there only once that address answers.

On a UDP socket, a vehicle's replies go to the address it was last heard from. A second address
claiming its system id is, most of the time, something else: two vehicles set to one MAV_SYSID, a
stray SITL, a hostile sender. Its packets are dropped and counted. But a vehicle that restarts
(a SITL relaunched, a companion computer's mavlink-router restarted) comes back from a new source
port, and must be followed there.

The old address's silence alone does not tell the two apart. Our own reads stall (a busy host):
after a 1 s stall the first packet read with a vehicle's system id may be anybody's, and a sender
that keeps repeating a vehicle's system id is always there when the vehicle pauses. Taking the new
address on silence once moved three vehicles to a fuzzer's socket in flight, whose forged
``time_boot_ms`` then moved the flight's clock by 6 days (tests/test_fuzz.py, 2026-12-23).

So the new address is challenged, as ArduPilot's own TIMESYNC requests are: ArduPilot stamps its
request's ``ts1`` with its system id added and takes a reply only if its ``ts1`` is the one it sent
(``GCS_MAVLINK::timesync_timestamp_ns`` and ``handle_timesync``, libraries/GCS_MAVLink/GCS_Common.cpp).
Once the vehicle's address has been silent for :data:`SOURCE_TAKEOVER_S`, a packet from another
address with its system id earns that address a TIMESYNC request whose ``ts1`` is a random number.
Every autopilot answers a TIMESYNC request at once with ``ts1`` echoed (ArduPilot
``GCS_MAVLINK::handle_timesync``; PX4 ``MavlinkTimesync::handle_message``,
src/modules/mavlink/mavlink_timesync.cpp), on the link it came in on. Only the address whose answer
carries that number becomes the vehicle's, and only if the old address stayed silent meanwhile
(a packet from it cancels every challenge). Until then the new address's packets are dropped and
counted as foreign. A sender that cannot read what we send it cannot answer; one that can (on the
path, or on this host) can pose as a vehicle anyway without MAVLink signing (README "Security").
A vehicle that does not answer TIMESYNC keeps the first address it was heard from.
"""

from __future__ import annotations

import secrets
from collections import deque
from dataclasses import dataclass, field

# The vehicle's address must have been silent this long before another address is even challenged.
SOURCE_TAKEOVER_S = 1.0
# A challenged address is sent a new request at most this often (its packets keep coming meanwhile).
CHALLENGE_RESEND_S = 0.5
# Challenges remembered per vehicle, and new ones sent per second at most: a sender posing from many
# ports (or forging their source addresses) can neither grow this nor use us to send a datagram for
# each of its own.
CHALLENGES_KEPT = 8


@dataclass
class Challenge:
    ts1: int  # the random ts1 sent; the answer must carry it
    sent_ns: int


@dataclass
class AddressTakeover:
    """One vehicle's pending challenges, by address; and how many were sent and answered."""

    pending: dict = field(default_factory=dict)  # address -> Challenge
    sent: int = 0
    answered: int = 0
    opened_ns: deque = field(default_factory=lambda: deque(maxlen=CHALLENGES_KEPT))  # when the last ones were made

    def old_address_heard(self) -> None:
        """The vehicle is alive where it was: no other address is taken on an answer already sent."""
        self.pending.clear()

    def challenge_due(self, address, arrival_ns: int) -> int | None:
        """The ts1 to send ``address`` now (a new challenge, or the old one again), or None if one went
        out to it less than CHALLENGE_RESEND_S ago, or CHALLENGES_KEPT new ones in the last second."""
        challenge = self.pending.get(address)
        if challenge is not None and arrival_ns - challenge.sent_ns < CHALLENGE_RESEND_S * 1e9:
            return None
        if challenge is None:
            if len(self.opened_ns) == CHALLENGES_KEPT and arrival_ns - self.opened_ns[0] < 1e9:
                return None
            self.opened_ns.append(arrival_ns)
            if len(self.pending) >= CHALLENGES_KEPT:
                del self.pending[next(iter(self.pending))]  # the oldest
            challenge = Challenge(secrets.randbits(62) + 1, arrival_ns)
            self.pending[address] = challenge
        challenge.sent_ns = arrival_ns
        self.sent += 1
        return challenge.ts1

    def answers(self, address, msg) -> bool:
        """Whether ``msg`` from ``address`` is the TIMESYNC answer to the challenge sent there."""
        challenge = self.pending.get(address)
        if challenge is None or msg.get_type() != "TIMESYNC" or msg.tc1 == 0 or msg.ts1 != challenge.ts1:
            return False
        self.pending.clear()
        self.answered += 1
        return True
