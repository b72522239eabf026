"""Atomic files under the data root: complete under their final name, readable like any other file."""
import os
import stat
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pytest

from tasks import store


def _mode(p):
    return stat.S_IMODE(p.stat().st_mode)


WRITE_ALL = """
import sys
from pathlib import Path
import pyarrow as pa
from tasks import store
d = Path(sys.argv[1])
(d / "plain.txt").write_text("x")
store.write_parquet(pa.table({"a": [1, 2]}), d / "t.parquet")
store.write_json({"b": [1]}, d / "sub" / "m.json")
store.write_text("hello", d / "r.md")
store.write_bytes(b"PNG", d / "f.png")
"""


@pytest.mark.parametrize("umask", ["022", "027"])
def test_every_writer_leaves_a_whole_file_with_the_usual_mode(tmp_path, umask):
    """Under the process's umask, each writer's file gets the mode a plain open() gives (not mkstemp's
    0600: others on a shared root can read it). The module reads the umask at import, so each umask
    runs in a fresh interpreter."""
    root = Path(__file__).resolve().parents[1]
    subprocess.run(["sh", "-c", f'umask {umask} && exec "$0" -c "$1" "$2"', sys.executable, WRITE_ALL, str(tmp_path)],
                   cwd=root, check=True, env={**os.environ, "PYTHONPATH": str(root)})
    paths = [tmp_path / "t.parquet", tmp_path / "sub" / "m.json", tmp_path / "r.md", tmp_path / "f.png"]
    plain = _mode(tmp_path / "plain.txt")
    assert plain == 0o666 & ~int(umask, 8)
    for p in paths:
        assert _mode(p) == plain, p
    assert store.read_json(paths[1]) == {"b": [1]} and paths[2].read_text() == "hello"
    assert not list(tmp_path.rglob(".*.tmp"))


def test_a_failed_write_leaves_neither_the_file_nor_a_temporary(tmp_path):
    def boom(tmp):
        open(tmp, "w").write("half")
        raise RuntimeError("killed")
    with pytest.raises(RuntimeError, match="killed"):
        store._atomic(tmp_path / "x.json", boom)
    assert list(tmp_path.iterdir()) == []


def test_a_table_digest_follows_the_values_not_their_order_chunks_or_file():
    t = pa.table({"scene_id": ["b", "a", "c"], "p_fall": [0.4, 0.1, 0.9], "image": [b"\x00", b"\x01\x02", b""]})
    d = store.table_digest(t, ["scene_id"])
    shuffled = pa.concat_tables([t.slice(2), t.slice(0, 2)])  # other row order, two chunks
    assert store.table_digest(shuffled, ["scene_id"]) == d
    assert store.table_digest(t.select(["image", "p_fall", "scene_id"]), ["scene_id"]) == d  # column order
    moved = t.set_column(1, "p_fall", pa.array([0.45, 0.1, 0.9]))  # on the same side of 0.5: still a change
    assert store.table_digest(moved, ["scene_id"]) != d
    other_bytes = t.set_column(2, "image", pa.array([b"\x00", b"\x01\x03", b""]))
    assert store.table_digest(other_bytes, ["scene_id"]) != d
    # bytes are length-prefixed: moving a byte across a value boundary is another table
    split = t.set_column(2, "image", pa.array([b"\x02\x00", b"\x01", b""]))  # a, b, c: 01 02 00 either way
    assert store.table_digest(split, ["scene_id"]) != d
