"""The resident command server (``dma-opt serve``, ``mpc step --server``): the same output and
exit code as a fresh process, reuse across calls, the client's folder, stop, stale sockets, idle
exit and the private socket folder.  Every server runs in its own short-lived folder."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from dma_opt import _client

pytestmark = pytest.mark.skipif(not hasattr(socket, "AF_UNIX") or sys.platform == "win32",
                                reason="the resident server needs Unix sockets (Linux, macOS)")

STEP = ["mpc", "step", "--x0", "0.095", "--horizon", "4", "--min-dwell", "1", "--json", "-q"]


@pytest.fixture
def srv_env():
    """An environment whose servers live in a fresh private folder; stopped afterwards."""
    d = tempfile.mkdtemp(prefix="dsrv", dir="/tmp")  # short: a socket path has <= 107 bytes
    os.chmod(d, 0o700)
    env = dict(os.environ, DMA_OPT_SERVER_DIR=d)
    env.pop("DMA_OPT_SERVER", None)
    yield env
    subprocess.run([sys.executable, "-m", "dma_opt", "serve", "--stop"], env=env,
                   capture_output=True, timeout=60, check=False)
    shutil.rmtree(d, ignore_errors=True)


def _run(args, env, cwd=None):
    return subprocess.run([sys.executable, "-m", "dma_opt", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=300, check=False)


def _strip_times(obj: dict) -> dict:
    return {k: v for k, v in obj.items() if not k.endswith("time_s")}


def _logs(env) -> str:
    return "".join(p.read_text() for p in Path(env["DMA_OPT_SERVER_DIR"]).glob("*.log"))


def test_server_gives_the_fresh_process_answer_and_is_reused(srv_env) -> None:
    direct = _run(STEP, srv_env)
    first = _run([*STEP, "--server"], srv_env)
    second = _run([*STEP, "--server"], srv_env)
    assert direct.returncode == first.returncode == second.returncode == 0, first.stderr
    ref = _strip_times(json.loads(direct.stdout))
    assert ref["status"] == "optimal"
    assert _strip_times(json.loads(first.stdout)) == ref
    assert _strip_times(json.loads(second.stdout)) == ref
    # one server started, both calls served by it; the environment variable does the same
    assert _logs(srv_env).count("listening on") == 1
    via_env = _run(STEP, dict(srv_env, DMA_OPT_SERVER="1"))
    assert _strip_times(json.loads(via_env.stdout)) == ref
    assert _logs(srv_env).count("listening on") == 1
    status = json.loads(_run(["serve", "--status", "--json"], srv_env).stdout)
    assert status["running"] is True
    assert Path(status["socket"]).parent == Path(srv_env["DMA_OPT_SERVER_DIR"])


def test_server_keeps_errors_exit_codes_and_the_clients_folder(srv_env, tmp_path) -> None:
    bad = ["mpc", "step", "--x0", "95", "-q"]
    direct, served = _run(bad, srv_env), _run([*bad, "--server"], srv_env)
    assert direct.returncode == served.returncode == 2
    assert served.stderr == direct.stderr and "did you give millimetres? 95 mm = 0.095 m" in served.stderr
    assert served.stdout == ""
    # a relative --config is the client's file, read again on every call
    cfg = tmp_path / "c.toml"
    out = []
    for ref in (0.090, 0.092):
        cfg.write_text(f"[mpc]\nreference = {ref}\nhorizon = 4\nmin_dwell = 1\n")
        p = _run(["mpc", "step", "--config", "c.toml", "--x0", "0.093", "--json", "-q",
                  "--server"], srv_env, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        out.append(json.loads(p.stdout))
        d = _run(["mpc", "step", "--config", "c.toml", "--x0", "0.093", "--json", "-q"],
                 srv_env, cwd=tmp_path)
        assert _strip_times(out[-1]) == _strip_times(json.loads(d.stdout))
    assert out[0]["objective"] != out[1]["objective"]
    assert _logs(srv_env).count("listening on") == 1


def test_stop_and_a_stale_socket(srv_env) -> None:
    assert _run([*STEP, "--server"], srv_env).returncode == 0
    stop = json.loads(_run(["serve", "--stop", "--json"], srv_env).stdout)
    assert stop["was_running"] is True
    path = Path(stop["socket"])
    for _ in range(100):
        if not path.exists():
            break
        time.sleep(0.05)
    assert not path.exists()  # the server removed its socket on the way out
    # a socket file left behind by a server that died: the next call starts a new one
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.close()
    again = _run([*STEP, "--server"], srv_env)
    assert again.returncode == 0 and json.loads(again.stdout)["status"] == "optimal"
    assert _logs(srv_env).count("listening on") == 2
    assert json.loads(_run(["serve", "--stop", "--json"], srv_env).stdout)["was_running"]
    assert not json.loads(_run(["serve", "--stop", "--json"], srv_env).stdout)["was_running"]


def test_idle_server_exits_and_removes_its_socket(srv_env) -> None:
    path = Path(srv_env["DMA_OPT_SERVER_DIR"]) / "idle.sock"
    t0 = time.monotonic()
    p = _run(["serve", "--socket", str(path), "--idle-timeout", "1"], srv_env)
    assert p.returncode == 0 and "idle for 1 s after 0 requests" in p.stderr
    assert time.monotonic() - t0 < 60 and not path.exists()
    bad = _run(["serve", "--idle-timeout", "-3"], srv_env)
    assert bad.returncode == 2 and "--idle-timeout must be > 0" in bad.stderr


def test_server_runs_only_its_commands(srv_env, monkeypatch, capfd) -> None:
    assert _run([*STEP, "--server"], srv_env).returncode == 0  # a server is up
    monkeypatch.setenv("DMA_OPT_SERVER_DIR", srv_env["DMA_OPT_SERVER_DIR"])
    rc = _client.run_via_server(["simulate", "--pattern", "1,1,1,1"], start=False)
    assert rc == 2
    assert "the server runs only mpc step, not 'simulate --pattern'" in capfd.readouterr().err


def test_socket_folder_must_be_private(tmp_path, monkeypatch) -> None:
    d = tmp_path / "open"
    d.mkdir(mode=0o755)
    os.chmod(d, 0o755)
    monkeypatch.setenv("DMA_OPT_SERVER_DIR", str(d))
    with pytest.raises(PermissionError, match="mode 0700 but has owner uid .* and mode 755"):
        _client.server_dir()
    monkeypatch.setenv("DMA_OPT_SERVER_DIR", str(tmp_path / ("x" * 120)))
    with pytest.raises(OSError, match="longer than the 107 bytes"):
        _client.socket_path("0" * 16)


def test_code_stamp_follows_the_environment(monkeypatch) -> None:
    monkeypatch.delenv("DMA_OPT_CACHE", raising=False)
    a = _client.code_stamp()
    monkeypatch.setenv("DMA_OPT_CACHE", "off")  # a server with another cache is another server
    b = _client.code_stamp()
    monkeypatch.setenv("DMA_OPT_SERVER", "1")  # whether to use a server is not part of it
    assert a != b == _client.code_stamp() and len(a) == 16
