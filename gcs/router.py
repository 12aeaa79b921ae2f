"""``gcs router``: a Zenoh router for hosts that cannot reach each other as peers (README "Deployment").

The plant and every ground controller then run in client mode and connect to it. ``zenohd`` is
the router a deployment would normally run; none is installed here and no package of it exists
on the registries reachable from these machines, so the ground controller's own command can host
one: a Zenoh session opened in router mode routes between its clients as ``zenohd`` does (it has
no plugins, no REST, no storage: none is needed to route samples and liveliness tokens).
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass

from protocol import zenoh_link


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple = ("tcp/0.0.0.0:7447",)
    config_file: str | None = None   # a zenohd-style JSON5 file (its mode is forced to router)


def run_router(config: RouterConfig, announce=print, stop: threading.Event | None = None) -> int:
    """Route until SIGTERM, SIGINT (KeyboardInterrupt) or ``stop``; ``announce`` is told the locators
    it listens on (a port 0 given is the port the system chose). Returns the exit code."""
    import zenoh

    stop = stop or threading.Event()
    # SIGTERM is how a service manager (systemd, docker stop) ends it: a clean close tells the
    # clients at once (they start reconnecting) instead of leaving them to their lease timeout.
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set()) \
        if threading.current_thread() is threading.main_thread() else None
    try:
        session = zenoh.open(zenoh_link.router_config(list(config.listen), config.config_file))
    except zenoh.ZError as exc:
        print(f"gcs router: cannot listen on {', '.join(config.listen)}: {exc}")
        return 2
    try:
        locators = zenoh_link.router_locators(session)
        announce(f"gcs router: Zenoh router {session.info.zid()} listening on {', '.join(locators) or config.listen}")
        try:
            while not stop.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
    finally:
        session.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0
