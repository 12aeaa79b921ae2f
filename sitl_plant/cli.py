"""``sitl-plant`` command line (the MAVLink/Zenoh server arrives with issue 3)."""

from __future__ import annotations

import argparse
import sys

from protocol.system import load_system


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="sitl-plant", description="Simulated payload, links and quadrotors")
    parser.add_argument("--system", default="lee2014", help="packaged system name or TOML path")
    args = parser.parse_args(argv)
    try:
        system = load_system(args.system)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 2
    print(f"system {system.name} with {system.n} vehicles is valid")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
