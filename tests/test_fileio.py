import os
import stat
import subprocess
import sys
import time

import pytest

from hspose.fileio import (
    atomic_write,
    atomic_write_bytes,
    file_mode,
    parallel_map,
    remove_orphan_temps,
)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "sub" / "file.bin"
    atomic_write_bytes(target, b"first")

    def failing(handle):
        handle.write(b"partial")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(target, failing)
    assert target.read_bytes() == b"first"
    assert [p.name for p in target.parent.iterdir()] == ["file.bin"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_files_get_the_mode_open_gives_under_the_umask(tmp_path, umask):
    # A fresh interpreter per umask: the mode is read once per process.
    code = (
        "import os, sys; from pathlib import Path; from hspose.fileio import atomic_write_bytes, atomic_write_json;"
        f"os.umask({umask}); d = Path(sys.argv[1]);"
        "atomic_write_bytes(d / 'a.bin', b'x', fsync=False); atomic_write_json(d / 'b.json', {'k': 1});"
        "open(d / 'plain', 'w').close()"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, env={**os.environ})
    plain = stat.S_IMODE((tmp_path / "plain").stat().st_mode)
    assert plain == 0o666 & ~umask
    for name in ("a.bin", "b.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == plain, name
    assert (tmp_path / "b.json").read_text() == '{"k": 1}\n'


def test_file_mode_matches_this_process_umask():
    umask = os.umask(0o022)
    os.umask(umask)
    assert file_mode() == 0o666 & ~umask


def test_remove_orphan_temps_takes_only_atomic_write_leftovers(tmp_path):
    orphans = [tmp_path / ".step_0000004.pt.k3j_9xq2.tmp", tmp_path / ".config.yaml.abcdefgh.tmp"]
    keep = [tmp_path / "step_0000004.pt", tmp_path / ".hidden.tmp", tmp_path / "notes.abcdefgh.tmp",
            tmp_path / ".x.ABCDEFGH.tmp"]
    for path in orphans + keep:
        path.write_bytes(b"1")
    (tmp_path / ".dir.abcdefgh.tmp").mkdir()  # a folder is never removed
    assert remove_orphan_temps(tmp_path) == sorted(orphans)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([p.name for p in keep] + [".dir.abcdefgh.tmp"])
    assert remove_orphan_temps(tmp_path / "missing") == []


def test_remove_orphan_temps_spares_fresh_files_when_asked(tmp_path):
    old, fresh = tmp_path / ".a.bin.aaaaaaaa.tmp", tmp_path / ".b.bin.bbbbbbbb.tmp"
    for path in (old, fresh):
        path.write_bytes(b"1")
    an_hour_ago = time.time() - 3600
    os.utime(old, (an_hour_ago, an_hour_ago))
    assert remove_orphan_temps(tmp_path, older_than_s=60) == [old]
    assert fresh.exists()


def test_a_failed_atomic_write_leaves_nothing_for_the_cleaner(tmp_path):
    with pytest.raises(ValueError):
        atomic_write(tmp_path / "f", lambda handle: (_ for _ in ()).throw(ValueError("boom")))
    assert remove_orphan_temps(tmp_path) == [] and list(tmp_path.iterdir()) == []


_SEEN = []


def _remember(*values):
    _SEEN.extend(values)


def _square(x):
    return x * x + (_SEEN[0] if _SEEN else 0)


@pytest.mark.parametrize("workers", [1, 2])
def test_parallel_map_runs_every_task_once_with_its_initializer(workers):
    _SEEN.clear()
    results = list(parallel_map(_square, list(range(20)), workers=workers, initializer=_remember, initargs=(1000,)))
    assert sorted(results) == [1000 + x * x for x in range(20)]
    _SEEN.clear()
    assert list(parallel_map(_square, [], workers=workers)) == []
