"""marse_jax.outputs: paths refused before any work, nothing replaced unless forced, results moved in whole."""
import os
import stat

import pytest

from marse_jax import outputs as O


def test_check_file_refuses_each_bad_path_naming_the_argument(tmp_path):
    (tmp_path / "dir.toml").mkdir()
    (tmp_path / "f").write_text("x")
    (tmp_path / "there.toml").write_text("mine")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    cases = {str(tmp_path / "dir.toml"): "is a folder", str(tmp_path / "f" / "g.toml"): "is a file",
             str(tmp_path / "there.toml"): "--force", str(tmp_path / "x.txt"): "end in .toml"}
    if os.geteuid() != 0:  # root writes anywhere
        cases[str(ro / "a.toml")] = "not writable"
    for path, words in cases.items():
        with pytest.raises(O.OutputError, match=words) as exc:
            O.check_file(path, "--out", suffix=".toml")
        assert str(exc.value).startswith("--out ")
    O.check_file(str(tmp_path / "there.toml"), "--out", force=True, suffix=".toml")
    O.check_file(str(tmp_path / "new" / "deeper" / "a.toml"), "--out", suffix=".toml")
    assert (tmp_path / "there.toml").read_text() == "mine"


def test_an_output_folder_is_proven_writable_and_nothing_is_left(tmp_path):
    """A permission check passes for root where the file system refuses (/proc): the folder is made
    and a file written in it before any work, then both removed again."""
    if os.path.isdir("/proc/self"):
        for check in (lambda p: O.check_file(p + "/x.toml", "--out", suffix=".toml"), lambda p: O.check_folder(p, "--out")):
            with pytest.raises(O.OutputError, match="cannot be created|not writable") as exc:
                check("/proc/marse/deeper")
            assert str(exc.value).startswith("--out ")
    O.check_file(str(tmp_path / "new" / "deeper" / "a.toml"), "--out", suffix=".toml")
    O.check_folder(str(tmp_path / "other" / "out"), "--out")
    assert os.listdir(tmp_path) == []


def test_check_folder(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "a").write_text("x")
    (tmp_path / "empty").mkdir()
    (tmp_path / "f").write_text("x")
    for path, words in ((tmp_path / "full", "not empty"), (tmp_path / "f", "is a file"), (tmp_path / "f" / "sub", "is a file")):
        with pytest.raises(O.OutputError, match=words):
            O.check_folder(str(path), "--out")
    O.check_folder(str(tmp_path / "empty"), "--out")
    O.check_folder(str(tmp_path / "full"), "--out", force=True)


def test_staged_folder_replaces_in_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with O.staged_folder(str(out)) as tmp:
            open(os.path.join(tmp, "new.txt"), "w").write("half")
            raise RuntimeError("killed mid-way")
    assert os.listdir(out) == ["old.txt"] and sorted(os.listdir(tmp_path)) == ["out"]
    # a staging folder left by a killed run is cleaned by the next run into the same target
    (tmp_path / ".out.staging-stale").mkdir()
    with O.staged_folder(str(out)) as tmp:
        open(os.path.join(tmp, "new.txt"), "w").write("new")
    assert os.listdir(out) == ["new.txt"] and sorted(os.listdir(tmp_path)) == ["out"]
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o777 & ~_umask()


def test_write_file_is_atomic_and_readable_by_others(tmp_path):
    p = tmp_path / "a" / "g.toml"
    O.write_file(str(p), "x = 1\n")
    assert p.read_text() == "x = 1\n"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o666 & ~_umask()
    assert os.listdir(p.parent) == ["g.toml"]


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m
