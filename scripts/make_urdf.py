#!/usr/bin/env python3
"""Generate a five-link biped URDF from a parameter table (TOML).

    python scripts/make_urdf.py robot/five_link.toml -o robot/five_link.urdf

The committed ``robot/five_link.urdf`` is this script's output for ``robot/five_link.toml``.
"""

import argparse
import sys

from hzd_pin.errors import HzdPinError
from hzd_pin.robot_description import load_parameters, write_urdf


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", help="parameter table, e.g. robot/five_link.toml")
    parser.add_argument("-o", "--output", required=True, help="URDF file to write")
    args = parser.parse_args(argv)
    try:
        params = load_parameters(args.table)
        path = write_urdf(params, args.output)
    except HzdPinError as exc:
        print(f"make_urdf: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({params.name}: {params.total_mass:.2f} kg, {params.height:.2f} m)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
