"""Synthetic OSM extracts made from real ones with pyosmium: merges, and copies at offsets.

Used by the OSM cache tests (a merged multi-city extract) and ``benchmarks/bench_osm_cache.py`` (the
Pittsburgh ways copied onto a grid of whole-degree offsets, about 56 MB for 64 copies). Nothing here is
committed output: the files are written at test or benchmark time.

    python tests/data/osm_synth.py grid OUT.osm.pbf --copies 64
    python tests/data/osm_synth.py merge OUT.osm.pbf A.osm.pbf B.osm.bz2 ...
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import osmium

ROOT = Path(__file__).resolve().parents[2]
PITTSBURGH_OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"

#: Copy k of an object gets id + k * ID_STRIDE (above every real OSM id today).
ID_STRIDE = 1 << 36


def _header(box: tuple[float, float, float, float] | None) -> osmium.io.Header:
    header = osmium.io.Header()
    header.set("generator", "priorkit tests/data/osm_synth.py")
    if box is not None:
        header.add_box(osmium.osm.Box(box[0], box[1], box[2], box[3]))
    return header


def _copy(obj: "osmium.osm.OSMObject", shift: int = 0, dlon: float = 0.0, dlat: float = 0.0) -> object:
    """A detached copy of a node or way (ids shifted, node moved), safe to keep after the reader moves on."""
    tags = {t.k: t.v for t in obj.tags}
    if obj.is_node():
        loc = obj.location
        return osmium.osm.mutable.Node(id=obj.id + shift, location=osmium.osm.Location(loc.lon + dlon, loc.lat + dlat), tags=tags, version=1)
    return osmium.osm.mutable.Way(id=obj.id + shift, nodes=[n.ref + shift for n in obj.nodes], tags=tags, version=1)


def merge_extracts(sources: list[Path], out: Path, with_box: bool = False) -> Path:
    """Merge extracts into one, nodes then ways, each sorted by id (as ``osmium merge`` writes them).

    ``with_box``: write the union of the sources' header boxes into the header; without it the merged file
    has no box (its coverage is then its nodes' box).
    """
    nodes: dict[int, osmium.osm.mutable.Node] = {}
    ways: dict[int, osmium.osm.mutable.Way] = {}
    boxes = []
    for src in sources:
        reader = osmium.io.Reader(str(src), osmium.osm.osm_entity_bits.NOTHING)
        box = reader.header().box()
        reader.close()
        if box.valid():
            boxes.append((box.bottom_left.lon, box.bottom_left.lat, box.top_right.lon, box.top_right.lat))
        for obj in osmium.FileProcessor(str(src), osmium.osm.NODE | osmium.osm.WAY):
            (nodes if obj.is_node() else ways).setdefault(obj.id, _copy(obj))
    union = (
        (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))
        if with_box and boxes else None
    )
    out.unlink(missing_ok=True)
    writer = osmium.SimpleWriter(str(out), header=_header(union))
    try:
        for i in sorted(nodes):
            writer.add_node(nodes[i])
        for i in sorted(ways):
            writer.add_way(ways[i])
    finally:
        writer.close()
    return out


def grid_offsets(copies: int) -> list[tuple[int, int]]:
    """(dlon, dlat) whole degrees for ``copies`` copies on a square grid, (0, 0) first (the original)."""
    side = math.isqrt(copies - 1) + 1
    return [(i % side, i // side) for i in range(copies)]


def copy_on_grid(src: Path, out: Path, copies: int = 64) -> Path:
    """Every node and way of ``src`` copied ``copies`` times at whole-degree offsets, the original in place.

    Copy k moves every node by ``grid_offsets(copies)[k]`` degrees and adds ``k * ID_STRIDE`` to every id;
    the file holds every copy's nodes, then every copy's ways (sorted by id), no header box.
    """
    offsets = grid_offsets(copies)
    out.unlink(missing_ok=True)
    writer = osmium.SimpleWriter(str(out), header=_header(None))
    try:
        for kind in (osmium.osm.NODE, osmium.osm.WAY):
            for k, (dlon, dlat) in enumerate(offsets):
                shift = k * ID_STRIDE
                for obj in osmium.FileProcessor(str(src), kind):
                    copy = _copy(obj, shift, dlon, dlat)
                    (writer.add_node if obj.is_node() else writer.add_way)(copy)
    finally:
        writer.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("grid")
    g.add_argument("out", type=Path)
    g.add_argument("--copies", type=int, default=64)
    g.add_argument("--src", type=Path, default=PITTSBURGH_OSM)
    m = sub.add_parser("merge")
    m.add_argument("out", type=Path)
    m.add_argument("sources", type=Path, nargs="+")
    a = ap.parse_args()
    if a.cmd == "grid":
        copy_on_grid(a.src, a.out, a.copies)
    else:
        merge_extracts(a.sources, a.out)
    print(a.out, a.out.stat().st_size)


if __name__ == "__main__":
    main()
