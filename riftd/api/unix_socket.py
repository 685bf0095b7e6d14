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

from riftd.core import paths

log = logging.getLogger("riftd.api.server")


def listen_backlog() -> int:
    """The kernel's ceiling for a listen backlog (net.core.somaxconn), so a burst of connects waits
    in the queue instead of failing with EAGAIN."""
    try:
        return max(socket.SOMAXCONN, int(Path("/proc/sys/net/core/somaxconn").read_text()))
    except (OSError, ValueError):
        return socket.SOMAXCONN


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

    def __init__(self, path: Path, insecure: bool = False):
        """``insecure``: serve even in a directory other users can write (``--insecure-socket-dir``)."""
        self.path = Path(path)
        self.insecure = insecure
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._lock_fd: int | None = None
        self._inode: tuple[int, int] | None = None

    def _prepare_dir(self) -> None:
        """The socket's directory must be one only this user can write (else another user could swap
        the socket for theirs): riftd's own runtime directory is created or tightened to 0700; any other
        directory is refused if it is a symlink, another user's, or writable by others (unless the user
        accepted that with ``insecure``)."""
        d = self.path.parent
        own = d == paths.runtime_dir()
        try:
            paths.private_dir(d, fix_mode=own, insecure=self.insecure)
        except paths.UnsafePathError as exc:
            raise ServerError(f"refusing the socket directory: {exc}") from None
        if self.insecure and os.lstat(d).st_mode & 0o022:
            log.warning(
                "serving in %s, which other users can write (--insecure-socket-dir): they could replace "
                "the socket",
                d,
            )

    def _open_lock(self) -> int:
        """Open (or create) the lock file without following a planted link, and only if it is our own
        regular file: opening it truncates it, which must never reach some other file."""
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        # The link first: opening one in a sticky directory can fail with EACCES (fs.protected_symlinks)
        # before O_NOFOLLOW's ELOOP, which would hide what is wrong behind "Permission denied".
        with contextlib.suppress(OSError):
            if stat.S_ISLNK(os.lstat(self.lock_path).st_mode):
                raise ServerError(f"{self.lock_path} is a symbolic link; refusing to open it (remove it)")
        try:
            fd = os.open(self.lock_path, flags, 0o600)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ServerError(
                    f"{self.lock_path} is a symbolic link; refusing to open it (remove it)"
                ) from None
            raise ServerError(f"cannot open the lock {self.lock_path}: {exc.strerror}") from None
        st = os.fstat(fd)
        problem = (
            "is not a regular file"
            if not stat.S_ISREG(st.st_mode)
            else f"belongs to uid {st.st_uid}"
            if st.st_uid != os.getuid()
            else "has other hard links"
            if st.st_nlink != 1
            else None
        )
        if problem:
            os.close(fd)
            raise ServerError(f"{self.lock_path} {problem}; refusing to use it as riftd's lock (remove it)")
        os.set_blocking(fd, True)
        return fd

    def bind(self) -> socket.socket:
        self._prepare_dir()
        fd = self._open_lock()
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
            sock.listen(listen_backlog())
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
