"""``gsplatloc serve``: bad maps and busy ports are one ``error:`` line (exit 2); the real
command serves the map in a subprocess and stops on SIGINT."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import httpx


def test_bad_map_is_one_error_line(tmp_path, capsys):
    from gsplatloc.cli import main

    assert main(["serve", str(tmp_path / "no_such_map"), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "map" in err[0], err


def test_port_in_use_is_one_error_line(room_map, capsys):
    from gsplatloc.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        assert main(["serve", str(room_map[1]), "--port", str(s.getsockname()[1])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot listen"), err


def test_serve_command_runs_a_real_server(room_map, good_queries):
    from serve_helpers import form, response_errors

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = "import sys; from gsplatloc.cli import main; sys.exit(main(sys.argv[1:]))"
    cmd = [sys.executable, "-c", code, "serve", str(room_map[1]), "--port", str(port), "--variant", "coarse",
           "--device", "cpu", "--max-queue", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        url = f"http://127.0.0.1:{port}"
        t_end = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.communicate()
            try:
                if httpx.get(url + "/v1/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < t_end, "server did not come up"
            time.sleep(0.2)
        f = good_queries[0]
        files, data = form(f)
        body = httpx.post(url + "/v1/localize", files=files, data=data, timeout=60).json()
        assert body["localized"] and body["variant"] == "coarse" and body["map"] == room_map[1].name
        dt, dr = response_errors(body, f.R, f.t)
        assert dt < 0.2 and dr < 4.0, (dt, dr)  # rotation: 0.6 deg per 3 cm, as Base in test_serve_api.py
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "serving" in out and "Gaussians" in out
    assert '"event":"localize"' in err and '"outcome":"localized"' in err  # one JSON line per request
