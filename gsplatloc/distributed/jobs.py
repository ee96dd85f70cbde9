"""The ``--ray`` jobs of ``gsplatloc localize`` and ``gsplatloc evaluate`` (docs/cli.md).

Both return what the single-process commands write (their writers write it): the pose
lines and the unlocalized (name, reason) pairs in input order, or the report dict. A
localize re-run skips the names already in ``POSES.txt``; while it runs, ``POSES.txt``
is rewritten every :data:`CHECKPOINT_S` seconds with what is done, so an interrupted
overnight batch resumes where it stopped.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path
from typing import Callable, Sequence

from ..localize.batch import read_pose_lines, split_results, write_confidences
from ..util import atomic_write_text
from . import require_ray
from .cluster import cluster_cpus, connect, shape_workers

CHECKPOINT_S = 30.0


def absolute_paths(args: argparse.Namespace) -> argparse.Namespace:
    """A copy of ``args`` whose input paths are absolute (the actors may run elsewhere)."""
    args = copy.copy(args)
    args.map = Path(args.map).resolve()
    if getattr(args, "inputs", None):
        args.inputs = [Path(p).resolve() for p in args.inputs]
    if getattr(args, "camera", None):
        args.camera = Path(args.camera).resolve()
    return args


class _Checkpoint:
    """Rewrites the poses file with the lines done so far (input order) every CHECKPOINT_S s."""

    def __init__(self, out: Path, names: Sequence[str], done: dict[str, str], todo_index: Sequence[int]):
        self.out, self.names, self.done, self.todo_index = Path(out), names, done, todo_index
        self.new: dict[int, str] = {}  # input index -> pose line
        self.last = time.monotonic()

    def add(self, i: int, result) -> None:
        if result.localized:
            self.new[self.todo_index[i]] = result.pose_line()
        if time.monotonic() - self.last > CHECKPOINT_S:
            self.last = time.monotonic()
            lines = [self.done[n] if n in self.done else self.new.get(j) for j, n in enumerate(self.names)]
            atomic_write_text(self.out, "".join(f"{ln}\n" for ln in lines if ln))


def _pool(args: argparse.Namespace):
    """The started LocalizerPool of ``args`` (--workers, --threads-per-worker, --device)."""
    from .batch import LocalizerPool

    shape = shape_workers(*cluster_cpus(), args.workers, getattr(args, "threads_per_worker", None))
    print(f"ray: {shape.workers} workers x {shape.threads} threads", flush=True)
    pool = LocalizerPool(args.map, shape, device=args.device, min_confidence=getattr(args, "min_confidence", None))
    pool.wait_ready()
    return pool


def _cpus_wanted(args: argparse.Namespace) -> int:
    t = getattr(args, "threads_per_worker", None)
    return (args.workers or 0) * (t or 1)


def localize_on_ray(args: argparse.Namespace, make_items: Callable
                    ) -> tuple[list[str], list[tuple[str, str]], int, list]:
    """(pose lines, unlocalized (name, reason), number of queries, this run's results) of
    ``gsplatloc localize --ray``; ``make_items(args)`` gives the (name, load, get_K) queries."""
    require_ray()
    args = absolute_paths(args)
    items = make_items(args)
    names = [it[0] for it in items]
    done = read_pose_lines(args.out)
    todo_index = [j for j, n in enumerate(names) if n not in done]
    if len(todo_index) < len(items):
        print(f"skipping {len(items) - len(todo_index)} queries already in {args.out}", flush=True)
    results = []
    if todo_index:
        with connect(args.ray, _cpus_wanted(args)):
            pool = _pool(args)
            try:
                ckpt = _Checkpoint(args.out, names, done, todo_index)
                results = pool.localize([items[j] for j in todo_index], args.variant, on_result=ckpt.add)
            finally:
                pool.close()
    new_lines, failed = split_results(results)
    write_confidences(args.out, results, keep_existing=True)
    by_index = dict(zip([j for j, r in zip(todo_index, results) if r.localized], new_lines))
    lines = [done[n] if n in done else by_index[j] for j, n in enumerate(names) if n in done or j in by_index]
    lines += [ln for n, ln in done.items() if n not in set(names)]  # earlier runs' other queries stay
    return lines, failed, len(items), results


def evaluate_on_ray(args: argparse.Namespace, scene, variants: Sequence[str]) -> dict:
    """The report of ``gsplatloc evaluate --ray`` (docs/report.md), as the single-process one."""
    from ..errors import GsplatlocError
    from ..evaluation.evaluate import build_report

    require_ray()
    if not scene.queries:
        raise GsplatlocError(f"{scene.root}: the scene has no query frames (test.txt) to evaluate")
    map_name = str(args.map)
    args = absolute_paths(args)
    frames = [dataclasses.replace(f, image_path=Path(f.image_path).resolve()) for f in scene.queries]
    with connect(args.ray, _cpus_wanted(args)):
        pool = _pool(args)
        try:
            device = pool.device
            results = pool.evaluate(frames, variants)
        finally:
            pool.close()
    return build_report(scene, results, map_name, device)
