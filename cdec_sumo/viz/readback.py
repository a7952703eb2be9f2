"""Read a recording back with Rerun's own reader (``rerun.chunk.RrdReader``) into plain tables.

For checks and analysis outside the viewer: which entities a file holds, and one component
of one entity as a DataFrame over a timeline. Imports pandas and rerun.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pandas as pd
import rerun as rr

from ..errors import InputError


def open_reader(path: str | Path) -> rr.chunk.RrdReader:
    """An ``RrdReader`` of a recording file; a missing or unreadable file is an :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "recording not found")
    try:
        with warnings.catch_warnings():
            # A run that was cut short leaves no footer; the reader scans the whole file instead.
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = rr.chunk.RrdReader(path)
        if not reader.recordings():
            raise InputError(path, None, "not a Rerun recording (no recording store in the file)")
    except InputError:
        raise
    except Exception as err:  # the reader raises plain ValueError/OSError/IOError for a broken file
        raise InputError(path, None, f"not a readable Rerun recording: {str(err).splitlines()[0]}") from None
    return reader


def entity_paths(path: str | Path) -> set[str]:
    """Every entity path that holds data in the (first) recording of a file."""
    return {c.entity_path for c in open_reader(path).stream().to_chunks()}


def read_component(path: str | Path, entity: str, component: str, timeline: str | None = "period") -> pd.DataFrame:
    """Rows of ``entity``'s ``component`` (e.g. ``"Scalars:scalars"``) as columns ``[timeline, value]``.

    Rows are sorted by the timeline, then in the order they were logged; ``timeline=None``
    reads the static value(s). Rows without that timeline are left out.
    """
    entity = entity if entity.startswith("/") else "/" + entity
    stream = open_reader(path).stream().filter(content=entity, components=component)
    frames = []
    for chunk in stream.to_chunks():
        if chunk.entity_path != entity or (timeline is None) != chunk.is_static:
            continue
        if timeline is not None and timeline not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        cols = {"row_id": rb.column("rerun.controls.RowId").to_pylist()}
        if timeline is not None:
            cols[timeline] = rb.column(timeline).to_pylist()
        cols["value"] = rb.column(component).to_pylist()
        frames.append(pd.DataFrame(cols))
    if not frames:
        return pd.DataFrame({**({timeline: []} if timeline else {}), "value": []})
    df = pd.concat(frames, ignore_index=True)
    df = df.sort_values(([timeline] if timeline else []) + ["row_id"], kind="stable")
    return df.drop(columns="row_id").reset_index(drop=True)


__all__ = ["open_reader", "entity_paths", "read_component"]
