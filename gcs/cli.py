"""``gcs`` command line. Thin: parse, then call the function that does the work."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from protocol.system import System, load_system, packaged_systems


def describe_system(system: System) -> str:
    """A human-readable summary of a validated system description."""
    lines = [
        f"system {system.name}: {system.n} vehicles, payload {system.payload_mass} kg, total {system.total_mass:.3f} kg",
        f"  payload inertia diag (kg m^2): {np.round(np.diag(system.payload_inertia), 5).tolist()}",
        f"  rank(P) = {np.linalg.matrix_rank(system.allocation)}, cond(P) = {system.allocation_condition:.4g}",
    ]
    for i in range(system.n):
        lines.append(
            f"  vehicle id {system.vehicle_ids[i]}: rho {system.attach[i].tolist()} m, link {system.link_length[i]} m, "
            f"mass {system.vehicle_mass[i]} kg, max thrust {system.max_thrust[i]} N"
        )
    lines.append(f"  controller gains: {system.controller_gains}")
    lines.append(f"  autopilot gains: {system.attitude_gains}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gcs", description="Ground controller for cooperative payload transport")
    sub = parser.add_subparsers(dest="command", required=True)
    show = sub.add_parser("system", help="validate and describe a system description")
    show.add_argument("name", nargs="?", default="lee2014", help=f"packaged name {packaged_systems()} or a TOML path")

    fly_p = sub.add_parser("fly", help="fly a running plant (or real vehicles) over MAVLink + Zenoh")
    _common(fly_p)
    fly_p.add_argument("--trajectory", default="figure8", choices=["figure8", "hover"])
    fly_p.add_argument("--bind", default="127.0.0.1:14550", help="local UDP address for the vehicles (default %(default)s)")
    fly_p.add_argument("--zenoh-connect", action="append", default=None,
                       help="Zenoh endpoint of the plant, or of the router in client mode (default tcp/127.0.0.1:7447)")
    fly_p.add_argument("--zenoh-mode", default="peer", choices=["peer", "client"],
                       help="peer (default: connect to the plant) or client (through a Zenoh router: README Deployment)")
    fly_p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file")
    fly_p.add_argument("--zenoh-prefix", default="payload_sitl")
    fly_p.add_argument("--control-rate", type=float, default=200.0, help="Hz (default 200)")
    fly_p.add_argument("--connect-timeout", type=float, default=15.0, help="s to wait for vehicles and states")
    fly_p.add_argument("--tlog", default=None, help="write every MAVLink packet to this tlog")
    fly_p.add_argument("--log-npz", default=None, help="write the flight log (states.npz layout) here")
    fly_p.add_argument("--mcap", default=None, metavar="FILE",
                       help="write the flight as an MCAP recording (every MAVLink message both ways, the payload, "
                            "link and vehicle states; Foxglove opens it, gcs report reads it)")
    fly_p.add_argument("--summary", default=None, metavar="FILE",
                       help="write the flight's summary (errors, counters, each vehicle's TIMESYNC round trips) as JSON")
    fly_p.add_argument("--compensate", type=float, default=0.0, metavar="MS",
                       help="known delay to predict the state over, ms (default 0)")
    fly_p.add_argument("--input-wait", type=float, default=None, metavar="MS",
                       help="how long a cycle waits for the rest of a tick's inputs, ms (default 4; 500 with --lockstep)")
    fly_p.add_argument("--lockstep", action="store_true",
                       help="the plant runs in lockstep (sitl-plant --lockstep): it holds its clock while it waits for us")
    fly_p.add_argument("--stale-after", type=float, default=0.2, metavar="S",
                       help="an input this far behind the newest is flagged stale (default 0.2)")
    fly_p.add_argument("--max-input-age", type=float, default=1.5, metavar="S",
                       help="no setpoint is computed from data older than this (default 1.5)")
    fly_p.add_argument("--lost-after", type=float, default=3.0, metavar="S",
                       help="a vehicle silent this long is lost: rank check and hold (default 3; see --no-rejoin)")
    fly_p.add_argument("--no-rejoin", action="store_true",
                       help="vehicles handed to their autopilots' Hold after a loss stay there when the lost one's "
                            "link comes back (default: all are taken back to OFFBOARD and the payload is landed)")
    fly_p.add_argument("--held-wait", type=float, default=60.0, metavar="S",
                       help="vehicles still in their autopilots' Hold at the flight's end: how long to go on waiting "
                            "for the lost one's link, to rejoin and land them (default 60; 0: end held at once)")
    fly_p.add_argument("--arm-timeout", type=float, default=60.0, metavar="S",
                       help="how long refused arming is retried, every second (default 60)")
    fly_p.add_argument("--estimate-wait", type=float, default=120.0, metavar="S",
                       help="longest wait for each ArduPilot EKF to have an absolute position before arming "
                            "(default 120; 0 = fly without, for a vehicle with no GPS or motion capture fused)")
    fly_p.add_argument("--signing-key", default=None, metavar="FILE",
                       help="MAVLink 2 signing key file (gcs keygen); default $PAYLOAD_SITL_SIGNING_KEY if set, else "
                            "no signing. With a key, unsigned and wrongly signed telemetry is dropped (README: Security)")
    fly_p.add_argument("--give-signing-key", action="store_true",
                       help="send the vehicles the key (SETUP_SIGNING) before set-up; only over a link nobody else can read")
    fly_p.add_argument("--land-wait", type=float, default=10.0, metavar="S",
                       help="longest hold over the stand for the payload to settle before disarming (default 10)")

    router = sub.add_parser("router", help="run a Zenoh router for plant and ground controllers in client mode "
                                           "(README Deployment), until Ctrl-C or SIGTERM")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="where to listen, e.g. tcp/0.0.0.0:7447 (the default; port 0: any free port), repeatable")
    router.add_argument("--config", default=None, metavar="FILE",
                        help="a zenohd JSON5 config (docs/zenoh/router.json5) instead; its mode is forced to router")

    keygen = sub.add_parser("keygen", help="write a new MAVLink 2 signing key to a file only you can read")
    keygen.add_argument("file", help="where to write it (refuses to overwrite)")

    demo = sub.add_parser("demo", help="start sitl-plant, fly the figure-eight, write a run folder")
    _common(demo)
    demo.add_argument("--lockstep", action="store_true", help="plant advances only when setpoints arrive (deterministic)")
    demo.add_argument("--out", default=None, help="run folder (default runs/<date-time>)")
    demo.add_argument("--no-plots", action="store_true")
    demo.add_argument("--no-recording", action="store_true", help="no run.mcap (it takes ~3 s after a 20 s flight)")
    demo.add_argument("--signing-key", default=None, metavar="FILE",
                      help="sign MAVLink both ways with this key (gcs keygen); firmware is given it by SETUP_SIGNING")
    demo.add_argument("--impair", default=None,
                      help="link impairment, e.g. delay=20ms,jitter=5ms,loss=10%% (README: Link impairment)")
    demo.add_argument("--initial-position", type=float, nargs=3, default=None, metavar=("N", "E", "D"),
                      help="payload start, m NED (default the paper's 1 4.8 0)")
    demo.add_argument("--autopilot", default=None,
                      help="the plant's autopilot profile(s): ideal, ardupilot or px4, or one per vehicle "
                           "(default: the system description's)")
    demo.add_argument("--firmware", default=None,
                      help="real firmware in the loop (sitl-plant --firmware): ardupilot[=PATH], px4[=DIR] or "
                           "emulated, for every vehicle or one per vehicle")
    report = sub.add_parser("report", help="summary.json and the figures again from a run's MCAP recording alone")
    report.add_argument("run_dir", nargs="?", default=None, help="a run folder holding run.mcap")
    report.add_argument("--mcap", default=None, metavar="FILE", help="the recording (default RUN_DIR/run.mcap)")
    report.add_argument("--out", default=None, metavar="DIR", help="where to write (default RUN_DIR/report)")
    report.add_argument("--no-plots", action="store_true")
    sweep = sub.add_parser("sweep", help="robustness map: the figure-eight over a grid of delay and loss")
    sweep.add_argument("--system", default="lee2014")
    sweep.add_argument("--delays", default="0,20,40,60,80,100", help="one-way delays, ms (default %(default)s)")
    sweep.add_argument("--losses", default="0,10,20,30,40,50", help="loss rates, %% (default %(default)s)")
    sweep.add_argument("--jitter", type=float, default=0.0, help="jitter, ms (default 0)")
    sweep.add_argument("--duration", type=float, default=15.0, help="seconds of trajectory per cell (default 15)")
    sweep.add_argument("--threshold", type=float, default=5.0, help="RMS limit for the margins, cm (default 5)")
    sweep.add_argument("--workers", type=int, default=2, help="cells in parallel (default 2, the cores here)")
    sweep.add_argument("--only", choices=["with", "without"], default=None, help="one compensation setting only")
    sweep.add_argument("--out", default="runs/sweep")
    sweep.add_argument("-v", "--verbose", action="store_true")

    demo.add_argument("--compensate", type=float, default=None, metavar="MS",
                      help="delay to predict over, ms (default: the impairment's mean delay down + up; 0 = off)")
    return parser


def _common(p):
    p.add_argument("--system", default="lee2014", help="packaged system name or TOML path (default lee2014)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of trajectory (default 20)")
    p.add_argument("--feedforward", default="closed_loop", choices=["closed_loop", "reference", "zero"],
                   help="how the derivatives of q_id are obtained (default closed_loop)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.add_argument("-v", "--verbose", action="store_true")


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return (host or "127.0.0.1", int(port))


def main(argv=None) -> int:
    import logging

    args = build_parser().parse_args(argv)
    if args.command in ("fly", "demo", "sweep", "router"):
        take_sigint()
    logging.basicConfig(level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
                        format="gcs: %(message)s")
    if args.command == "keygen":
        return _keygen(args.file)
    if args.command == "router":
        return _router(args)
    if args.command == "report":
        return _report(args)
    try:
        system = load_system(args.system if args.command != "system" else args.name)
    except (ValueError, FileNotFoundError) as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 2
    if args.command == "system":
        print(describe_system(system))
        return 0
    from .claim import VehiclesTaken
    from .flight import ConnectionTimeout
    from protocol.mavlink_link import PortInUseError
    from protocol.zenoh_link import RouterUnreachable
    from protocol.mavlink_signing import SigningKeyError

    from .vehicles import VehicleError

    try:
        if args.command == "fly":
            return _fly(args, system)
        if args.command == "sweep":
            return _sweep(args)
        return _demo(args, system)
    except (ConnectionTimeout, VehicleError, PortInUseError, RouterUnreachable, VehiclesTaken) as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 1
    except SigningKeyError as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 2


def take_sigint() -> None:
    """Ctrl-C (SIGINT) as KeyboardInterrupt, even when started with SIGINT ignored: a shell starts
    background jobs (``cmd &``, nohup, CI runners) so, and Python then leaves it ignored. ``gcs fly``'s
    SIGINT is its way to land the vehicles (README "Ctrl-C"); it must never be lost."""
    import signal

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _router(args) -> int:
    from .router import RouterConfig, run_router

    return run_router(RouterConfig(listen=tuple(args.listen or RouterConfig.listen), config_file=args.config),
                      announce=lambda text: print(text, flush=True))


def _keygen(path: str) -> int:
    from protocol.mavlink_signing import key_id, new_key, write_key

    key = new_key()
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        write_key(path, key)
    except FileExistsError:
        print(f"gcs: {path} exists; a key is not overwritten (remove it first)", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"gcs: {path}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"signing key {key_id(key)} written to {path} (mode 600). Give the same file to sitl-plant and gcs "
          "(--signing-key), or its contents as $PAYLOAD_SITL_SIGNING_KEY; README: Security")
    return 0


def _fly(args, system) -> int:
    import tempfile

    with tempfile.TemporaryDirectory(prefix="gcs-fly-") as scratch:
        # The recording is made from the tlog: a temporary one where none was asked for.
        tlog = args.tlog or (str(Path(scratch) / "flight.tlog") if args.mcap else None)
        return _fly_with(args, system, tlog)


def _fly_with(args, system, tlog: str | None) -> int:
    from .flight import FlyConfig
    from .ground_station import fly

    result = fly(FlyConfig(
        system=system, trajectory=args.trajectory, duration_s=args.duration, control_rate_hz=args.control_rate,
        bind=_address(args.bind), zenoh_connect=tuple(args.zenoh_connect or ["tcp/127.0.0.1:7447"]),
        zenoh_config_file=args.zenoh_config, zenoh_prefix=args.zenoh_prefix, zenoh_mode=args.zenoh_mode,
        connect_timeout_s=args.connect_timeout,
        feedforward=args.feedforward, tlog_path=tlog, progress=not args.quiet, compensate_s=args.compensate / 1e3,
        lockstep=args.lockstep, **_input_waits(args), lost_after_s=args.lost_after, land_wait_s=args.land_wait,
        rejoin=not args.no_rejoin, held_wait_s=args.held_wait,
        arm_timeout_s=args.arm_timeout, estimate_wait_s=args.estimate_wait,
        max_input_age_s=args.max_input_age, stale_after_s=args.stale_after,
        signing_key_file=args.signing_key, give_signing_key=args.give_signing_key,
    ))
    if args.log_npz and result.log is not None:
        result.log.save_npz(args.log_npz)
    if args.summary:
        Path(args.summary).write_text(json.dumps(result.summary(args.duration), indent=2, default=float))
    if args.mcap:
        from protocol.system import system_description

        from .recording import flight_metadata, write_recording

        write_recording(args.mcap, tlog, result.log, system_description(args.system),
                        flight_metadata(system, args.system, args.trajectory, args.duration, result.outcome))
    print(f"flight {result.outcome}: {result.setpoints_sent} setpoints in {result.cycles} cycles, "
          f"{result.missed_samples} payload samples missed, compute p50 {result.compute_ms['p50']:.2f} ms")
    for vid, clock in result.clocks.items():
        rt = clock.get("round_trip_ms")
        print(f"vehicle {vid}: " + (f"TIMESYNC round trip p50 {rt['p50']:.1f} ms, p99 {rt['p99']:.1f} ms, "
                                    f"max {rt['max']:.1f} ms ({clock['timesync_replies']} answers)"
                                    if rt else "no TIMESYNC answers (timed by arrival)"))
    return 0 if result.outcome == "landed" else 1


def _report(args) -> int:
    from .recording import RECORDING_NAME
    from .report import RecordingError, format_report, write_report

    if args.run_dir is None and args.mcap is None:
        print("gcs report: give a run folder or --mcap FILE", file=sys.stderr)
        return 2
    recording = Path(args.mcap) if args.mcap else Path(args.run_dir) / RECORDING_NAME
    out = Path(args.out) if args.out else (Path(args.run_dir) if args.run_dir else recording.parent) / "report"
    try:
        summary = write_report(recording, out, plots=not args.no_plots)
    except (RecordingError, FileNotFoundError) as exc:
        print(f"gcs report: {exc}", file=sys.stderr)
        return 2
    print(f"{recording}: system {summary['system']}, {summary['duration_s']:g} s of trajectory")
    print(format_report(summary))
    print(f"report: {out}/ (summary.json{', fig3_errors.png, fig2_views.png' if not args.no_plots else ''})")
    return 0


def _input_waits(args) -> dict:
    from .flight import LOCKSTEP_ATTITUDE_WAIT_S, LOCKSTEP_INPUT_WAIT_S, FlyConfig

    if args.input_wait is not None:
        return dict(input_wait_s=args.input_wait / 1e3)
    if args.lockstep:
        return dict(input_wait_s=LOCKSTEP_INPUT_WAIT_S, attitude_wait_s=LOCKSTEP_ATTITUDE_WAIT_S)
    return dict(input_wait_s=FlyConfig.input_wait_s)


def _sweep(args) -> int:

    from .sweep import SweepConfig, format_margins, run_sweep

    compensation = {"with": (True,), "without": (False,), None: (True, False)}[args.only]
    config = SweepConfig(system_name=args.system, delays_ms=tuple(int(x) for x in args.delays.split(",")),
                         losses_pct=tuple(int(x) for x in args.losses.split(",")), jitter_ms=args.jitter,
                         duration_s=args.duration, compensation=compensation, threshold_m=args.threshold / 100.0,
                         workers=args.workers, out=Path(args.out))
    cells = len(config.delays_ms) * len(config.losses_pct) * len(compensation)
    print(f"gcs sweep: {cells} lockstep flights of {args.duration:g} s, {args.workers} at a time, into {args.out}/")
    result = run_sweep(config)
    print(format_margins(result))
    print(f"map: {args.out}/robustness_map.png, cells: {args.out}/sweep.json")
    return 0


def _as_flown(system, autopilot: str | None, firmware: str | None):
    """The system as the demo's plant will fly it: the profiles of ``--autopilot``, and the firmware
    of ``--firmware`` where it is ArduPilot or PX4 (one entry for all, or one per vehicle), so that
    each vehicle is declared what its HEARTBEAT will say."""
    profiles = list(system.autopilots)
    for given, kinds in ((autopilot, None), (firmware, ("ardupilot", "px4"))):
        if not given:
            continue
        entries = [e.split("=")[0].strip() for e in given.split(",")]
        if len(entries) == 1:
            entries *= system.n
        if len(entries) != system.n:
            raise ValueError(f"{given!r}: one entry, or one per vehicle ({system.n})")
        profiles = [e if kinds is None or e in kinds else p for e, p in zip(entries, profiles)]
    return system.with_autopilots(profiles)


def _demo(args, system) -> int:
    import time

    from .demo import DemoConfig, format_summary, run_demo

    out = Path(args.out) if args.out else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    try:
        system = _as_flown(system, args.autopilot, args.firmware)
    except ValueError as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 2
    print(f"gcs demo: {system.name}, {args.duration:g} s figure-eight, "
          f"{'lockstep' if args.lockstep else 'real time'}, run folder {out}")
    from protocol.impairment import parse

    try:
        parse(args.impair, [int(v) for v in system.vehicle_ids])
    except ValueError as exc:
        print(f"gcs: --impair {exc}", file=sys.stderr)
        return 2
    summary = run_demo(DemoConfig(system=system, system_name=args.system, duration_s=args.duration,
                                  lockstep=args.lockstep, out=out, plots=not args.no_plots,
                                  feedforward=args.feedforward, progress=not args.quiet, impair=args.impair,
                                  initial_position=args.initial_position, signing_key_file=args.signing_key,
                                  plant_args=(*(("--autopilot", args.autopilot) if args.autopilot else ()),
                                              *(("--firmware", args.firmware) if args.firmware else ())),
                                  compensate_s=None if args.compensate is None else args.compensate / 1e3,
                                  record_mcap=not args.no_recording))
    print(format_summary(summary))
    print(f"run folder: {out}/ (summary.json, states.npz, telemetry.tlog{', run.mcap' if not args.no_recording else ''}"
          f"{', figures' if not args.no_plots else ''})")
    return 0 if summary["outcome"] == "landed" else 1


if __name__ == "__main__":
    raise SystemExit(main())
