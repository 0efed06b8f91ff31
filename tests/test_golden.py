"""Keep the bytes: today's extract against the shards round 1 (priorkit 0.1.0) wrote from the same configs.

The golden shards (``tests/data/golden``, made by ``make_golden.py`` there with commit ``baf0e9a``) hold
every prior of the real demo log at 2 Hz, satellite included, with and without the HD perturbation.
Every column is the same, except the HD and SD polyline columns, which the split of long polylines
(``[window] max_polyline_length_m``) changes on purpose; with it set to ``inf`` those are the same too.
Round 1's metadata is all there, unchanged, except the code's version and the config hash; keys are
only added.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from priorkit.config import load_config
from priorkit.pipeline import extract
from priorkit.shards.manifest import MCAP_DIR
from priorkit.shards.mcap import read_mcap_shard

GOLDEN = Path(__file__).parent / "data" / "golden"
sys.path.insert(0, str(GOLDEN))
import make_golden  # noqa: E402

POLYLINE_COLUMNS = {"hd_points", "hd_class", "sd_points", "sd_class"}


@pytest.fixture(scope="module")
def tiles(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("golden")
    make_golden.write_tiles(root / "tiles")
    return root


def _extract(root: Path, name: str, max_len: str | None, out: str) -> Path:
    report = extract(load_config(make_golden.write_config(root, name, max_len)), root / out)
    assert report.ok, report.failures
    return root / out


def _metadata(path: Path) -> dict:
    md = json.loads(pq.read_schema(path).metadata[b"priorkit"])
    for key in ("config_hash", "priorkit_version"):
        md.pop(key)
    md["schema"].pop("version")  # v1.0 then, v1.1 (new columns only) now: the columns are compared above
    return md


def _contained(old: object, new: object, where: str = "") -> list[str]:
    """Where ``old`` is not part of ``new`` (dicts may gain keys; everything else is equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k, v in old.items() for d in _contained(v, new.get(k, _MISSING), f"{where}/{k}")]
    return [] if old == new else [where]


_MISSING = object()


@pytest.mark.parametrize("name", sorted(make_golden.CONFIGS))
@pytest.mark.parametrize("max_len", [None, "inf"])
def test_shards_keep_their_bytes(tiles: Path, name: str, max_len: str | None) -> None:
    out = _extract(tiles, name, max_len, f"{name}-{max_len}")
    golden = sorted(GOLDEN.glob(f"{name}-*.parquet"))
    assert len(golden) == 3
    changed = set()
    for old_path in golden:
        new_path = out / old_path.name[len(name) + 1 :]
        old, new = pq.read_table(old_path), pq.read_table(new_path)
        # Schema v1.1 only adds columns (sample_token, the ego state) after round 1's.
        assert new.schema.names[: len(old.schema.names)] == old.schema.names and old.num_rows == new.num_rows
        # Every prior is present somewhere in the golden shards, so the comparison means something.
        present = old.column("present").to_pylist()
        assert all(any(p[k] for p in present) for k in ("hd", "sd", "satellite", "sd_raster", "gt"))
        for column in old.schema.names:
            if not old.column(column).equals(new.column(column)):
                changed.add(column)
        # Round 1's metadata is all there, unchanged; today's adds keys (the window's
        # max_polyline_length_m, the OSM extract's node counts).
        assert _contained(_metadata(old_path), _metadata(new_path)) == []
        # The MCAP twin carries the same rows as its Parquet shard.
        mcap, _ = read_mcap_shard(new_path.parent / MCAP_DIR / new_path.with_suffix(".mcap").name)
        assert mcap.select(new.schema.names).equals(new)
    if max_len == "inf":
        assert changed == set()
    else:
        # The default splits long polylines: more, shorter polylines, nothing else.
        assert changed and changed <= POLYLINE_COLUMNS
    if name == "plain":
        assert all(v is None for p in golden for v in pq.read_table(p).column("hd_offset").to_pylist())
