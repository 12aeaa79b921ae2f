"""``gcs`` command line. Thin: parse, then call the function that does the work."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from protocol.system import System, load_system, packaged_systems


def describe_system(system: System) -> str:
    """A human-readable summary of a validated system description."""
    lines = [
        f"system {system.name}: {system.n} vehicles, payload {system.payload_mass} kg, total {system.total_mass:.3f} kg",
        f"  payload inertia diag (kg m^2): {np.round(np.diag(system.payload_inertia), 5).tolist()}",
        f"  rank(P) = {np.linalg.matrix_rank(system.allocation)}",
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
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "system":
        try:
            print(describe_system(load_system(args.name)))
        except (ValueError, FileNotFoundError) as exc:
            print(f"gcs: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
