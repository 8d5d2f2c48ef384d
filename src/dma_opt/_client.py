"""The client side of the resident command server (``dma-opt serve``), standard library only.

``dma-opt mpc step`` spends about 1.5 s of every process on start-up that has nothing to do with
the problem: importing NumPy, SciPy and numba, and numba loading its compiled kernels from its
cache (about 1.0 s for numba alone, whatever the kernel).  A script that calls the command once
per control step pays it every time.  With ``--server`` (or ``DMA_OPT_SERVER=1``) the command is
run instead by a resident ``dma-opt serve`` process that has all of that loaded, and the solver's
tables in memory; this client starts one when none is running.  The output is the command's own,
byte for byte: the server runs the same :func:`dma_opt.cli.main` with this process's standard
output and error (passed over the socket as file descriptors) as its own, in this process's
working directory, and answers with the exit code.

Nothing here imports NumPy or the rest of dma_opt, so a call through a running server costs the
interpreter's start-up and one round trip.

The socket lives in a folder only this user can enter (``$XDG_RUNTIME_DIR/dma_opt`` or
``<tmp>/dma_opt-<uid>``, mode 0700; ``$DMA_OPT_SERVER_DIR`` overrides it) and is named after a
stamp of everything a server's answers depend on: the interpreter, the installed dma_opt source
files (path, size, modification time) and the ``DMA_OPT_*`` environment variables.  A changed
installation or environment therefore gets a new server; an old one exits when it has been idle
for its ``--idle-timeout``.  The server also checks that a connecting process belongs to the same
user (``SO_PEERCRED``).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["SERVED_COMMANDS", "code_stamp", "run_via_server", "server_dir", "socket_path",
           "stop_server"]

SERVED_COMMANDS = (("mpc", "step"),)
"""Commands the server runs: those that read their inputs and print a result, writing no file."""

DEFAULT_IDLE_TIMEOUT_S = 900.0
"""A server the client starts exits after this long without a request (15 min)."""

START_TIMEOUT_S = 120.0
"""How long the client waits for a server it started to accept connections."""

_PKG = Path(__file__).resolve().parent
_MAX_SOCKET_PATH = 107  # sun_path is 108 bytes on Linux, with the final NUL


def server_dir() -> Path:
    """The folder of the server sockets: private to this user (mode 0700), created if missing.

    Returns
    -------
    pathlib.Path
        ``$DMA_OPT_SERVER_DIR`` if set, else ``$XDG_RUNTIME_DIR/dma_opt`` when that runtime folder
        exists, else ``<tempdir>/dma_opt-<uid>``.

    Raises
    ------
    PermissionError
        The folder exists but belongs to another user or others can enter it: a socket there
        could be someone else's.
    """
    env = os.environ.get("DMA_OPT_SERVER_DIR")
    if env:
        d = Path(env).expanduser()
    else:
        run = os.environ.get("XDG_RUNTIME_DIR")
        d = (Path(run) / "dma_opt" if run and os.path.isdir(run)
             else Path(tempfile.gettempdir()) / f"dma_opt-{os.getuid()}")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = d.stat()
    if st.st_uid != os.getuid() or stat.S_IMODE(st.st_mode) & 0o077:
        raise PermissionError(
            f"server folder {d} must belong to this user with mode 0700 but has owner uid "
            f"{st.st_uid} and mode {stat.S_IMODE(st.st_mode):o}; remove it or set "
            "DMA_OPT_SERVER_DIR to a private folder")
    return d


def code_stamp() -> str:
    """A short hash of what a server's answers depend on (see the module docstring).

    Returns
    -------
    str
        16 hexadecimal digits.
    """
    h = hashlib.sha256()
    h.update(sys.executable.encode())
    h.update(sys.version.encode())
    for root, dirs, files in os.walk(_PKG):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for f in sorted(files):
            if f.endswith(".py"):
                p = os.path.join(root, f)
                st = os.stat(p)
                h.update(f"{p}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    for k in sorted(os.environ):
        if k.startswith("DMA_OPT_") and k not in ("DMA_OPT_SERVER", "DMA_OPT_SERVER_DIR"):
            h.update(f"{k}={os.environ[k]}\n".encode())
    return h.hexdigest()[:16]


def socket_path(stamp: str | None = None) -> Path:
    """The socket of the server for this installation and environment.

    Parameters
    ----------
    stamp : str, optional
        A :func:`code_stamp` (default: computed now).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    OSError
        The path is too long for a Unix socket, or the folder is not private
        (:func:`server_dir`).
    """
    path = server_dir() / f"serve-{stamp or code_stamp()}.sock"
    if len(os.fsencode(path)) > _MAX_SOCKET_PATH:
        raise OSError(f"the socket path {path} is longer than the {_MAX_SOCKET_PATH} bytes a "
                      "Unix socket may have; set DMA_OPT_SERVER_DIR to a shorter folder")
    return path


def _send(sock: socket.socket, obj: dict, fds: Sequence[int] = ()) -> None:
    data = (json.dumps(obj) + "\n").encode()
    if fds:
        socket.send_fds(sock, [data], list(fds))
    else:
        sock.sendall(data)


def _recv_line(sock: socket.socket) -> dict | None:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = sock.recv(65536)
        if not chunk:
            return None
        buf += chunk
    return json.loads(buf)


def _connect(path: Path) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(str(path))
    except (FileNotFoundError, ConnectionRefusedError):
        s.close()
        return None
    return s


def _start_server(path: Path, idle_timeout: float) -> subprocess.Popen:
    log = path.with_suffix(".log")
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "dma_opt", "serve", "--socket", str(path),
             "--idle-timeout", repr(idle_timeout)],
            stdin=subprocess.DEVNULL, stdout=fd, stderr=fd, start_new_session=True,
            cwd="/", close_fds=True)
    finally:
        os.close(fd)


def _connect_or_start(path: Path, start: bool) -> socket.socket | None:
    s = _connect(path)
    if s is not None or not start:
        return s
    proc = _start_server(path, DEFAULT_IDLE_TIMEOUT_S)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        s = _connect(path)
        if s is not None:
            return s
        if proc.poll() is not None:  # it ended: another server won the race, or it failed
            s = _connect(path)
            if s is None:
                sys.stderr.write(f"dma-opt: warning: the resident server did not start (see "
                                 f"{path.with_suffix('.log')}); running in this process\n")
            return s
        time.sleep(0.02)
    sys.stderr.write(f"dma-opt: warning: the resident server did not answer within "
                     f"{START_TIMEOUT_S:g} s (see {path.with_suffix('.log')}); running in this "
                     "process\n")
    return None


def run_via_server(argv: Sequence[str], start: bool = True) -> int | None:
    """Run the command ``argv`` in the resident server and return its exit code.

    Parameters
    ----------
    argv : sequence of str
        The command's arguments, e.g. ``["mpc", "step", "--x0", "0.095"]`` (one of
        :data:`SERVED_COMMANDS`; ``--server`` already removed).
    start : bool
        Start a server when none is running (it stays for
        :data:`DEFAULT_IDLE_TIMEOUT_S` after its last request).

    Returns
    -------
    int or None
        The command's exit code, or None when no server could be reached (the caller then
        runs the command itself).  A Ctrl-C (SIGINT) or SIGTERM while the server works is passed
        on to it, and the command ends as it would in this process (exit 130 or 143).
    """
    try:
        path = socket_path()
    except OSError as exc:
        sys.stderr.write(f"dma-opt: warning: no resident server ({exc}); running in this "
                         "process\n")
        return None
    sock = _connect_or_start(path, start)
    if sock is None:
        return None
    sys.stdout.flush()
    sys.stderr.flush()
    passed: list[int] = []

    def forward(signum: int, frame: object) -> None:
        if signum in passed:  # a second one: stop waiting
            os._exit(128 + signum)
        passed.append(signum)
        try:
            _send(sock, {"signal": int(signum)})
        except OSError:
            os._exit(128 + signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _send(sock, {"argv": list(argv), "cwd": os.getcwd(), "umask": _umask()}, fds=(1, 2))
        reply = _recv_line(sock)
    except OSError as exc:
        reply = None
        sys.stderr.write(f"dma-opt: error: lost the resident server at {path} ({exc})\n")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sock.close()
    if reply is None:
        sys.stderr.write(f"dma-opt: internal error: the resident server at {path} ended without "
                         f"an answer (see {path.with_suffix('.log')}; please report)\n")
        return 70
    return int(reply["rc"])


def stop_server(path: Path | None = None) -> bool:
    """Ask the server at ``path`` (default: this installation's) to exit.

    Parameters
    ----------
    path : pathlib.Path, optional
        Its socket.

    Returns
    -------
    bool
        True if a server answered and is exiting, False if none was running.
    """
    sock = _connect(path or socket_path())
    if sock is None:
        return False
    try:
        _send(sock, {"stop": True})
        return _recv_line(sock) is not None
    finally:
        sock.close()


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m
