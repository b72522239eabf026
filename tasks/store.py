"""Files under the data root, written so that a killed run never leaves a file a later run would trust.

Every file is written to a temporary name in the same folder and renamed into place (atomic on POSIX),
so a file that exists under its final name is complete.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def recipe_digest(recipe, length: int = 16) -> str:
    """A short stable digest of a JSON-able recipe (keys sorted; other values by str): the name of what an
    output depends on, in folder names, digests and tags."""
    return hashlib.sha256(json.dumps(recipe, sort_keys=True, default=str).encode()).hexdigest()[:length]


def table_digest(table: pa.Table, sort_by=(), length: int = 16) -> str:
    """A digest of a table's values (its rows in `sort_by` order, columns by name), however it is chunked
    or stored: not of a file's bytes, which name the pyarrow version that wrote them. Floats by their exact
    repr, bytes as they are."""
    if sort_by:
        table = table.sort_by([(k, "ascending") for k in sort_by])
    h = hashlib.sha256()
    for name in sorted(table.column_names):
        h.update(json.dumps([name, str(table.schema.field(name).type)]).encode())
        for v in table.column(name).to_pylist():
            b = v if isinstance(v, bytes) else json.dumps(v).encode()
            h.update(len(b).to_bytes(8, "little") + b)
    return h.hexdigest()[:length]


@functools.lru_cache(maxsize=8)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def file_digest(path) -> str:
    """The content's digest (read once per size and modification time): a file replaced under the same
    name is a new input, and the same file under another path is the same one."""
    st = os.stat(path)
    return _file_digest(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def _read_umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it: done once, at import, before threads
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _atomic(path: Path, write) -> Path:
    """Write via `write(tmp)` to a temporary in the same folder, flush it to disk, then rename it into place
    and flush the folder: after a crash or power loss the final name holds the whole file or no file.
    mkstemp makes its file 0600; the final file gets the mode any other file would (0666 less the umask),
    so others sharing a cluster's data root can read it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
    return path


def write_parquet(table: pa.Table, path: Path) -> Path:
    return _atomic(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))


def write_json(obj, path: Path) -> Path:
    return _atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=2, sort_keys=True)))


def write_text(text: str, path: Path) -> Path:
    return _atomic(path, lambda tmp: Path(tmp).write_text(text))


def write_bytes(data: bytes, path: Path) -> Path:
    return _atomic(path, lambda tmp: Path(tmp).write_bytes(data))


def read_json(path: Path):
    with open(path) as f:
        return json.load(f)


# A temporary untouched for this long is a killed write's leftover; a younger one may be another run's
# write in flight on the same data root (a scheduled run beside a manual one), which deleting would crash.
STALE_TMP_S = 3600.0


def remove_temporaries(folder: Path, older_than_s: float = STALE_TMP_S) -> None:
    """Leftovers of killed writes: never trusted (no reader looks at them), deleted once stale."""
    now = time.time()
    for p in Path(folder).glob(".*.tmp"):
        try:
            if now - p.stat().st_mtime > older_than_s:
                p.unlink()
        except FileNotFoundError:  # renamed into place or removed meanwhile
            pass
