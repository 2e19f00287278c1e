"""fileio: the one atomic write the maps, the tuning page and the command-line reports share."""

from __future__ import annotations

import errno
import json
import os
import stat

import pytest

from seetree_appliance import fileio
from seetree_appliance.errors import SeeTreeError


def test_writes_replace_keep_the_mode_and_leave_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    fileio.atomic_write_bytes(target, b"one")
    assert target.read_bytes() == b"one"
    assert stat.S_IMODE(target.stat().st_mode) == fileio.NEW_FILE_MODE
    os.chmod(target, 0o600)
    fileio.atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two" and stat.S_IMODE(target.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_a_symbolic_link_is_followed_unless_asked(tmp_path):
    real = tmp_path / "real.toml"
    real.write_text("old")
    link = tmp_path / "link.toml"
    link.symlink_to(real)
    fileio.atomic_write_bytes(link, b"new")
    assert link.is_symlink() and real.read_text() == "new"
    fileio.atomic_write_bytes(link, b"own", follow_symlinks=False)
    assert not link.is_symlink() and link.read_text() == "own" and real.read_text() == "new"


def test_a_failure_before_the_rename_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "map.geojson"
    target.write_text("old map")

    def refuse(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fileio.os, "replace", refuse)
    with pytest.raises(OSError):
        fileio.atomic_write_bytes(target, b"new map")
    assert target.read_text() == "old map"
    assert [p.name for p in tmp_path.iterdir()] == ["map.geojson"]


def test_json_reports_create_folders_and_fail_with_the_file_named(tmp_path):
    out = tmp_path / "reports" / "faults.json"
    assert fileio.write_json_file(out, {"ok": [1, 2]}) == out
    assert json.loads(out.read_text()) == {"ok": [1, 2]}
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(SeeTreeError, match=r"a_file/summary\.json: could not write the summary"):
        fileio.write_json_file(blocker / "summary.json", {}, what="the summary")
    assert blocker.read_text() == "x"


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.EDQUOT])
def test_an_injected_fault_raises_that_errno_and_leaves_the_old_file_and_no_temporary(tmp_path, code):
    target = tmp_path / "pose.json"
    fileio.atomic_write_bytes(target, b"old")
    with pytest.raises(OSError) as info:
        fileio.atomic_write_bytes(target, b"new", fault=code)
    assert info.value.errno == code
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.json"]


def test_file_sha256_reads_past_one_block_and_raises_for_a_missing_file(tmp_path):
    import hashlib

    data = bytes(range(256)) * 5000  # 1.28 MB: more than one 1 MiB block
    f = tmp_path / "model.onnx"
    f.write_bytes(data)
    assert fileio.file_sha256(f) == hashlib.sha256(data).hexdigest()
    with pytest.raises(FileNotFoundError):
        fileio.file_sha256(tmp_path / "missing.onnx")
