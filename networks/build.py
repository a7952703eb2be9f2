"""Build the small grid-city networks kept in this folder (deterministic; rerun after changes).

* ``grid3``: 3x3 zones of 3x3 blocks (10x10 junctions, 200 m blocks), traffic lights with
  junction-internal lanes; used by tests and the tiny scenario (~1 MB).
* ``grid9``: 9x9 zones of 2x2 blocks (19x19 junctions, 200 m blocks), traffic lights but no
  junction-internal lanes, which keeps the file ~1.5 MB instead of ~4 MB.
* ``grid4``: 4x4 zones of 4x4 blocks (17x17 junctions, 200 m blocks, 800 m zones), like grid9
  otherwise: the SUMO benchmark city, with zones large enough that a zone's own taxis serve
  its passengers (the count model's pickup rule) and ~20 taxis per zone at 300 taxis.

Each gives ``NAME.net.xml``, ``NAME.taz.xml`` and ``NAME.zones.json`` next to this script.
Real city networks are NOT copied here: load them from the installed eclipse-sumo package
(e.g. ``sumo.SUMO_HOME/tools/game/DRT/osm.net.xml``) and partition them with
``python -m cdec_sumo.sumo.partition``.

Usage: ``python networks/build.py [--out DIR]``. Imports only cdec_sumo.sumo.network (sumolib).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout: make cdec_sumo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cdec_sumo.errors import InputError  # noqa: E402
from cdec_sumo.sumo.network import build_grid_city  # noqa: E402

# name -> build_grid_city keyword arguments
NETWORKS: dict[str, dict] = {
    "grid3": dict(zones_x=3, zones_y=3, blocks_per_zone=3, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=True),
    "grid9": dict(zones_x=9, zones_y=9, blocks_per_zone=2, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=False),
    "grid4": dict(zones_x=4, zones_y=4, blocks_per_zone=4, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=False),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent), help="output folder (default: networks/)")
    ap.add_argument("names", nargs="*", default=list(NETWORKS), help="networks to build (default: all)")
    args = ap.parse_args(argv)
    try:
        for name in args.names:
            if name not in NETWORKS:
                raise InputError("command line", "names", f"unknown network {name!r}; known: {', '.join(NETWORKS)}")
            paths = build_grid_city(args.out, name, **NETWORKS[name])
            sizes = ", ".join(f"{p.name} {p.stat().st_size / 1e6:.2f} MB" for p in paths)
            print(f"{name}: {sizes}")
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
