"""Atomic files under the data root: complete under their final name, readable like any other file."""
import os
import stat

import pyarrow as pa
import pytest

from tasks import store


def _mode(p):
    return stat.S_IMODE(p.stat().st_mode)


def test_every_writer_leaves_a_whole_file_with_the_usual_mode(tmp_path):
    mask = os.umask(0o022)
    try:
        # the module read the umask at import; files made here must follow what a plain open() would give
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        paths = [store.write_parquet(pa.table({"a": [1, 2]}), tmp_path / "t.parquet"),
                 store.write_json({"b": [1]}, tmp_path / "sub" / "m.json"),
                 store.write_text("hello", tmp_path / "r.md"),
                 store.write_bytes(b"\x89PNG", tmp_path / "f.png")]
    finally:
        os.umask(mask)
    for p in paths:
        assert _mode(p) == 0o666 & ~store._UMASK, p  # not mkstemp's 0600: others on a shared root can read it
    if store._UMASK == 0o022:
        assert _mode(paths[0]) == _mode(plain) == 0o644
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
