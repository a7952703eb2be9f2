"""Import RL4AMOD's 13 real-city demand files as scenarios: ``scenarios/<city>/``.

    python scenarios/build.py [--cities nyc_brooklyn porto ...] [--source DIR] [--out DIR]

Reads ``scenarios/_sources/rl4amod/`` (the peer's files, gzipped, with their MIT notice) and
writes, per city, ``scenario.toml``, ``zones.json``, ``demand.csv`` and ``pairs.csv`` (what each
holds and why: :mod:`cdec_sumo.rl4amod`). Deterministic; rerun after changing the importer.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "_sources" / "rl4amod"
CITIES = ("nyc_brooklyn", "nyc_man_north", "nyc_man_middle", "nyc_man_south", "chicago", "washington_dc",
          "san_francisco", "porto", "rome", "shenzhen_baoan", "shenzhen_downtown_east",
          "shenzhen_downtown_west", "shenzhen_north")


def main(argv: list[str] | None = None) -> int:
    from cdec_sumo.errors import InputError
    from cdec_sumo.rl4amod import import_city
    from cdec_sumo.scenario import load_scenario

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cities", nargs="+", default=list(CITIES), metavar="CITY")
    p.add_argument("--source", type=Path, default=SOURCE, help="folder of scenario_<city>.json[.gz] and "
                   "calibrated_parameters.json[.gz] (default: %(default)s)")
    p.add_argument("--out", type=Path, default=HERE, help="where the city folders go (default: %(default)s)")
    args = p.parse_args(argv)
    try:
        params = next((f for f in (args.source / "calibrated_parameters.json.gz",
                                   args.source / "calibrated_parameters.json") if f.exists()),
                      args.source / "calibrated_parameters.json")
        for city in args.cities:
            src = next((f for f in (args.source / f"scenario_{city}.json.gz", args.source / f"scenario_{city}.json")
                        if f.exists()), args.source / f"scenario_{city}.json")
            path = import_city(src, params, city, args.out / city)
            s = load_scenario(path)  # what we wrote must load
            print(f"{city}: {s.n_zones} zones, {s.fleet_size} taxis, {s.horizon} x {s.period_s / 60:g} min, "
                  f"{s.demand_mean.sum():.0f} trips, C = {s.max_busy_periods} -> {path.parent}")
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
