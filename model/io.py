"""File-system helpers shared by the data sets, the bundle and the reports: directories written
atomically, JSON files, and the fingerprint that tells data sets apart.

`atomic_directory(out)` yields a fresh temporary sibling `.NAME.tmp-XXXX`; when the block ends
it fsyncs every file and the directory and puts it at `out` in one step:

- `out` does not exist: one `rename`, atomic on every POSIX file system;
- `out` exists: one `renameat2(RENAME_EXCHANGE)` (Linux 3.15+ on ext4, xfs, btrfs, tmpfs,
  overlayfs), which swaps the two directories atomically; the old one, now at the temporary
  name, is then removed. A reader or a killed writer finds the old or the new directory at
  `out`, never neither and never a mixture.
- where the exchange is missing (another kernel or file system), `out` is renamed aside and the
  new directory renamed in right after: two renames with nothing at `out` between them (the
  window is those two system calls, with nothing else in between; it is logged as not atomic).
  A kill inside it leaves nothing at `out`: the new directory at its temporary name and the old
  one at `.NAME.tmp-XXXX-old`, both removed by the next write.

A later `atomic_directory(out)` removes the temporaries a killed one left (one writer per
path is assumed).
"""

import ctypes
import errno
import hashlib
import json
import logging
import os
import shutil
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

TEMP_MARK = ".tmp-"  # temporaries are ".<name>.tmp-XXXX" siblings of the directory they replace

log = logging.getLogger("dspp.io")

AT_FDCWD, RENAME_EXCHANGE = -100, 2


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (renameat2 RENAME_EXCHANGE). False where the
    system or the file system lacks it."""
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove the temporaries a killed `atomic_directory(out)` left beside `out` (its new files
    not yet swapped in, or the old directory swapped out but not yet deleted)."""
    out = Path(out)
    stale = sorted(out.parent.glob(f".{out.name}{TEMP_MARK}*"))
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return stale


def swap_in(tmp: Path, out: Path) -> None:
    """Put the finished directory `tmp` at `out`: a rename when `out` is new, an exchange when it
    exists (the old directory then sits at `tmp` and is removed)."""
    if not out.exists():
        os.rename(tmp, out)
    elif exchange(tmp, out):
        shutil.rmtree(tmp)
    else:
        log.warning("%s: this file system cannot exchange directories; replacing it takes two "
                    "renames, with nothing at the path between them", out)
        old = tmp.with_name(tmp.name + "-old")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old)
    fsync_directory(out.parent)


def _sync_tree(root: Path) -> None:
    """fsync every file below `root` and every directory, deepest first, and set the modes a
    reader needs (mkdtemp makes the directory 0700)."""
    for directory, _, files in os.walk(root, topdown=False):
        for name in files:
            path = Path(directory, name)
            path.chmod(0o644)
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
        Path(directory).chmod(0o755)
        fsync_directory(Path(directory))


@contextmanager
def atomic_directory(out: Path) -> Iterator[Path]:
    """Yield a fresh temporary sibling of `out` to write into; when the block ends without an
    exception, make it durable and put it at `out` (see the module's docstring). On an exception
    the temporary is removed and `out` is left as it was."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}{TEMP_MARK}", dir=out.parent))
    try:
        yield tmp
        _sync_tree(tmp)
        swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write(path: Path, write: Callable[[BinaryIO], object],
                 temporary: Path | None = None) -> None:
    """One file replaced whole: `write(handle)` fills a temporary beside it (`temporary`,
    default `PATH.tmp`), which is fsynced and renamed onto `path`, and the directory fsynced. A
    reader or a killed writer finds the old file or the new one, at worst with a temporary
    left over."""
    path = Path(path)
    tmp = temporary or path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        write(handle)
        handle.flush()
        os.fsync(handle.fileno())
    tmp.chmod(0o644)
    os.replace(tmp, path)
    fsync_directory(path.parent)


def write_json(path: Path, value: Any) -> None:
    """Indented JSON with sorted keys and a final newline (diffable manifests and reports)."""
    Path(path).write_text(json.dumps(value, indent=2, sort_keys=True) + "\n")


def fingerprint(*arrays: np.ndarray) -> str:
    """A short sha256 of the arrays' bytes, to tell data sets apart in manifests."""
    digest = hashlib.sha256()
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


def read_text(path: Path, error: Callable[[str], Exception]) -> str:
    """A text file, UTF-8 with undecodable bytes replaced; `error("PATH: cannot read (why)")`
    raised when it cannot be read."""
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as failure:
        raise error(f"{path}: cannot read ({failure.strerror})") from None


def read_toml(path: Path, what: str, kind: str = "TOML file") -> dict:
    """A TOML file; a ValueError naming the file, `what` it holds and why, when it cannot be read
    or is not a valid `kind`."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as failure:
        raise ValueError(f"{path}: cannot read {what} ({failure.strerror})") from None
    except tomllib.TOMLDecodeError as failure:
        raise ValueError(f"{path}: not a valid {kind} ({failure})") from None
