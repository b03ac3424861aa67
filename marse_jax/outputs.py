"""Writing results safely, for every command of the project.

* Output paths are checked before any work (:func:`check_file`, :func:`check_folder`): a path that
  cannot be written, or that holds something the run did not create, is refused with a message
  naming the argument and the fix (:class:`OutputError`); ``force=True`` (the commands' ``--force``)
  allows replacing what is there.
* One file is written to a temporary file beside it and renamed into place (:func:`write_file`).
* A folder of results is built in a temporary folder beside the target and moved into place in one
  rename (:func:`staged_folder`): a reader sees the old result or the new one, never a mix. After a
  failure, Ctrl-C or kill nothing is left but hidden ``.<name>.staging-*`` folders of killed runs,
  which the next run into the same target removes.

Files are created with the permissions of an ordinary ``open`` (0666 less the umask; 0644 usually).
"""
from __future__ import annotations

import contextlib
import glob
import os
import shutil
import tempfile


class OutputError(ValueError):
    """An output path that cannot or may not be written; the message names the argument and the fix."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_parent(path: str, arg: str) -> None:
    """Prove that the folder of ``path`` can be created and written: create its missing folders,
    write a temporary file in it, and remove both again (a permission check alone passes for root
    where the file system refuses, as under /proc)."""
    parent = os.path.dirname(os.path.abspath(path))
    probe = parent
    while not os.path.exists(probe):  # the first ancestor that exists must be a writable folder
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise OutputError(f"{arg} {path!r}: {probe!r} is a file, not a folder; choose another path")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"{arg} {path!r}: the folder {probe!r} is not writable; choose a path you can write")
    missing = []
    folder = parent
    while folder != probe:
        missing.append(folder)
        folder = os.path.dirname(folder)
    try:
        for folder in reversed(missing):
            os.mkdir(folder)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=".write-probe-")
        os.close(fd)
        os.remove(tmp)
    except OSError as exc:
        raise OutputError(f"{arg} {path!r}: the folder {parent!r} cannot be {'created' if missing else 'written'} "
                          f"({exc.strerror}); choose a path you can write") from None
    finally:
        for folder in missing:  # leave nothing behind: the run creates them when it writes
            try:
                os.rmdir(folder)
            except OSError:
                pass


def check_file(path: str, arg: str, force: bool = False, suffix: str | None = None) -> None:
    """Refuse ``path`` as an output file before any work: a folder, under a file, in an unwritable
    folder, without ``suffix``, or existing while ``force`` is False."""
    if suffix and not path.endswith(suffix):
        raise OutputError(f"{arg} {path!r}: the file must end in {suffix}")
    if os.path.isdir(path):
        raise OutputError(f"{arg} {path!r} is a folder; give a file path" + (f" ending in {suffix}" if suffix else ""))
    _check_parent(path, arg)
    if os.path.exists(path) and not force:
        raise OutputError(f"{arg} {path!r} exists; pass --force to replace it, or choose another path")


def check_folder(path: str, arg: str, force: bool = False) -> None:
    """Refuse ``path`` as an output folder before any work: a file, under a file, in an unwritable
    folder, or a folder with content while ``force`` is False."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"{arg} {path!r} is a file; give a folder path")
    _check_parent(path, arg)
    if os.path.isdir(path) and os.listdir(path) and not force:
        raise OutputError(f"{arg} {path!r} exists and is not empty; pass --force to replace it, or choose another folder")


def write_file(path: str, data, mode: str = "w") -> None:
    """Write ``data`` to a temporary file beside ``path`` and rename it into place."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".")
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _prefix(target: str) -> str:
    return os.path.join(os.path.dirname(os.path.abspath(target)), "." + os.path.basename(os.path.abspath(target)) + ".staging-")


@contextlib.contextmanager
def staged_folder(target: str):
    """``with staged_folder(out) as tmp: <write into tmp>``: on success ``tmp`` becomes ``out`` in one
    rename (an existing ``out`` -- checked by :func:`check_folder` -- is moved aside first and then
    removed); on any exception ``tmp`` is removed and ``out`` is left as it was. Staging folders left
    by killed runs into the same target are removed first."""
    target = os.path.abspath(target)
    parent = os.path.dirname(target)
    os.makedirs(parent, exist_ok=True)
    for stale in glob.glob(glob.escape(_prefix(target)) + "*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = tempfile.mkdtemp(prefix=os.path.basename(_prefix(target)), dir=parent)
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if os.path.isdir(target):
            old = tempfile.mkdtemp(prefix=os.path.basename(_prefix(target)), dir=parent)
            os.rmdir(old)
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
