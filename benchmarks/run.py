"""The benchmark runner: build a map of each scene, evaluate it, record the figures as JSON.

    .venv/bin/python benchmarks/run.py SCENE [SCENE ...] [--room] --out benchmarks/results/DIR
                     [--work DIR] [--map MAP ...] [--iterations N] [--seed N]
                     [--device auto|cpu|cuda] [--build-arg=--flag ...]

For each scene (a folder in any supported layout; ``--room`` adds the generated room) it
runs the command line as a user would: ``gsplatloc build-map SCENE --out WORK/NAME/map``
with the CLI defaults (or takes an existing map: ``--map``, one per scene, in order), then
``gsplatloc evaluate MAP SCENE --variant all --out WORK/NAME/REPORT.json``, and writes
``DIR/NAME.json``: per variant the median errors, recalls and median seconds per stage,
the build time and the map's own figures (Gaussians, query-view PSNR), the commands run,
and the machine (CPU model, cores, torch threads and version, git commit). WORK (default
DIR/work, ignored by git) keeps the maps, reports and logs, so that a later run can take
them with ``--map``.
``benchmarks/summarize.py DIR/*.json --out docs/benchmarks.md`` renders the tables.

The generated room is built with the settings ``gsplatloc demo`` uses (on a CPU:
``ROOM_BUILD_ARGS``), so that its row is the demo's figure.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parent.parent
#: JSON layout version of the files this runner writes (benchmarks/summarize.py reads it)
SCHEMA = 1
#: ``gsplatloc demo``'s CPU settings as build-map flags: one fixed exposure, 320 px renders, 60k Gaussians
ROOM_BUILD_ARGS = ("--render-side", "320", "--max-gaussians", "60000", "--no-exposure")
#: the name the generated room's results are filed under
ROOM = "generated_room"


def gsplatloc_command() -> list[str]:
    """The ``gsplatloc`` entry point of this interpreter's environment (else the one on PATH)."""
    beside = Path(sys.executable).parent / "gsplatloc"
    if beside.exists():
        return [str(beside)]
    found = shutil.which("gsplatloc")
    if found is None:
        raise SystemExit("error: the gsplatloc command is not installed (pip install -e .)")
    return [found]


def _cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else platform.processor()."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cpu_flags() -> list[str]:
    """The vector extensions the compiled kernels use (avx2, avx512f) that this CPU has."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return [f for f in ("avx2", "fma", "avx512f") if f in flags]


def _git(*args: str) -> Optional[str]:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def machine_info(device: str) -> dict:
    """What the figures were measured on: CPU, cores, torch threads and version, commit."""
    import torch

    import gsplatloc

    info = {
        "cpu": _cpu_model(), "cpu_flags": _cpu_flags(), "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
        "python": platform.python_version(), "platform": platform.platform(),
        "gsplatloc": gsplatloc.__version__, "device": device,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
    }
    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        info["gpu"] = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    return info


def _run(cmd: list[str], log: Path) -> float:
    """Run ``cmd`` with its output appended to ``log`` (and echoed); seconds it took."""
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"error: exit status {proc.returncode} from {' '.join(cmd)} (log: {log})")
    return seconds


def _shown(cmd: list[str]) -> str:
    """The command as a user types it: ``gsplatloc ...`` rather than the venv's full path."""
    return " ".join(["gsplatloc", *cmd[1:]])


def variant_figures(report: dict) -> dict:
    """Per variant of a REPORT.json: medians, localized count, recalls, stage seconds."""
    out = {}
    for name, b in report["variants"].items():
        out[name] = {
            "median_cm": b["median_translation_cm"], "median_deg": b["median_rotation_deg"],
            "localized": b["num_localized"], "queries": b["num_queries"],
            "recall": b["recall"], "time_s": b["timing_s"],
        }
    return out


def map_figures(map_dir: Path) -> dict:
    """The map's own figures from its map.json: size, training settings and time, PSNR."""
    meta = json.loads((map_dir / "map.json").read_text())
    tr = meta.get("training", {})
    keep = ("iterations", "max_side", "render_side", "feature_max_side", "feature_side", "max_gaussians",
            "exposure", "seed", "device", "time_s")
    out = {"num_gaussians": meta.get("num_gaussians"), "training": {k: tr[k] for k in keep if k in tr}}
    landmarks = meta.get("landmarks")
    if isinstance(landmarks, dict):
        out["num_landmarks"] = landmarks.get("count")
    for split in ("query", "train"):
        if isinstance(tr.get(split), dict):
            out[split] = {k: v for k, v in tr[split].items() if isinstance(v, (int, float))}
    ply = map_dir / "map.ply"
    if ply.exists():
        out["map_mb"] = round(ply.stat().st_size / 2 ** 20, 1)
    return out


def bench_scene(name: str, scene: Path, map_dir: Optional[Path], args, build_extra: list[str]) -> dict:
    """Build (unless ``map_dir``) and evaluate one scene; its result record."""
    gl = gsplatloc_command()
    work = args.work / name
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    record: dict = {"schema": SCHEMA, "scene": name, "scene_path": str(scene), "commands": {}}
    if map_dir is None:
        map_dir = work / "map"
        cmd = [*gl, "build-map", str(scene), "--out", str(map_dir), "--seed", str(args.seed), "--device", args.device,
               "--no-resume"]
        if args.iterations:
            cmd += ["--iterations", str(args.iterations)]
        cmd += build_extra
        record["build_s"] = round(_run(cmd, log), 1)
        record["commands"]["build"] = _shown(cmd)
    else:
        record["build_s"] = None
        record["commands"]["build"] = f"(existing map {map_dir})"
    report_path = work / "REPORT.json"
    cmd = [*gl, "evaluate", str(map_dir), str(scene), "--variant", "all", "--device", args.device,
           "--out", str(report_path)]
    record["evaluate_s"] = round(_run(cmd, log), 1)
    record["commands"]["evaluate"] = _shown(cmd)
    report = json.loads(report_path.read_text())
    record["map"] = str(map_dir)
    record["map_figures"] = map_figures(map_dir)
    record["variants"] = variant_figures(report)
    return record


def _on_cpu(device: str) -> bool:
    """Whether build-map runs on the CPU with this --device (auto: no CUDA device seen)."""
    if device != "auto":
        return device == "cpu"
    import torch

    return not torch.cuda.is_available()


def _scenes(args) -> list[tuple[str, Path, list[str]]]:
    """(name, scene folder, extra build-map flags) per scene, the generated room last."""
    scenes = []
    for s in args.scenes:
        path = Path(s)
        if not path.is_dir():
            raise SystemExit(f"error: {path}: not a scene folder")
        scenes.append((path.resolve().name, path, list(args.build_arg)))
    if args.room:
        room = args.work / ROOM / "scene"
        if not (room / "sparse").exists():
            (args.work / ROOM).mkdir(parents=True, exist_ok=True)
            _run([*gsplatloc_command(), "make-scene", str(room), "--seed", str(args.seed), "--overwrite"],
                 args.work / ROOM / "log.txt")
        demo_cpu = list(ROOM_BUILD_ARGS) if _on_cpu(args.device) else ["--no-exposure"]
        scenes.append((ROOM, room, [*demo_cpu, *args.build_arg]))
    names = [n for n, _, _ in scenes]
    if len(set(names)) != len(names):
        raise SystemExit(f"error: two scenes share a folder name: {names}")
    return scenes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="*", help="scene folders (any supported layout)")
    ap.add_argument("--room", action="store_true", help="also the generated room (gsplatloc make-scene)")
    ap.add_argument("--out", type=Path, required=True, help="results folder: one NAME.json per scene")
    ap.add_argument("--work", type=Path, default=None, help="maps, reports and logs (default: OUT/work)")
    ap.add_argument("--map", type=Path, action="append", default=[],
                    help="an existing map to evaluate instead of building one; one per scene, in order")
    ap.add_argument("--iterations", type=int, default=None, help="training steps (default: build-map's)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (and the generated room's)")
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--build-arg", action="append", default=[], metavar="FLAG",
                    help="an extra build-map argument, e.g. --build-arg=--max-gaussians --build-arg=40000")
    args = ap.parse_args(argv)
    if not args.scenes and not args.room:
        ap.error("give at least one SCENE or --room")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    args.work = args.work or out / "work"
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / ".gitignore").write_text("*\n")  # maps are large: results only in git
    scenes = _scenes(args)
    if args.map and len(args.map) != len(scenes):
        ap.error(f"--map given {len(args.map)} times for {len(scenes)} scenes: give one per scene, in order")
    machine = machine_info(args.device)
    runner = " ".join(["benchmarks/run.py", *(sys.argv[1:] if argv is None else argv)])
    for i, (name, scene, extra) in enumerate(scenes):
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        record = bench_scene(name, scene, args.map[i] if args.map else None, args, extra)
        record.update(date=started, machine=machine, runner=runner)
        path = out / f"{name}.json"
        path.write_text(json.dumps(record, indent=1) + "\n")
        v = record["variants"]
        print(f"{name}: " + "; ".join(f"{k} {b['median_cm']:.2f} cm / {b['median_deg']:.3f} deg" for k, b in v.items())
              + (f"; build {record['build_s']:.0f} s" if record["build_s"] else "") + f" -> {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
