"""Output folders and files of a run: checked before it starts, never half written, never mixed.

* :func:`check_out_dir` refuses an ``--out`` that is a file, lies under a file or cannot be
  written, before any work starts; :func:`make_out_dir` creates it (an OSError is an
  :class:`~cdec_sumo.errors.InputError`).
* :func:`atomic_write` (and :func:`write_table`, :func:`write_json`) write a temporary file
  beside the target, fsync it and rename it over the target, with the mode a plain ``open``
  would give (``0o666 & ~umask``; a bare ``mkstemp`` file stays 0600).
* :func:`sigint_deferred` holds Ctrl-C back while a set of files is committed, so an interrupt
  never splits a commit; the interrupt is raised when the block ends.
* :class:`BatchTables` grows tables batch by batch: each table is a Parquet dataset folder
  (``kpis.parquet/part-00000000.parquet``, one part per batch: ``pd.read_parquet`` reads the
  folder as one table), each CSV is appended, and ``manifest.json``, written last, says which
  batches are complete and how many rows each file holds. Appending is linear in the number of
  batches; an earlier run's files of the same names are removed first.

Imports pandas and the standard library only.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import pandas as pd

from .errors import InputError

MANIFEST = "manifest.json"
_PART = "part-{:08d}.parquet"
_umask: int | None = None


def file_mode() -> int:
    """``0o666 & ~umask``: the mode ``open(path, "w")`` gives a new file."""
    global _umask
    if _umask is None:
        _umask = os.umask(0)  # reading the umask means setting it: put it straight back
        os.umask(_umask)
    return 0o666 & ~_umask


def check_out_dir(path: str | os.PathLike, flag: str = "--out") -> None:
    """An output folder: an existing folder we may write in, or one that can be created."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(flag, None, f"{p} exists and is not a folder")
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise InputError(flag, None, f"{p} cannot be created: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(flag, None, f"{p} cannot be {'written' if probe == p else 'created'}: "
                                     f"{probe} is not writable")


def make_out_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    p = Path(path)
    check_out_dir(p, flag)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(flag, None, f"{p} cannot be created: {err.strerror or err}") from None
    return p


def atomic_write(path: str | os.PathLike, write: Callable[[str], Any]) -> Path:
    """``write(tmp_path)`` then rename over ``path``: readers see the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, file_mode())
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_table(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """A DataFrame as Parquet or CSV (by suffix), atomically."""
    path = Path(path)
    if path.suffix == ".parquet":
        return atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))
    if path.suffix == ".csv":
        return atomic_write(path, lambda tmp: df.to_csv(tmp, index=False))
    raise ValueError(f"{path}: unknown table format (use .parquet or .csv)")


def write_text(path: str | os.PathLike, text: str) -> Path:
    """A text file, atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """JSON, atomically; numpy scalars are written as floats."""
    return write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


_deferring = False


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold SIGINT back inside the block and raise KeyboardInterrupt after it, if one came.

    Nested blocks defer to the outermost one. Outside the main thread (where Python delivers
    no signals) the block simply runs.
    """
    global _deferring
    if _deferring or threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    _deferring = True
    try:
        yield
    finally:
        _deferring = False
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


class BatchTables:
    """Tables of one run in ``out``, grown by whole batches, with ``manifest.json`` written last.

    ``tables``: Parquet dataset folders (``"kpis.parquet"``); ``csv``: CSV file -> the table it
    copies (``{"kpis.csv": "kpis.parquet"}``); ``meta``: what the manifest also records.
    """

    def __init__(self, out: Path, tables: Sequence[str], csv: dict[str, str], meta: dict[str, Any],
                 extra_files: Sequence[str] = ()):
        self.out, self.tables, self.csv, self.meta = Path(out), list(tables), dict(csv), dict(meta)
        self.batches = 0
        self.rows = {name: 0 for name in [*self.tables, *self.csv]}
        self.csv_bytes = {name: 0 for name in self.csv}
        self.files: list[str] = []
        self._clear([*self.tables, *self.csv, *extra_files])
        for name in self.tables:
            (self.out / name).mkdir()
        self._write_manifest("running")

    def _clear(self, names: Sequence[str]) -> None:
        """Remove an earlier run's files of these names (the manifest first: it vouches for them)."""
        for name in [MANIFEST, *names]:
            p = self.out / name
            if p.is_dir() and not p.is_symlink():
                strangers = [q.name for q in p.iterdir()
                             if not (q.name.startswith("part-") or q.name.startswith(".part-"))]
                if strangers:
                    raise InputError("--out", None, f"{p} holds files not written by cdec-sumo "
                                                    f"({strangers[0]}); choose another --out")
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()

    def append(self, frames: dict[str, pd.DataFrame], **counts: int) -> None:
        """Commit one batch: a part per table, rows appended to each CSV, then the manifest.

        Ctrl-C waits for the commit; any error inside it (a full disk) undoes the batch's files.
        """
        before = (self.batches, dict(self.rows), dict(self.csv_bytes), dict(self.meta))
        with sigint_deferred():
            parts: list[Path] = []
            try:
                for name in self.tables:
                    part = self.out / name / _PART.format(self.batches)
                    parts.append(part)
                    atomic_write(part, lambda tmp, df=frames[name]: df.to_parquet(tmp, index=False))
                    self.rows[name] += len(frames[name])
                for name, table in self.csv.items():
                    path = self.out / name
                    with open(path, "a") as f:
                        f.write(frames[table].to_csv(index=False, header=self.batches == 0))
                        f.flush()
                        os.fsync(f.fileno())
                    os.chmod(path, file_mode())
                    self.rows[name] += len(frames[table])
                    self.csv_bytes[name] = path.stat().st_size
                for key, value in counts.items():
                    self.meta[key] = self.meta.get(key, 0) + value
                self.batches += 1
                self._write_manifest("running")
            except BaseException:
                self.batches, self.rows, self.csv_bytes, self.meta = before
                for part in parts:
                    part.unlink(missing_ok=True)
                for name in self.csv:
                    if (self.out / name).exists():
                        os.truncate(self.out / name, self.csv_bytes[name])
                raise

    def add_file(self, name: str, write: Callable[[Path], Any]) -> None:
        """A file derived from the committed batches (e.g. ``summary.json``), named in the manifest."""
        write(self.out / name)
        self.files.append(name)

    def finish(self, status: str) -> None:
        """The final manifest: ``complete``, ``interrupted`` or ``failed``."""
        self._write_manifest(status)

    def _write_manifest(self, status: str) -> None:
        write_json(self.out / MANIFEST, {
            **self.meta, "status": status, "batches": self.batches,
            "tables": {name: {"parts": self.batches, "rows": self.rows[name]} for name in self.tables},
            "csv": {name: {"rows": self.rows[name], "bytes": self.csv_bytes[name]} for name in self.csv},
            "files": list(self.files),
        })


__all__ = ["BatchTables", "atomic_write", "check_out_dir", "file_mode", "make_out_dir", "sigint_deferred",
           "write_json", "write_table", "MANIFEST"]
