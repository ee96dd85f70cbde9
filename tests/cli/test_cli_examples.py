"""Every example command line of docs/cli.md (and of the README) runs, as a real
``gsplatloc`` subprocess, on the generated room; and the README's Python example runs as
written.

The examples' placeholders (SCENE, MAP, POSES.txt, ...; docs/cli.md lists them) become
the session fixture's paths, every ``--out`` a fresh path, and the settings small: 30
training iterations, the CPU. ``serve`` and ``view`` run in the background until their
health check answers, then stop. The longer examples carry the ``slow`` marker.
"""
from __future__ import annotations

import json
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest

from helpers import MADE_SCENE_ARGS

ROOT = Path(__file__).resolve().parents[2]
GSPLATLOC = str(Path(sys.executable).parent / "gsplatloc")
#: the fixture room: small, so that each example takes seconds
ROOM = dict(width=256, height=192, num_mapping=16, num_query=4)
#: images of the photo folder and frames of the video that structure from motion gets
SFM_IMAGES = 10
ITERATIONS = "30"
#: training steps of the fixture's own map, which the localize examples must localize against
MAP_ITERATIONS = "150"
#: examples that take longer (structure from motion, the full-size room)
SLOW = ("gsplatloc sfm ", "gsplatloc make-scene ", "gsplatloc build-map PHOTOS")
#: background commands and the HTTP path that answers once they are up
SERVERS = {"serve": "/v1/health", "view": "/"}


def doc_examples(path: Path = ROOT / "docs" / "cli.md") -> list[str]:
    """The ``gsplatloc ...`` lines of the fenced bash / sh blocks, comments removed."""
    lines, fenced = [], False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = line.strip() in ("```bash", "```sh")
            continue
        if fenced and line.startswith("gsplatloc "):
            lines.append(shlex.split(line, comments=True))
    return [" ".join(shlex.quote(a) for a in args) for args in lines]


def python_examples(path: Path = ROOT / "README.md") -> list[str]:
    """The README's fenced python blocks."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


#: docs/cli.md's examples, then the README's that are not among them
EXAMPLES = list(dict.fromkeys(doc_examples() + doc_examples(ROOT / "README.md")))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    proc = subprocess.run([GSPLATLOC, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"gsplatloc {' '.join(args)}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc


def _write_inputs(root: Path, scene_dir: Path, poses: Path) -> dict:
    """The files the examples read besides the scene: a query the map localizes (as PNG,
    and as a JPEG with an EXIF focal length), a point cloud, a folder of photos, a video."""
    import cv2
    from PIL import Image

    from gsplatloc.data import load_scene
    from gsplatloc.data.pointcloud import write_ply_points

    scene = load_scene(scene_dir)
    localized = {line.split()[0] for line in poses.read_text().splitlines() if line.strip()}
    query = next(f for f in scene.queries if f.name in localized)
    K, (w, h) = query.camera.K, (query.camera.width, query.camera.height)
    jpg = root / "query.jpg"
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = int(round(K[0, 0] / max(w, h) * 36.0))  # FocalLengthIn35mmFilm
    Image.open(query.image_path).convert("RGB").save(jpg, quality=95, exif=exif.tobytes())
    photos = root / "photos"
    photos.mkdir()
    for f in scene.mapping[:SFM_IMAGES]:
        shutil.copy(f.image_path, photos / f.image_path.name)
    video = root / "walk.mp4"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 3.0, (w, h))
    for f in scene.mapping[:SFM_IMAGES]:
        vw.write(cv2.imread(str(f.image_path)))
    vw.release()
    cloud = write_ply_points(root / "cloud.ply", scene.points, scene.colors)
    return {"QUERY.png": query.image_path, "QUERY.jpg": jpg, "CLOUD.ply": cloud, "PHOTOS": photos,
            "VIDEO.mp4": video, "cameras.txt": scene_dir / "sparse" / "0" / "cameras.txt",
            "intrinsics": ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))}


def _poses_and_report(map_dir: Path, scene_dir: Path, root: Path) -> tuple[Path, Path]:
    """POSES.txt and REPORT.json of Coarse on the fixture's map (in this process: faster)."""
    from gsplatloc.data import load_scene
    from gsplatloc.evaluation.evaluate import evaluate, write_json
    from gsplatloc.localize import Localizer

    scene, loc = load_scene(scene_dir), Localizer(map_dir, device="cpu")
    report, results = evaluate(loc, scene, ("coarse",), map_path=str(map_dir), progress=False,
                               return_results=True)
    poses, report_path = root / "poses.txt", root / "report.json"
    poses.write_text("".join(r.pose_line() + "\n" for r in results["coarse"] if r.localized))
    write_json(report, report_path)
    return poses, report_path


@pytest.fixture(scope="module")
def fixture_paths(tmp_path_factory) -> dict:
    """The room, its map (built by the CLI's main in this process: the examples run it as a
    subprocess), poses and a report of it, and the other inputs."""
    from gsplatloc.cli import main
    from gsplatloc.synthetic import make_scene

    root = tmp_path_factory.mktemp("cli_examples")
    scene = make_scene(root / "scene", seed=0, **ROOM)  # seed 0: the demo's room, see test_cli_example_runs
    map_dir = root / "map"
    assert main(["build-map", str(scene), "--out", str(map_dir), "--iterations", MAP_ITERATIONS, "--device", "cpu",
                 "--no-exposure"]) == 0
    poses, report = _poses_and_report(map_dir, scene, root)
    return {"root": root, "SCENE": scene, "MAP": map_dir, "POSES.txt": poses, "REPORT.json": report,
            **_write_inputs(root, scene, poses)}


def concrete(example: str, paths: dict, work: Path) -> list[str]:
    """The example's arguments with the fixture's paths and small settings."""
    args = shlex.split(example)[1:]
    command, out = args[0], []
    for i, a in enumerate(args):
        if i > 0 and args[i - 1] == "--out" or (command == "make-scene" and i == 1):
            a = str(work / Path(a).name.lower())  # outputs: fresh paths
        elif i > 0 and args[i - 1] == "--intrinsics":
            a = paths["intrinsics"]
        elif i > 0 and args[i - 1] == "--iterations":
            a = ITERATIONS
        else:
            key, sep, value = a.rpartition("=")
            a = key + sep + str(paths.get(value, value))  # base=POSES.txt and plain names alike
        out.append(a)
    if command in ("build-map", "demo") and "--iterations" not in out:
        out += ["--iterations", ITERATIONS]
    if command != "make-scene" and command != "sfm":
        out += ["--device", "cpu"]
    return out


def _until_answers(proc: subprocess.Popen, url: str, timeout: float = 120) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, f"exited with {proc.returncode}: {proc.communicate()[0]}"
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {timeout} s")


def _serve_in_background(args: list[str], path: str, cwd: Path) -> str:
    """Start a server command, wait for ``path`` to answer, stop it; the body it sent."""
    port = str(_free_port())
    if "--port" in args:
        args[args.index("--port") + 1] = port
    else:
        args += ["--port", port]
    proc = subprocess.Popen([GSPLATLOC, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _until_answers(proc, f"http://127.0.0.1:{port}{path}")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
            return r.read().decode(errors="replace")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _params() -> list:
    return [pytest.param(ex, marks=[pytest.mark.slow] if ex.startswith(SLOW) else [],
                         id=ex[len("gsplatloc "):][:60]) for ex in EXAMPLES]


def test_docs_have_examples_of_every_command():
    commands = {shlex.split(ex)[1] for ex in EXAMPLES}
    assert commands == {"build-map", "localize", "evaluate", "demo", "make-scene", "sfm", "view", "serve"}


@pytest.mark.parametrize("example", _params())
def test_cli_example_runs(example, fixture_paths, tmp_path, request):
    """One example of docs/cli.md, as a subprocess: exit 0 and its outputs written."""
    args = concrete(example, fixture_paths, tmp_path)
    command, ran = args[0], False
    if command == "make-scene" and args[2:] == MADE_SCENE_ARGS:
        # the same command as the session's make-scene run (tests/conftest.py made_scene):
        # its full-size room is written once per session
        done, out = request.getfixturevalue("made_scene")
        assert done.returncode == 0, f"{example}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
        args[1], ran = str(out), True
    if command in SERVERS:
        pytest.importorskip("viser" if command == "view" else "fastapi")
        body = _serve_in_background(args, SERVERS[command], tmp_path)
        if command == "serve":
            assert json.loads(body)["status"] == "ok"
        return
    if command == "demo" and "--scene" not in args:
        # the demo reuses DIR/scene when it holds the generated room of its seed: here the
        # fixture's small room (seed 0), so that the run takes seconds (make-scene's example
        # writes the full-size room)
        shutil.copytree(fixture_paths["SCENE"], tmp_path / "demo_out" / "scene")
    if not ran:
        _run(args, tmp_path)
    if "--out" in args:
        out = Path(args[args.index("--out") + 1])
        assert out.exists(), f"{example}: no {out}"
    if command == "make-scene":
        assert (Path(args[1]) / "sparse").is_dir() and (Path(args[1]) / "test.txt").is_file()
    if command == "demo" and "--out" not in args:
        assert (tmp_path / "demo_out" / "REPORT.json").is_file()


def test_readme_python_example_runs(fixture_paths, tmp_path, monkeypatch):
    """The README's Python block, with the fixture's scene, query and intrinsics in place of
    its paths, 30 training iterations, and no warning from the read-only image array."""
    from gsplatloc.data import load_scene

    blocks = python_examples()
    assert blocks, "README.md has no python example"
    query = load_scene(fixture_paths["SCENE"]).queries[0]
    K = query.camera.K
    code = "\n".join(blocks)
    code = code.replace("path/to/scene", str(fixture_paths["SCENE"])).replace("path/to/map", str(tmp_path / "map"))
    code = code.replace("query.jpg", str(query.image_path))
    code = re.sub(r"iterations=\d+", f"iterations={ITERATIONS}", code)
    code = re.sub(r"^K = .*$", f"K = np.array({np.asarray(K).tolist()!r})", code, flags=re.M)
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        namespace: dict = {"__name__": "readme_example"}
        exec(compile(code, "README.md", "exec"), namespace)
    assert "res" in namespace and hasattr(namespace["res"], "localized")
    bad = [w for w in caught if "not writable" in str(w.message) or "non-writable" in str(w.message)]
    assert not bad, bad[0].message
