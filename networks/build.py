"""Build the small grid-city networks kept in this folder (deterministic; rerun after changes).

* ``grid3``: 3x3 zones of 3x3 blocks (10x10 junctions, 200 m blocks), traffic lights with
  junction-internal lanes; used by tests and the tiny scenario (~1 MB).
* ``grid9``: 9x9 zones of 2x2 blocks (19x19 junctions, 200 m blocks), traffic lights but no
  junction-internal lanes, which keeps the file ~1.5 MB instead of ~4 MB.
* ``grid4``: 4x4 zones of 4x4 blocks (17x17 junctions, 200 m blocks, 800 m zones), like grid9
  otherwise: the SUMO benchmark city, with zones large enough that a zone's own taxis serve
  its passengers (the count model's pickup rule) and ~20 taxis per zone at 300 taxis.

Each gives ``NAME.net.xml``, ``NAME.taz.xml`` and ``NAME.zones.json`` next to this script.

* ``drt``: 10 zones (``drt.taz.xml``, ``drt.zones.json``) of SUMO's own example city of its
  DRT game (``sumo.SUMO_HOME/tools/game/DRT/osm.net.xml``, ~700 edges), used from the wheel.
* ``lux``: Luxembourg City from the LuST scenario's OpenStreetMap extract (``lux.osm.gz``,
  MIT, see ``lux.NOTICE.md``), converted with SUMO's ``netconvert`` (passenger roads, guessed
  roundabouts, ramps and signals, joined junctions) into ``lux.net.xml.gz`` and cut into
  ``LUX_ZONES`` zones by :mod:`cdec_sumo.sumo.partition`; the zone map is written to
  ``docs/lux-zones.png``. Traffic lights that never give a link green (``cdec-sumo check``)
  are rebuilt with ``netconvert --tls.rebuild``.

Other real city networks are NOT copied here: load them from the installed eclipse-sumo
package (e.g. ``sumo.SUMO_HOME/tools/game/DRT/osm.net.xml``) and partition them with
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
from cdec_sumo.sumo.network import build_grid_city, convert_osm, load_net, write_taz, write_zones_json, zone_geometry  # noqa: E402

HERE = Path(__file__).resolve().parent
# SUMO's example city of the DRT game (eclipse-sumo wheel): zones only, the network stays there.
DRT_NET = "tools/game/DRT/osm.net.xml"
DRT_ZONES = 10
LUX_ZONES = 16  # 46-65 km of road each (the partitioner keeps the most even of its seed draws)
LUX_SEED = 0
# Places (lon, lat) whose zones the scenario names: business zones (the old town, the station
# quarter, the Kirchberg plateau) and residential ones. Written with their zones to
# lux.places.json, so that a rebuild that moves them is seen (tests/test_lux.py).
LUX_PLACES = {
    "Ville-Haute": (6.1300, 49.6116), "Gare": (6.1339, 49.5999), "Kirchberg": (6.1627, 49.6283),
    "Hesperange": (6.1600, 49.5700), "Cessange": (6.1050, 49.5900), "Merl": (6.1000, 49.6000),
    "Bertrange": (6.0500, 49.6050), "Strassen": (6.0700, 49.6200), "Eich": (6.1400, 49.6300),
    "Cents": (6.1700, 49.6150),
}

# name -> build_grid_city keyword arguments
NETWORKS: dict[str, dict] = {
    "grid3": dict(zones_x=3, zones_y=3, blocks_per_zone=3, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=True),
    "grid9": dict(zones_x=9, zones_y=9, blocks_per_zone=2, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=False),
    "grid4": dict(zones_x=4, zones_y=4, blocks_per_zone=4, block_length_m=200.0, lanes=1,
                  speed_mps=13.89, seed=0, junction_type="traffic_light", internal_links=False),
}


def sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


def build_osm_city(out: Path, name: str, osm: Path, zones: int, seed: int, docs: Path | None) -> list[Path]:
    """``NAME.net.xml.gz`` from an OSM extract, then its zones (TAZ, sidecar, PNG map)."""
    net_path = convert_osm(osm, out / f"{name}.net.xml.gz")
    zones_of, paths = cut_zones(out, name, net_path, zones, seed, docs)
    return [net_path, paths[0], _write_places(out / f"{name}.places.json", osm, load_net(net_path), zones_of),
            *paths[1:]]


def cut_zones(out: Path, name: str, net_path: Path, zones: int, seed: int,
              docs: Path | None) -> tuple[dict[str, list[str]], list[Path]]:
    """Zones of a network: ``NAME.taz.xml``, ``NAME.zones.json`` and the map ``DOCS/NAME-zones.png``."""
    from cdec_sumo.sumo.partition import partition_network_report, write_zone_map

    net = load_net(net_path)
    report = partition_network_report(net, zones, seed)
    print(report.summary())
    print(report.table())
    taz = write_taz(report.zones, net, out / f"{name}.taz.xml")
    side = write_zones_json(zone_geometry(net, report.zones), out / f"{name}.zones.json")
    paths = [taz, side]
    if docs is not None:
        docs.mkdir(parents=True, exist_ok=True)
        paths.append(write_zone_map(net, report.zones, docs / f"{name}-zones.png"))
    return report.zones, paths


def _write_places(path: Path, osm: Path, net, zones: dict[str, list[str]]) -> Path:
    """Each of ``LUX_PLACES`` with its network position and zone: the OSM junction nearest to
    it (netconvert keeps OSM node ids as junction ids), then the nearest zone edge."""
    import gzip
    import json
    import xml.etree.ElementTree as ET

    import numpy as np

    ids, lonlat = [], []
    with gzip.open(osm) as f:
        for _, el in ET.iterparse(f):
            if el.tag == "node" and net.hasNode(el.get("id")):
                ids.append(el.get("id"))
                lonlat.append((float(el.get("lon")), float(el.get("lat"))))
            el.clear()
    lonlat = np.asarray(lonlat)
    edge_zone = {e: z for z, es in zones.items() for e in es}
    km_per_deg = np.array([111.2 * np.cos(np.radians(lonlat[:, 1].mean())), 111.2])
    out = {}
    for place, (lon, lat) in LUX_PLACES.items():
        k = int(np.argmin((((lonlat - (lon, lat)) * km_per_deg) ** 2).sum(1)))
        x, y = net.getNode(ids[k]).getCoord()
        near = sorted((d, e.getID()) for e, d in net.getNeighboringEdges(x, y, 500) if e.getID() in edge_zone)
        out[place] = {"lon": lon, "lat": lat, "x_m": round(x, 1), "y_m": round(y, 1),
                      "zone": edge_zone[near[0][1]] if near else None}
    path.write_text(json.dumps(out, indent=1) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE), help="output folder (default: networks/)")
    ap.add_argument("names", nargs="*", default=[*NETWORKS, "lux", "drt"], help="networks to build (default: all)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        for name in args.names:
            if name == "lux":
                docs = HERE.parent / "docs" if out.resolve() == HERE else out
                paths = build_osm_city(out, "lux", HERE / "lux.osm.gz", LUX_ZONES, LUX_SEED, docs)
            elif name == "drt":  # SUMO's own example city, used from the installed wheel
                _, paths = cut_zones(out, "drt", sumo_home() / DRT_NET, DRT_ZONES, 0, None)
            elif name in NETWORKS:
                paths = build_grid_city(args.out, name, **NETWORKS[name])
            else:
                raise InputError("command line", "names", f"unknown network {name!r}; known: {', '.join(NETWORKS)}, lux, drt")
            sizes = ", ".join(f"{p.name} {p.stat().st_size / 1e6:.2f} MB" for p in paths)
            print(f"{name}: {sizes}")
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
