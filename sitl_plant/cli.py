"""``sitl-plant``: run the simulated vehicles, payload and links (see README.md for defaults)."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from protocol.mavlink_link import DEFAULT_GCS_PORT, PortInUseError
from protocol.mavlink_signing import KEY_ENV, SigningKeyError, load_key
from protocol.state import resting_state
from protocol.system import load_system
from protocol import zenoh_link

from .firmware import parse_firmware
from .firmware.fleets import FirmwareFailed
from .link_guard import DEFAULT_GCS_SYSTEM_ID
from .server import PlantConfig, run


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return (host or "127.0.0.1", int(port))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-plant", description=__doc__)
    p.add_argument("--system", default="lee2014", help="packaged system name or TOML path (default lee2014)")
    p.add_argument("--autopilot", default=None,
                   help="ideal, ardupilot or px4, or one per vehicle comma-separated (default: the system description's)")
    p.add_argument("--gcs", default=f"127.0.0.1:{DEFAULT_GCS_PORT}", type=_address,
                   help="where vehicles send telemetry until a ground station talks to them (default %(default)s)")
    p.add_argument("--vehicle-ports", default=None,
                   help="comma-separated UDP ports of the vehicles, 0 = any free port (default 14560, 14570, ...)")
    p.add_argument("--physics-rate", type=float, default=1000.0, help="Hz (default 1000)")
    p.add_argument("--telemetry-rate", type=float, default=200.0, help="Hz of attitude/position/Zenoh streams (default 200)")
    p.add_argument("--initial-position", type=float, nargs=3, default=(1.0, 4.8, 0.0), metavar=("N", "E", "D"),
                   help="payload start, m NED (default the paper's 1 4.8 0); links vertical, everything at rest")
    p.add_argument("--ground", type=float, default=None, help="NED z of the ground plane, m (default 0.2 below the start)")
    p.add_argument("--setpoint-timeout", type=float, default=1.0, help="s without a valid setpoint before the failsafe")
    p.add_argument("--lockstep", action="store_true", help="advance one control period per set of setpoints")
    p.add_argument("--lockstep-timeout", type=float, default=None,
                   help="s to wait for setpoints in lockstep before stepping without them "
                        "(default 0.5 with --impair or --firmware, 2 otherwise)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor without --lockstep (default 1)")
    p.add_argument("--vehicle-host", default="127.0.0.1",
                   help="address the vehicles' UDP sockets bind (default %(default)s; 0.0.0.0 or this host's address "
                        "for a ground controller on another host: README Deployment)")
    p.add_argument("--zenoh-mode", default="peer", choices=zenoh_link.MODES,
                   help="peer (default: listen, the ground controller connects) or client (connect to a Zenoh "
                        "router given by --zenoh-connect: README Deployment)")
    p.add_argument("--zenoh-listen", action="append", default=None,
                   help=f"Zenoh endpoint to listen on (default {zenoh_link.DEFAULT_ENDPOINT} in peer mode, none in client mode)")
    p.add_argument("--zenoh-connect", action="append", default=[], help="Zenoh endpoint to connect to (the router's, in client mode)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file (replaces the defaults)")
    p.add_argument("--zenoh-prefix", default=zenoh_link.DEFAULT_PREFIX, help="key prefix (default %(default)s)")
    p.add_argument("--impair", default=None,
                   help="link impairment in simulated time, e.g. delay=20ms,jitter=5ms,loss=10%% (see README)")
    p.add_argument("--firmware", default=None,
                   help="real firmware for every vehicle, or per vehicle comma-separated: ardupilot[=PATH] "
                        "(default ../shared/ardupilot/arducopter), px4[=DIR] (default ../shared/px4), emulated")
    p.add_argument("--firmware-dir", default=None,
                   help="keep the firmwares' working directories (parameters, logs) here (default: a temporary one)")
    p.add_argument("--clock-seed", type=int, default=0,
                   help="seed of the vehicles' own boot clock offsets and drifts (default 0)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help=f"MAVLink 2 signing key file (gcs keygen); default ${KEY_ENV} if set, else no signing. "
                        "With a key, unsigned and wrongly signed messages are dropped (README: Security)")
    p.add_argument("--gcs-sysid", type=int, default=DEFAULT_GCS_SYSTEM_ID,
                   help="system id of the ground station the vehicles obey (ArduPilot MAV_GCS_SYSID, default %(default)s)")
    p.add_argument("--any-sender", action="store_true",
                   help="take MAVLink from any system id, as ArduPilot does with MAV_OPTIONS bit 0 clear (its default)")
    p.add_argument("--stats-file", default=None, help="write counters and latency statistics here on exit (JSON)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="sitl-plant: %(message)s")
    try:
        system = load_system(args.system)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 2
    if args.autopilot:
        profiles = args.autopilot.split(",")
        if len(profiles) not in (1, system.n):
            print(f"sitl-plant: --autopilot lists {len(profiles)} profiles for {system.n} vehicles", file=sys.stderr)
            return 2
        try:
            system = system.with_autopilots(profiles[0] if len(profiles) == 1 else profiles)
            system.require_airframes()
        except ValueError as exc:
            print(f"sitl-plant: --autopilot: {exc}", file=sys.stderr)
            return 2
    try:
        firmware = parse_firmware(args.firmware, system.n)
        # a vehicle on firmware drives rotors: it needs an airframe, as the matching profile does
        system = system.with_autopilots([spec.kind if spec else p for spec, p in zip(firmware, system.autopilots)])
        system.require_airframes()
    except (ValueError, FileNotFoundError) as exc:
        print(f"sitl-plant: --firmware: {exc}", file=sys.stderr)
        return 2
    ports = None
    if args.vehicle_ports:
        ports = tuple(int(p) for p in args.vehicle_ports.split(","))
        if len(ports) != system.n:
            print(f"sitl-plant: --vehicle-ports lists {len(ports)} ports for {system.n} vehicles", file=sys.stderr)
            return 2
    config = PlantConfig(
        system=system,
        initial_state=resting_state(system.n, x0=tuple(args.initial_position)),
        physics_rate_hz=args.physics_rate,
        telemetry_rate_hz=args.telemetry_rate,
        gcs_address=args.gcs,
        vehicle_ports=ports,
        zenoh_listen=tuple(args.zenoh_listen) if args.zenoh_listen is not None else
        (() if (args.zenoh_connect or args.zenoh_config or args.zenoh_mode == "client") else (zenoh_link.DEFAULT_ENDPOINT,)),
        zenoh_connect=tuple(args.zenoh_connect),
        zenoh_mode=args.zenoh_mode,
        bind_host=args.vehicle_host,
        zenoh_config_file=args.zenoh_config,
        zenoh_prefix=args.zenoh_prefix,
        lockstep=args.lockstep,
        lockstep_timeout_s=args.lockstep_timeout,
        speed=args.speed,
        setpoint_timeout_s=args.setpoint_timeout,
        ground_down_m=args.ground,
        stats_file=args.stats_file,
        duration_s=args.duration,
        impair=args.impair,
        clock_seed=args.clock_seed,
        firmware=firmware,
        firmware_dir=args.firmware_dir,
        signing_key_file=args.signing_key,
        gcs_system_id=args.gcs_sysid,
        enforce_gcs_system_id=not args.any_sender,
    )
    try:
        from protocol.impairment import parse

        parse(args.impair, [int(v) for v in system.vehicle_ids])
    except ValueError as exc:
        print(f"sitl-plant: --impair {exc}", file=sys.stderr)
        return 2
    if args.zenoh_mode == "client" and not (args.zenoh_connect or args.zenoh_config):
        print("sitl-plant: --zenoh-mode client: give the router's endpoint (--zenoh-connect tcp/HOST:7447)", file=sys.stderr)
        return 2
    if not 1 <= args.gcs_sysid <= 255:
        print(f"sitl-plant: --gcs-sysid {args.gcs_sysid}: a MAVLink system id is 1-255", file=sys.stderr)
        return 2
    try:
        load_key(args.signing_key)  # a bad key is refused here, before anything starts
        return run(config)
    except (PortInUseError, FirmwareFailed, SigningKeyError) as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 2
    except zenoh_link.RouterUnreachable as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 1


def entry() -> None:
    """The ``sitl-plant`` command: :func:`main`, then out without the interpreter's teardown.

    By the time :func:`main` returns the plant has closed its sockets, its Zenoh session and its
    firmware instances and written its stats (``PlantServer.run``). Python's own teardown after
    that, with the compiled kernels loaded (numba, llvmlite), took 0.37-0.45 s here, and a ground
    controller that started the plant waits for it to exit (``gcs.demo.stop_plant``): every flight.
    Every thread of the plant is a daemon, so none is cut short that a normal exit would join.
    """
    code = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
