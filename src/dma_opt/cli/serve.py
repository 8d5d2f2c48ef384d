"""CLI ``serve``: the resident command server behind ``dma-opt mpc step --server``.

A server is one process that has imported everything and keeps the MPC's solver tables and
compiled kernels in memory, so a command it runs skips the 1.5 s start-up of a fresh process.
It serves one request at a time on a Unix socket (see :mod:`dma_opt._client` for where the
socket lives and who may connect).  A request carries the command's arguments, the client's
working directory and umask, and the client's standard output and error as file descriptors;
the server points its own descriptors 1 and 2 at them, runs :func:`dma_opt.cli.main` in the
client's folder, restores everything and answers with the exit code.  A signal the client
receives meanwhile is raised in the server, where the command handles it as it would in its own
process.  Only :data:`dma_opt._client.SERVED_COMMANDS` are run: commands that print a result and
write no file.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
import warnings
from pathlib import Path

from dma_opt import _client
from dma_opt.cli import CliError, _float_arg, _json_arg, emit, subcommand


class _Stop(Exception):
    """SIGINT/SIGTERM reached the server between requests: it ends."""


def _raise_stop(signum: int, frame: object) -> None:
    raise _Stop(signum)


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


def _read_request(conn: socket.socket) -> tuple[dict | None, list[int]]:
    buf, fds = b"", []
    while not buf.endswith(b"\n"):
        msg, new_fds, _, _ = socket.recv_fds(conn, 65536, 4)
        fds += new_fds
        if not msg:
            break
        buf += msg
    try:
        return (json.loads(buf) if buf.endswith(b"\n") else None), fds
    except ValueError:
        return None, fds


def _watch_signals(conn: socket.socket, done: threading.Event) -> None:
    """Raise in this process each signal the client forwards, until ``done`` is set."""
    buf = b""
    while not done.is_set():
        r, _, _ = select.select([conn], [], [], 0.05)
        if not r:
            continue
        try:
            chunk = conn.recv(4096)
        except OSError:
            return
        if not chunk:  # the client went away: the command is interrupted as by SIGTERM
            if not done.is_set():
                os.kill(os.getpid(), signal.SIGTERM)
            return
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            try:
                signum = int(json.loads(line)["signal"])
            except (ValueError, KeyError, TypeError):
                continue
            if signum in (signal.SIGINT, signal.SIGTERM) and not done.is_set():
                os.kill(os.getpid(), signum)


def _run_command(req: dict, fds: list[int], conn: socket.socket) -> int:
    """Run one request's command with the client's stdout/stderr, folder and umask."""
    from dma_opt.cli import main as cli_main

    argv = [str(a) for a in req.get("argv", [])]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    old_cwd = os.getcwd()
    old_umask = os.umask(int(req.get("umask", 0o022)) & 0o777)
    done = threading.Event()
    watcher = threading.Thread(target=_watch_signals, args=(conn, done), daemon=True,
                               name="dma-opt-serve-signals")
    streams = (sys.stdout, sys.stderr)
    try:
        os.dup2(fds[0], 1)
        os.dup2(fds[1], 2)
        # fresh text streams on the client's descriptors: nothing a command leaves in them
        # (unflushed text after a closed pipe, a stream it replaced) outlives the request
        enc = getattr(streams[0], "encoding", None) or "utf-8"
        sys.stdout = open(1, "w", encoding=enc, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, encoding=enc,  # noqa: SIM115
                          errors="backslashreplace", closefd=False)
        if tuple(argv[:2]) not in _client.SERVED_COMMANDS:
            served = ", ".join(" ".join(c) for c in _client.SERVED_COMMANDS)
            print(f"dma-opt serve: error: the server runs only {served}, not "
                  f"{' '.join(argv[:2]) or 'nothing'!r}", file=sys.stderr)
            return 2
        try:
            os.chdir(str(req.get("cwd", old_cwd)))
        except OSError as exc:
            print(f"dma-opt serve: error: cannot enter the client's folder ({exc})",
                  file=sys.stderr)
            return 2
        watcher.start()
        with warnings.catch_warnings():
            # as in a fresh process: a warning an earlier request showed is shown again (the
            # reset voids every module's "already shown" registry; the filters stay the same)
            filters = list(warnings.filters)
            warnings.resetwarnings()
            warnings.filters[:] = filters
            warnings.onceregistry.clear()
            try:
                return int(cli_main(argv))
            except SystemExit as exc:  # --help / --version
                return exc.code if isinstance(exc.code, int) else 0
    finally:
        done.set()
        for stream in (sys.stdout, sys.stderr):
            if stream not in streams:
                with contextlib.suppress(Exception):
                    stream.flush()
                with contextlib.suppress(Exception):
                    stream.close()
        sys.stdout, sys.stderr = streams
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, *fds):
            os.close(fd)
        os.chdir(old_cwd)
        os.umask(old_umask)
        if watcher.is_alive():
            watcher.join(timeout=1.0)


def serve(path: Path, idle_timeout: float) -> int:
    """Serve requests on the Unix socket ``path`` until idle for ``idle_timeout`` seconds.

    Parameters
    ----------
    path : pathlib.Path
        The socket (its folder must be private to this user, see
        :func:`dma_opt._client.server_dir`).
    idle_timeout : float
        Seconds without a request after which the server exits (``inf``: never).

    Returns
    -------
    int
        0 (also when another server already serves ``path``: this one is not needed).

    Notes
    -----
    One server per socket: it holds an exclusive lock on ``<socket>.lock`` for its lifetime.
    On exit (idle, ``dma-opt serve --stop``, SIGINT/SIGTERM) it removes its socket.
    """
    lock = open(path.with_suffix(".lock"), "a")  # noqa: SIM115 - held for the lifetime
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"dma-opt serve: a server already serves {path}", file=sys.stderr, flush=True)
        lock.close()
        return 0
    old_handlers = {s: signal.signal(s, _raise_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    bound = False
    try:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # a socket left by a server that died: we hold the lock
        old = os.umask(0o177)
        try:
            srv.bind(str(path))  # mode 0600
        finally:
            os.umask(old)
        bound = True
        srv.listen(16)
        print(f"dma-opt serve: listening on {path} (pid {os.getpid()}; exits after "
              f"{idle_timeout:g} s idle)", file=sys.stderr, flush=True)
        last = time.monotonic()
        n = 0
        while True:
            wait = idle_timeout - (time.monotonic() - last)
            if wait <= 0:
                print(f"dma-opt serve: idle for {idle_timeout:g} s after {n} requests; "
                      "exiting", file=sys.stderr, flush=True)
                return 0
            r, _, _ = select.select([srv], [], [], min(wait, 3600.0))
            if not r:
                continue
            conn, _ = srv.accept()
            with conn:
                if _peer_uid(conn) != os.getuid():
                    continue
                req, fds = _read_request(conn)
                if req is None:
                    for fd in fds:
                        os.close(fd)
                    continue
                if req.get("stop"):
                    for fd in fds:
                        os.close(fd)
                    _client._send(conn, {"rc": 0})
                    print(f"dma-opt serve: stopped on request after {n} requests",
                          file=sys.stderr, flush=True)
                    return 0
                if len(fds) != 2:
                    for fd in fds:
                        os.close(fd)
                    _client._send(conn, {"rc": 2})
                    continue
                rc = _run_command(req, fds, conn)
                n += 1
                with contextlib.suppress(OSError):
                    _client._send(conn, {"rc": rc})
            last = time.monotonic()
    except _Stop:
        print("dma-opt serve: stopped by a signal", file=sys.stderr, flush=True)
        return 0
    finally:
        srv.close()
        if bound:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        for s, h in old_handlers.items():
            signal.signal(s, h)
        lock.close()


@subcommand
def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="resident server: later `mpc step --server` calls skip the start-up",
        description="Run the resident command server in the foreground.  `dma-opt mpc step "
        "--server` (or any `mpc step` with DMA_OPT_SERVER=1) runs in it instead of in a fresh "
        "process, with the same output and exit code, and starts one in the background when "
        "none is running (it exits after 15 min idle).  A fresh process spends about 1.5 s "
        "loading NumPy, SciPy and numba's compiled kernels; a call through the server costs "
        "the interpreter's start-up and the solve.")
    p.add_argument("--socket", default=None, metavar="PATH",
                   help="socket path (default: this installation's, in a folder private to "
                   "this user)")
    p.add_argument("--idle-timeout", default="inf", metavar="S",
                   help="exit after this many seconds without a request (default: inf, never)")
    act = p.add_mutually_exclusive_group()
    act.add_argument("--stop", action="store_true", help="stop the running server and exit")
    act.add_argument("--status", action="store_true",
                     help="say whether a server is running, and where")
    _json_arg(p)
    p.set_defaults(func=_cmd_serve)


def _cmd_serve(args: argparse.Namespace) -> int:
    path = Path(args.socket).expanduser() if args.socket else _client.socket_path()
    if args.stop:
        stopped = _client.stop_server(path)
        emit(args, {"socket": str(path), "was_running": stopped},
             title=f"dma-opt serve: {'stopped the server at' if stopped else 'no server at'} "
             f"{path}")
        return 0
    if args.status:
        sock = _client._connect(path)
        running = sock is not None
        if sock is not None:
            sock.close()
        emit(args, {"socket": str(path), "running": running},
             title=f"dma-opt serve: {'a server is running at' if running else 'no server at'} "
             f"{path}")
        return 0
    idle = _float_arg(args.idle_timeout, "--idle-timeout", finite=False)
    if not idle > 0:  # also refuses nan
        raise CliError(f"--idle-timeout must be > 0 seconds (or inf) but is {args.idle_timeout}")
    return serve(path, idle)
