"""The socket file: a 0700 directory, an instance lock, a 0600 socket, and systemd's hand-over.

Order matters (as in Monado's IPC server): take ``<socket>.lock`` (flock, holding our pid) first,
and only then remove a stale socket, so a running instance is never robbed of its path. Under
socket activation systemd owns the socket (fd 3) and removes it itself.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import socket
import stat
from pathlib import Path

from riftd import paths

log = logging.getLogger("riftd.server")


class ServerError(RuntimeError):
    """Cannot serve (socket in use, path not a socket, ...): the message says what to do."""


def systemd_listen_socket() -> socket.socket | None:
    """The listening socket systemd passed (sd_listen_fds(3): fd 3, LISTEN_PID is us), or None."""
    if os.environ.get("LISTEN_PID") != str(os.getpid()):
        return None
    try:
        n = int(os.environ.get("LISTEN_FDS", "0"))
    except ValueError:
        return None
    if n < 1:
        return None
    for var in ("LISTEN_PID", "LISTEN_FDS", "LISTEN_FDNAMES"):
        os.environ.pop(var, None)  # not inherited by children
    sock = socket.socket(fileno=3)
    if sock.family != socket.AF_UNIX or sock.type != socket.SOCK_STREAM:
        raise ServerError(
            f"systemd passed fd 3 as {sock.family!r}/{sock.type!r}; riftd.socket must be a "
            "ListenStream= Unix socket"
        )
    return sock


def sd_notify(message: str) -> bool:
    """Send a systemd notification (``READY=1``...) when run as Type=notify; no-op otherwise."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(message.encode(), addr)
        return True
    except OSError as exc:
        log.warning("sd_notify failed: %s", exc)
        return False


class SocketPath:
    """Owns a socket path: the 0700 directory, the instance lock, the 0600 socket, and cleanup."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._lock_fd: int | None = None
        self._inode: tuple[int, int] | None = None

    def _prepare_dir(self) -> None:
        d = self.path.parent
        if not d.exists():
            d.mkdir(parents=True, mode=0o700)
            os.chmod(d, 0o700)  # mkdir's mode is filtered by the umask
            return
        st = d.stat()
        if d == paths.runtime_dir() and st.st_uid != os.getuid():
            # e.g. a /tmp/riftd-<uid> fallback made by someone else: they could swap our socket for theirs
            raise ServerError(f"{d} belongs to uid {st.st_uid}, not to you; remove it or set XDG_RUNTIME_DIR")
        if st.st_uid == os.getuid() and st.st_mode & 0o077 and d == paths.runtime_dir():
            os.chmod(d, 0o700)
        elif st.st_mode & 0o077:
            log.warning(
                "socket directory %s is mode %o (not 0700); the socket itself is 0600 and other "
                "users are refused by uid",
                d,
                stat.S_IMODE(st.st_mode),
            )

    def bind(self) -> socket.socket:
        self._prepare_dir()
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ServerError(
                f"another riftd (pid {other}) is serving {self.path}; stop it, or use "
                "--socket PATH for a second instance"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        try:
            if self.path.exists() or self.path.is_symlink():
                mode = self.path.lstat().st_mode
                if not stat.S_ISSOCK(mode):
                    raise ServerError(f"{self.path} exists and is not a socket; refusing to replace it")
                self.path.unlink()  # stale: the lock says nobody serves it
                log.info("removed stale socket %s", self.path)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.bind(str(self.path))
            except OSError as exc:
                sock.close()
                hint = (
                    " (path too long for a Unix socket: 107 bytes at most)"
                    if exc.errno == errno.EINVAL or len(str(self.path)) > 107
                    else ""
                )
                raise ServerError(f"cannot bind {self.path}: {exc.strerror}{hint}") from None
            os.chmod(self.path, 0o600)  # before listen(): nobody can connect in between
            st = self.path.stat()
            self._inode = (st.st_dev, st.st_ino)
            sock.listen(128)
            sock.setblocking(False)
            return sock
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Remove the socket (if it is still the one we bound) and the lock file."""
        if self._inode is not None:
            with contextlib.suppress(OSError):
                st = self.path.stat()
                if (st.st_dev, st.st_ino) == self._inode:
                    self.path.unlink()
            self._inode = None
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                self.lock_path.unlink()
            os.close(self._lock_fd)
            self._lock_fd = None
