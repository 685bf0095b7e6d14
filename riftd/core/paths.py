"""Where riftd finds its bundled files (configs, the demo capture) and the user's files (XDG)."""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from importlib import resources
from pathlib import Path
from typing import TextIO


def config_file(relative: str) -> Path:
    """A file shipped under configs/ (installed as riftd.configs), e.g. ``hmd/dk2.toml``."""
    return Path(str(resources.files("riftd.configs").joinpath(relative)))


def scene_file(name_or_path: str) -> Path:
    """A scene by bundled name (``spheres``) or by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or os.sep in name_or_path:
        return p
    return config_file(f"scenes/{name_or_path}.toml")


def bundled_capture() -> Path:
    """The small synthetic DK2 capture that `make demo` replays."""
    return Path(str(resources.files("riftd.data").joinpath("demo.pcapng")))


def runtime_dir() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base:
        return Path(base) / "riftd"
    return Path(f"/tmp/riftd-{os.getuid()}")


def default_socket() -> Path:
    env = os.environ.get("RIFTD_SOCKET")
    return Path(env) if env else runtime_dir() / "riftd.sock"


def user_config() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "riftd" / "riftd.toml"


class UnsafePathError(OSError):
    """A path riftd refuses to use as it stands (a symlink, another user's directory, a FIFO where a
    file belongs, over a size limit); the message names the path and what is wrong."""


def _mode_text(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISLNK, "a symbolic link"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def private_dir(path: Path, *, fix_mode: bool = True, insecure: bool = False) -> None:
    """Make sure ``path`` is a directory only this user can write: create it (0700) if missing; refuse a
    symlink, a non-directory, or a directory owned by another user (root excepted); a directory other
    users can write is refused unless ``insecure`` (or, when it is ours and ``fix_mode``, made 0700).

    Checks go through a descriptor opened with O_NOFOLLOW, so what is checked is what is changed.
    """
    path = Path(path)
    if not os.path.lexists(path):
        path.mkdir(parents=True, mode=0o700, exist_ok=True)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR):
            kind = _mode_text(os.lstat(path).st_mode)
            raise UnsafePathError(
                exc.errno, f"{path} is {kind}, not a directory; refusing to use it"
            ) from None
        raise UnsafePathError(exc.errno, f"cannot open {path}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        uid = os.getuid()
        if st.st_uid not in (uid, 0):
            raise UnsafePathError(
                errno.EPERM, f"{path} belongs to uid {st.st_uid}, not to you (uid {uid}); refusing to use it"
            )
        if st.st_mode & 0o022:
            if st.st_uid == uid and fix_mode:
                os.fchmod(fd, 0o700)
            elif not insecure:
                raise UnsafePathError(
                    errno.EPERM,
                    f"{path} is mode {stat.S_IMODE(st.st_mode):o}: other users can write it, so they could "
                    "replace what riftd puts there; use a private directory (e.g. $XDG_RUNTIME_DIR), or "
                    "pass --insecure-socket-dir if you accept that",
                )
        elif st.st_uid == uid and fix_mode and st.st_mode & 0o077:
            os.fchmod(fd, 0o700)
    finally:
        os.close(fd)


def read_regular_file(path: Path, limit: int, what: str = "file") -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes: the one safe-file rule for every file
    riftd reads because a user or a file named it (scenes, meshes and their side files).

    Refuses anything else (a FIFO would block, /dev/zero never ends) and a symlink: a first ``stat``
    only words the error; the file is opened with O_NOFOLLOW|O_NONBLOCK (a FIFO swapped in cannot
    block the open), and what decides is ``fstat`` of that descriptor (type and size), so what is
    checked is what is read; reading stops one byte past ``limit`` (a file that grows is refused)."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise UnsafePathError(errno.ENOENT, f"{what} {path}: no such file") from None
    except OSError as exc:
        raise UnsafePathError(exc.errno, f"{what} {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise UnsafePathError(errno.EINVAL, f"{what} {path} is {_mode_text(st.st_mode)}; expected a file")
    if st.st_size > limit:
        raise UnsafePathError(errno.EFBIG, f"{what} {path} is {st.st_size} bytes, over the limit of {limit}")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        why = "is a symbolic link; give the real path" if exc.errno == errno.ELOOP else exc.strerror
        raise UnsafePathError(exc.errno, f"{what} {path}: {why}") from None
    try:
        fst = os.fstat(fd)
        if not stat.S_ISREG(fst.st_mode):  # swapped between stat and open
            raise UnsafePathError(
                errno.EINVAL, f"{what} {path} is {_mode_text(fst.st_mode)}; expected a file"
            )
        if fst.st_size > limit:
            raise UnsafePathError(
                errno.EFBIG, f"{what} {path} is {fst.st_size} bytes, over the limit of {limit}"
            )
        chunks, total = [], 0
        while total <= limit:
            chunk = os.read(fd, min(1 << 16, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    finally:
        os.close(fd)
    if total > limit:
        raise UnsafePathError(errno.EFBIG, f"{what} {path} grew past the limit of {limit} bytes")
    return b"".join(chunks)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` as ``path`` all at once: a temporary file in the same directory (O_EXCL, never
    following a link), flushed, then renamed over ``path``. A full disk leaves the old file (or none)
    and raises OSError naming the path, never a truncated file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except FileExistsError:
        os.unlink(tmp)  # ours from an earlier crash: the name carries our pid
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.replace(tmp, path)
    except OSError as exc:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OSError(exc.errno, f"cannot write {path}: {exc.strerror}") from None


class AtomicTextOutput:
    """A text output file (``--trace``) that appears only when complete: written to a temporary
    file beside it, renamed over it by ``commit``. A write error (a full disk) does not raise into
    the producer, which keeps working: it is kept in ``error``, later writes are dropped, and
    ``commit`` removes the temporary file and returns the error, so nothing half-written is left."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self.error: str | None = None
        try:
            self._fh: TextIO = open(self._tmp, "w", newline="", encoding="utf-8")
        except OSError as exc:
            raise OSError(exc.errno, f"cannot write {self.path}: {exc.strerror}") from None

    def _failed(self, exc: OSError) -> None:
        if self.error is None:
            self.error = f"cannot write {self.path}: {exc.strerror or exc}"

    def write(self, text: str) -> int:
        if self.error is None:
            try:
                return self._fh.write(text)
            except OSError as exc:
                self._failed(exc)
        return 0

    def flush(self) -> None:
        if self.error is None:
            try:
                self._fh.flush()
            except OSError as exc:
                self._failed(exc)

    def commit(self) -> str | None:
        """Finish: rename into place, or remove the partial file. Returns the error, or None."""
        if self.error is None:
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError as exc:
                self._failed(exc)
        with contextlib.suppress(OSError):
            self._fh.close()
        if self.error is None:
            try:
                os.replace(self._tmp, self.path)
            except OSError as exc:
                self._failed(exc)
        if self.error is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)
        return self.error
