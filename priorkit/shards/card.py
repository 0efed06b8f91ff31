"""The dataset card of an output folder: ``__priorkit__/dataset_card.md``, ready to publish as a dataset hub's
``README.md``.

:func:`render_card` builds it from the manifest and the shards' small columns (:func:`~priorkit.shards.summary.summarize`):
YAML front matter in the Hugging Face dataset card format (``pretty_name``, ``license`` identifiers
from the sources' attributions, ``tags``, ``size_categories``, ``configs`` whose ``data_files`` are the
Parquet shards), then the config hash, the schema version, the sources with their licences and
attribution, presence counts per prior with the reasons, the ego state, the splits and how to read the
folder. :func:`write_dataset_card` writes it into the folder (``priorkit extract`` does at its end);
``priorkit inspect DIR --card`` prints it.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any


from priorkit.errors import PriorkitError

if TYPE_CHECKING:
    from priorkit.storage import Location

__all__ = ["CARD_NAME", "render_card", "write_dataset_card", "licence_ids"]

log = logging.getLogger(__name__)

#: The card, relative to the output folder: beside the manifest in ``__priorkit__/``, which every Parquet
#: dataset reader skips (a ``README.md`` at the top would be read as a shard by pyarrow and pandas).
CARD_NAME = "__priorkit__/dataset_card.md"

#: Licence names as attributions spell them -> Hugging Face licence identifiers.
_LICENCES = (
    (re.compile(r"CC[ -]BY[ -]NC[ -]SA[ -]4\.0", re.I), "cc-by-nc-sa-4.0"),
    (re.compile(r"CC[ -]BY[ -]SA[ -]4\.0", re.I), "cc-by-sa-4.0"),
    (re.compile(r"CC[ -]BY[ -]4\.0", re.I), "cc-by-4.0"),
    (re.compile(r"\bODbL\b", re.I), "odbl"),
)


def licence_ids(attributions: list[str]) -> list[str]:
    """Hugging Face licence identifiers of the attributions (``other`` for any it cannot name), sorted."""
    out = set()
    for text in attributions:
        ids = {lid for rx, lid in _LICENCES if rx.search(text)}
        out |= ids or {"other"}
    return sorted(out) or ["other"]


def _size_category(n: int) -> str:
    for limit, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
                        (10_000_000, "1M<n<10M")):
        if n < limit:
            return name
    return "10M<n<100M"


def _yaml_str(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)  # a JSON string is a YAML string


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _source_rows(sources: dict[str, Any]) -> list[str]:
    rows = []
    for name, desc in (sources or {}).items():
        if not isinstance(desc, dict):
            continue
        if desc.get("kind") == "absent":
            rows.append(f"| {name} | absent | {_cell(desc.get('reason', ''))} | | |")
            continue
        what = desc.get("file") or desc.get("log") or desc.get("provider") or desc.get("tiles") or ""
        if isinstance(desc.get("map"), dict):
            what = desc["map"].get("file") or desc["map"].get("map") or what
        attribution = list(desc.get("attribution", []) or [])
        if isinstance(desc.get("attribution"), str):
            attribution = [desc["attribution"]]
        licences = ", ".join(licence_ids(attribution)) if attribution else ""
        rows.append(f"| {name} | {_cell(desc.get('kind', ''))} | {_cell(what)} | {licences} | {_cell('; '.join(attribution))} |")
    return rows


def render_card(out_dir: "str | Path | Location") -> str:
    """The dataset card (Markdown with YAML front matter) of an output folder (a path or a URI).

    Raises:
        ShardError: no manifest, or a shard that cannot be read (as :func:`~priorkit.shards.summary.summarize`).
    """
    from priorkit.shards.summary import summarize

    s = summarize(out_dir, classes=False)
    attribution = list(s.get("attribution") or [])
    licences = licence_ids(attribution)
    logs = list(s["logs"])
    kinds = sorted({(d or {}).get("kind", "") for d in [(s.get("sources") or {}).get("frames")] if d})
    pretty = f"priorkit map priors: {s['frames']} frames of {len(logs)} log(s)" + (f" ({', '.join(kinds)})" if kinds else "")
    ego = s.get("ego_state") or {}
    lines = [
        "---",
        f"pretty_name: {_yaml_str(pretty)}",
        "license:",
        *[f"- {lid}" for lid in licences],
        "tags:",
        *[f"- {t}" for t in ("autonomous-driving", "hd-map", "openstreetmap", "map-priors", "bird's-eye-view", "priorkit")],
        "size_categories:",
        f"- {_size_category(int(s['frames']))}",
        "configs:",
        "- config_name: default",
        '  data_files: "*.parquet"',
        "---",
        "",
        f"# {pretty}",
        "",
        "Ego-centric map priors (SD vector from OpenStreetMap, HD vector from the dataset's map, satellite tiles,",
        "SD raster) and map ground truth in a "
        + (f"{s['window']['length_m']:g} m x {s['window']['width_m']:g} m" if s.get("window") else "bird's-eye")
        + " window around the ego, one row per frame, with the",
        "ego state planners use. Written by priorkit; every prior may be absent in a frame, with its reason.",
        "",
        "| | |",
        "|---|---|",
        f"| frames | {s['frames']} |",
        f"| logs | {len(logs)}: {_cell(', '.join(logs[:10]) + (' ...' if len(logs) > 10 else ''))} |",
        f"| shards | {s['shards']} ({', '.join(s['formats'])}) |",
        f"| frame schema | v{s['schema_version']} (priorkit's `docs/schema.md`) |",
        f"| priorkit | {s['priorkit_version']} |",
        f"| config hash | `{s['config_hash']}` |",
    ]
    w = s.get("window")
    if w:
        lines.append(
            f"| window | {w['length_m']:g} m x {w['width_m']:g} m at {w['resolution_m']:g} m/px, "
            f"{w['points_per_polyline']} points per polyline |"
        )
    lines += [
        "",
        "## Sources, licences and attribution",
        "",
        "The priors are derived from these sources; using or publishing them is bound by each source's licence.",
        "",
        "| source | kind | what | licence | attribution |",
        "|---|---|---|---|---|",
        *_source_rows(s.get("sources") or {}),
        "",
        "Attribution to show with any use: " + ("; ".join(attribution) if attribution else "none recorded") + ".",
        "",
        "## Presence (frames)",
        "",
        "| prior | present | absent | why absent |",
        "|---|---|---|---|",
    ]
    for prior, counts in s["presence"].items():
        present = counts.get("present", 0)
        absent = {k.removeprefix("absent: "): v for k, v in counts.items() if k != "present"}
        why = ", ".join(f"{_cell(r)} ({n})" for r, n in sorted(absent.items(), key=lambda kv: -kv[1]))
        lines.append(f"| {prior} | {present} | {sum(absent.values())} | {why} |")
    ego_absent = {k.removeprefix("absent: "): v for k, v in ego.items() if k != "present"}
    lines += [
        "",
        "## Ego state",
        "",
        f"Frames with the ego state (`ego_future`, `ego_velocity`, `ego_acceleration`, `ego_yaw_rate`, `command`): "
        f"{ego.get('present', 0)}; without: {sum(ego_absent.values())}"
        + (" (" + ", ".join(f"{_cell(r)}: {n}" for r, n in ego_absent.items()) + ")" if ego_absent else "") + ".",
        "",
        "## Splits",
        "",
        "The `split` column (the dataset's official split, or an area split; null where none is known):",
        "",
        "| split | frames |",
        "|---|---|",
        *[f"| {'null' if k == 'none' else k} | {v} |" for k, v in sorted(s["splits"].items())],
        "",
        "## Reading it",
        "",
        "The Parquet shards lie at the top of the folder. priorkit's own files are in `__priorkit__/` (this card",
        "and the manifest), MCAP twins (where written) in `__mcap__/`; every reader below skips both folders.",
        "",
        "```python",
        "import pandas as pd; df = pd.read_parquet(\"DIR\")                       # or pyarrow.dataset.dataset(\"DIR\")",
        "import duckdb; rel = duckdb.sql(\"select * from read_parquet('DIR/*.parquet')\")",
        "import datasets; ds = datasets.load_dataset(\"parquet\", data_dir=\"DIR\")",
        "from priorkit.torch import PriorDataset, PriorStore                      # the batch contract",
        "```",
        "",
        "To publish the folder on a dataset hub, upload it with this card as the repository's `README.md`",
        "(its `configs` name the top-level `*.parquet` files as the data).",
        "",
    ]
    return "\n".join(lines)


def write_dataset_card(out_dir: "str | Path | Location") -> str | None:
    """Write :func:`render_card` to ``out_dir/__priorkit__/dataset_card.md`` (a local file atomically, an object in one
    upload); returns where it went (redacted), or None, with a WARNING, where it cannot be made (a card
    never fails a run)."""
    from priorkit.storage import location

    where = location(out_dir)
    try:
        where.write_bytes(CARD_NAME, render_card(where).encode("utf-8"))
        return where.display(CARD_NAME)
    except (PriorkitError, OSError) as exc:
        log.warning("no dataset card written into %s: %s", where.display(), exc)
        return None
