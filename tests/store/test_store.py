from __future__ import annotations

import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.errors import InputError
from shared.geometry.density_grid import DensityGrid, read_grid_header
from shared.store.base import ObjectNotFound, PrefixedStore
from shared.store.local import LocalStore
from shared.store.s3 import S3Store


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return LocalStore(tmp_path / "store")
    return request.getfixturevalue("s3_store")


def test_roundtrip_list_delete(store, tmp_path: Path):
    store.put_bytes("ep/a.txt", b"hello")
    src = tmp_path / "big.bin"
    src.write_bytes(bytes(range(256)) * 40_000)
    store.put_file("ep/sub/big.bin", src)
    assert store.get_bytes("ep/a.txt") == b"hello"
    assert store.size("ep/sub/big.bin") == src.stat().st_size
    assert b"".join(store.iter_chunks("ep/sub/big.bin", 4096)) == src.read_bytes()
    assert [i.key for i in store.list("ep/")] == ["ep/a.txt", "ep/sub/big.bin"]
    got = store.get_file("ep/sub/big.bin", tmp_path / "out" / "big.bin")
    assert got.read_bytes() == src.read_bytes()
    store.delete("ep/a.txt")
    assert not store.exists("ep/a.txt")
    with pytest.raises(ObjectNotFound):
        store.get_bytes("ep/a.txt")
    store.ping()


def test_prefixed_view_and_trees(store, tmp_path: Path):
    folder = tmp_path / "tree"
    (folder / "x").mkdir(parents=True)
    (folder / "x" / "1.txt").write_text("one")
    (folder / "2.txt").write_text("two")
    view = PrefixedStore(store, "tenants/a/episodes/e1")
    assert view.put_tree("frames", folder) == ["frames/2.txt", "frames/x/1.txt"]
    assert [i.key for i in store.list("tenants/a/")] == ["tenants/a/episodes/e1/frames/2.txt",
                                                         "tenants/a/episodes/e1/frames/x/1.txt"]
    view.get_tree("frames", tmp_path / "back")
    assert (tmp_path / "back" / "x" / "1.txt").read_text() == "one"
    assert PrefixedStore(store, "tenants/b").list("") == []


def test_version_changes_when_an_object_is_rewritten_with_the_same_size(store):
    view = PrefixedStore(store, "tenants/a")
    view.put_bytes("ckpt.pt", b"first")
    before = view.version("ckpt.pt")
    assert view.version("ckpt.pt") == before
    time.sleep(0.01)  # mtime resolution of the local backend
    view.put_bytes("ckpt.pt", b"other")
    assert view.version("ckpt.pt") != before
    with pytest.raises(ObjectNotFound):
        view.version("none.pt")


def test_ranged_reads_fetch_only_what_is_read(store, tmp_path: Path):
    data = bytes(range(256)) * 4000
    view = PrefixedStore(store, "tenants/a")
    view.put_bytes("blob.bin", data)
    assert view.get_range("blob.bin", 10, 5) == data[10:15]
    assert view.get_range("blob.bin", len(data) - 3, 100) == data[-3:]
    assert view.get_range("blob.bin", len(data) + 10, 4) == b""
    with view.open("blob.bin", buffer_size=64) as fh:
        fh.seek(-7, io.SEEK_END)
        assert fh.read() == data[-7:]
        fh.seek(1000)
        assert fh.read(3) == data[1000:1003] and fh.tell() == 1003
        fh.seek(len(data) + 50)
        assert fh.read() == b"" and fh.read(4) == b""
    with pytest.raises(ObjectNotFound):
        view.open("none.bin")
    with pytest.raises(ObjectNotFound):
        view.get_range("none.bin", 0, 0)
    with pytest.raises(ValueError):
        view.get_range("blob.bin", -3, 2)
    with pytest.raises(ValueError):
        view.get_range("blob.bin", 0, -1)
    view.put_bytes("empty.bin", b"")
    assert view.get_range("empty.bin", 0, 10) == b""
    with view.open("empty.bin") as fh:
        assert fh.read() == b""

    # A density grid's header (shape, world_to_grid) through open(): a few ranges, not the whole object.
    rng = np.random.default_rng(0)
    grid = DensityGrid.create(rng.random((96, 80, 64)).astype(np.float32), np.eye(4))
    grid.save(tmp_path / "grid.npz")
    view.put_file("grid.npz", tmp_path / "grid.npz")
    fetched: list[int] = []
    original = store.get_range

    def counting(key: str, start: int, length: int) -> bytes:
        out = original(key, start, length)
        fetched.append(len(out))
        return out

    store.get_range = counting  # type: ignore[method-assign]
    with view.open("blob.bin") as fh:
        assert fh.read() == data
    assert fetched == [len(data)]  # a whole read is one request
    fetched.clear()
    with view.open("grid.npz") as fh:
        shape, w2g = read_grid_header(fh)
    assert shape == (96, 80, 64) and np.allclose(w2g, np.eye(4))
    assert 0 < sum(fetched) < 0.1 * view.size("grid.npz")


def test_s3_ranges_from_a_server_that_ignores_range_headers():
    """Some S3-compatible servers answer a ranged GET with the whole object (200, no Content-Range)."""
    data = bytes(range(256)) * 10

    class WholeObjectClient:
        def get_object(self, Bucket, Key, Range=None):
            return {"Body": io.BytesIO(data)}

        def head_object(self, Bucket, Key):
            return {"ContentLength": len(data), "ETag": '"x"'}

    store = S3Store("bucket", client=WholeObjectClient())
    assert store.get_range("k", 1000, 5) == data[1000:1005]
    with store.open("k", buffer_size=16) as fh:
        fh.seek(2000)
        assert fh.read(7) == data[2000:2007]


@pytest.mark.parametrize("key", ["", "/abs", "a/../b", "a//b", "a\\b", "./a", "a\0b", "x/" + "n" * 256,
                                 "/".join(["d" * 200] * 6)])
def test_bad_keys_refused(store, key):
    with pytest.raises(InputError):
        store.put_bytes(key, b"x")


def test_names_up_to_the_file_system_limit_round_trip(store, tmp_path: Path):
    key = "d/" + "n" * 251 + ".jpg"  # 255 bytes: the longest name a file system holds
    store.put_bytes(key, b"abc")
    assert store.get_bytes(key) == b"abc" and [i.key for i in store.list("d/")] == [key]
    out = store.get_file(key, tmp_path / "out" / key)
    assert out.read_bytes() == b"abc" and [p.name for p in out.parent.iterdir()] == [out.name]


def test_a_name_of_255_bytes_in_four_byte_characters_round_trips(store, tmp_path: Path):
    key = "d/abc" + "\U0001F600" * 63  # 3 + 63 * 4 = 255 bytes but 66 characters: the temp name is cut by bytes
    store.put_bytes(key, b"abc")
    assert store.get_bytes(key) == b"abc"
    out = store.get_file(key, tmp_path / "out" / key)
    assert out.read_bytes() == b"abc" and [p.name for p in out.parent.iterdir()] == [out.name]


def test_move_file_stores_the_file_once_and_consumes_it(store, tmp_path: Path):
    """The upload path: a staged file handed over whole (a local store on its file system renames it: same inode)."""
    src = tmp_path / "staged.part"
    src.write_bytes(bytes(range(256)) * 4_000)
    data, inode = src.read_bytes(), src.stat().st_ino
    view = PrefixedStore(store, "tenants/t/episodes/e")
    view.move_file("input/clip/a.mp4", src)
    assert not src.exists()
    assert view.get_bytes("input/clip/a.mp4") == data
    assert [i.key for i in view.list("input/")] == ["input/clip/a.mp4"]
    if isinstance(store, LocalStore):
        assert (store.root / "tenants/t/episodes/e/input/clip/a.mp4").stat().st_ino == inode  # renamed, not copied


def test_local_move_file_copies_across_file_systems(tmp_path: Path, monkeypatch):
    import errno
    import os

    store = LocalStore(tmp_path / "store")
    src = tmp_path / "staged.part"
    src.write_bytes(b"x" * 100_000)

    real_replace = os.replace
    calls: list[str] = []

    def replace_once_across(a, b):
        calls.append(str(a))
        if len(calls) == 1:  # the staged file is on another file system
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        real_replace(a, b)

    monkeypatch.setattr(os, "replace", replace_once_across)
    store.move_file("k.bin", src)
    assert store.get_bytes("k.bin") == b"x" * 100_000 and not src.exists()
    assert calls[0] == str(src) and calls[1] != str(src)  # renamed first, then copied to a temp file and that renamed
    assert [i.key for i in store.list("")] == ["k.bin"]


def test_local_write_is_atomic_when_the_writer_fails(tmp_path: Path):
    store = LocalStore(tmp_path)
    store.put_bytes("k.bin", b"old")

    def failing_writer(fh):
        fh.write(b"half")
        raise OSError("disk gone")

    with pytest.raises(OSError):
        store._atomic_write("k.bin", failing_writer)
    assert store.get_bytes("k.bin") == b"old"
    assert [i.key for i in store.list("")] == ["k.bin"]  # no temp file left behind or listed


def test_local_readers_never_see_partial_objects(tmp_path: Path):
    store = LocalStore(tmp_path)
    versions = [bytes([i]) * 2_000_000 for i in range(1, 6)]
    store.put_bytes("obj", versions[0])
    seen: list[bytes] = []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            data = store.get_bytes("obj")
            seen.append(data[:1] + data[-1:] + len(data).to_bytes(4, "big"))

    t = threading.Thread(target=reader)
    t.start()
    for v in versions[1:]:
        store.put_bytes("obj", v)
    stop.set()
    t.join()
    assert seen, "reader never ran"
    for sig in seen:
        assert sig[0] == sig[1] and int.from_bytes(sig[2:], "big") == 2_000_000


def test_a_linked_copy_shares_the_files_leaves_out_what_is_named_and_replaces_the_target(tmp_path):
    from shared.store.local import linked_copy

    src = LocalStore(tmp_path / "src")
    src.put_bytes("cameras.json", b"{}")
    src.put_bytes("nerf/checkpoint.pt", b"x")
    (tmp_path / "dst").mkdir()
    (tmp_path / "dst" / "stale.txt").write_text("old")
    linked_copy(tmp_path / "src", tmp_path / "dst", leave_out=("nerf",))
    assert sorted(p.name for p in (tmp_path / "dst").iterdir()) == ["cameras.json"]
    assert (tmp_path / "dst" / "cameras.json").stat().st_ino == (tmp_path / "src" / "cameras.json").stat().st_ino
    LocalStore(tmp_path / "dst").put_bytes("cameras.json", b"{\"new\": 1}")  # the store replaces, never edits in place
    assert src.get_bytes("cameras.json") == b"{}"
