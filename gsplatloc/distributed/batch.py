"""Queries streamed to a pool of localizer actors, results back in input order.

    with connect("local"):
        pool = LocalizerPool(map_dir, WorkerShape(workers=2, threads=1))
        pool.wait_ready()                            # every actor has loaded the map
        results = pool.localize(items, "base")      # [LocalizationResult], input order
        per_variant = pool.evaluate(frames, ("base",))
        pool.close()

Each actor owns one :class:`~gsplatloc.localize.Localizer` (the map loaded once, from a
path every node reads) and runs the same per-query function as the single-process
command, so its poses equal that command's at equal thread counts. Every actor holds up
to two queries (the next one waits on it, not on the driver). A query whose actor dies is
resubmitted to the pool (Ray restarts the actor: ``max_restarts``); one that kills its
actor :data:`MAX_ATTEMPTS` times is reported not localized, as is one that raises.
"""
from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from ..errors import GsplatlocError
from ..localize.batch import failed_result, localize_query
from .cluster import WorkerShape, actor_options, set_threads

MAX_ATTEMPTS = 3  # an actor death on the same query this often: the query is not localized
IN_FLIGHT = 2  # queries queued on each actor
PROBE_S = 0.5  # seconds between probes of a restarting actor


class LocalizerActor:
    """One Localizer in a Ray actor process (``ray.remote(LocalizerActor)``)."""

    def __init__(self, map_path: str, device: str, threads: int, min_confidence: Optional[float] = None):
        set_threads(threads)
        from ..localize import Localizer, LocalizerConfig
        from ..mapping import GaussianMap
        from ..util import resolve_device

        dev = resolve_device(device)
        cfg = LocalizerConfig() if min_confidence is None else LocalizerConfig(min_confidence=min_confidence)
        self.loc = Localizer(GaussianMap.load(Path(map_path), device=dev), device=dev, config=cfg)

    def device(self) -> str:
        return str(self.loc.device)

    def pid(self) -> int:
        import os

        return os.getpid()

    def localize(self, query: tuple, variant: str):
        """``query`` = (name, load, get_K) as the CLI builds it -> LocalizationResult."""
        name, load, get_K = query
        return localize_query(self.loc, name, load, get_K, variant)

    def evaluate(self, frame, variants: Sequence[str]):
        """A scene's query frame -> {variant: LocalizationResult}."""
        from ..evaluation.evaluate import frame_results

        return frame_results(self.loc, frame, tuple(variants))


def _one_line(e: BaseException) -> str:
    """The last line of a (Ray task) error: the original exception's type and message."""
    cause = getattr(e, "cause", None) or e
    return " ".join(f"{type(cause).__name__}: {cause}".split())[:300]


class LocalizerPool:
    """``shape.workers`` localizer actors of ``shape.threads`` threads each on the connected cluster."""

    def __init__(self, map_path: Path, shape: WorkerShape, device: str = "cpu", max_restarts: int = 3,
                 min_confidence: Optional[float] = None):
        import ray

        self.shape = shape
        cls = ray.remote(LocalizerActor).options(max_restarts=max_restarts, max_task_retries=0,
                                                 **actor_options(shape.threads, device))
        path = str(Path(map_path).resolve())
        self.actors = [cls.remote(path, device, shape.threads, min_confidence) for _ in range(shape.workers)]
        self.resubmitted = 0  # queries sent again after their actor died
        self.device = device

    def wait_ready(self) -> str:
        """Block until every actor has loaded the map; its device. A map that does not
        load is a one-line GsplatlocError (the actors' own error)."""
        import ray
        from ray.exceptions import RayActorError

        try:
            self.device = ray.get([a.device.remote() for a in self.actors])[0]
            return self.device
        except RayActorError as e:
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            error = next((ln for ln in reversed(lines) if "Error:" in ln), lines[-1] if lines else "unknown")
            self.close()
            raise GsplatlocError(f"the localizer workers did not start: {error}") from None

    def localize(self, items: Sequence[tuple], variant: str, progress: bool = True,
                 on_result: Optional[Callable[[int, object], None]] = None) -> list:
        """LocalizationResult of every (name, load, get_K) item, in input order."""
        return self._run(items, lambda a, it: a.localize.remote(it, variant),
                         lambda it, why: failed_result(it[0], why), progress, on_result)

    def evaluate(self, frames: Sequence, variants: Sequence[str], progress: bool = True) -> dict[str, list]:
        """{variant: [LocalizationResult per frame, input order]} of a scene's query frames."""
        variants = tuple(variants)
        out = self._run(frames, lambda a, f: a.evaluate.remote(f, variants),
                        lambda f, why: {v: failed_result(f.name, why) for v in variants}, progress, None)
        return {v: [r[v] for r in out] for v in variants}

    def _run(self, items: Sequence, submit, fail, progress: bool, on_result) -> list:
        """Results of ``submit(actor, item)`` for every item, in input order; an item that
        raised or lost its actor too often gets ``fail(item, reason)``."""
        from tqdm.auto import tqdm

        run = _Run(self.actors, items, submit, fail)
        bar = tqdm(total=len(items), desc="localizing", disable=not progress, dynamic_ncols=True)
        try:
            while not run.finished():
                for i in run.step():
                    bar.update(1)
                    if on_result is not None:
                        on_result(i, run.results[i])
        finally:
            bar.close()
        self.resubmitted += run.resubmitted
        return run.results

    def close(self) -> None:
        """End the actors (their CPUs go back to the cluster)."""
        import ray

        for a in self.actors:
            ray.kill(a, no_restart=True)
        self.actors = []


class _Run:
    """One run's state: queries waiting and in flight, each actor's load, the actors that
    are down (restarting: probed until they answer) or gone for good."""

    def __init__(self, actors: list, items: Sequence, submit, fail):
        self.actors, self.items, self.submit, self.fail = actors, items, submit, fail
        self.results: list = [None] * len(items)
        self.pending = collections.deque(range(len(items)))
        self.attempts: collections.Counter = collections.Counter()
        self.inflight: dict = {}  # ObjectRef -> (item index, actor index)
        self.load = [0] * len(actors)
        self.down: dict[int, float] = {}  # actor index -> when to probe it next
        self.probes: dict = {}  # ObjectRef -> actor index
        self.gone: set[int] = set()
        self.resubmitted = 0

    def finished(self) -> bool:
        return not (self.pending or self.inflight)

    def step(self) -> list[int]:
        """Submit what fits, wait for the next answer; the item indices completed."""
        import ray

        self._fill()
        if not self.inflight and not self.down:  # every actor is gone
            return [self._complete(i, self.fail(self.items[i], "every worker died")) for i in list(self.pending)]
        refs = list(self.inflight) + list(self.probes)
        ready = ray.wait(refs, num_returns=1, timeout=PROBE_S if self.down else None)[0]
        return [i for ref in ready for i in self._answer(ref)]

    def _fill(self) -> None:
        now = time.monotonic()
        for a, t in list(self.down.items()):
            if t <= now and a not in self.probes.values():
                self.probes[self.actors[a].device.remote()] = a
        up = [a for a in range(len(self.actors)) if a not in self.down and a not in self.gone]
        for a in sorted(up, key=self.load.__getitem__):
            while self.pending and self.load[a] < IN_FLIGHT:
                i = self.pending.popleft()
                self.inflight[self.submit(self.actors[a], self.items[i])] = (i, a)
                self.load[a] += 1

    def _complete(self, i: int, result) -> int:
        self.results[i] = result
        if i in self.pending:
            self.pending.remove(i)
        return i

    def _answer(self, ref) -> list[int]:
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError

        if ref in self.probes:
            a = self.probes.pop(ref)
            try:
                ray.get(ref)
                del self.down[a]  # restarted
            except ActorUnavailableError:
                self.down[a] = time.monotonic() + PROBE_S
            except RayActorError:  # out of restarts
                self.gone.add(a)
                del self.down[a]
            return []
        i, a = self.inflight.pop(ref)
        self.load[a] -= 1
        try:
            return [self._complete(i, ray.get(ref))]
        except RayActorError:
            self.down.setdefault(a, time.monotonic())
            self.attempts[i] += 1
            if self.attempts[i] < MAX_ATTEMPTS:
                self.resubmitted += 1
                self.pending.appendleft(i)
                return []
            return [self._complete(i, self.fail(self.items[i], f"its worker died {MAX_ATTEMPTS} times on it"))]
        except RayTaskError as e:
            return [self._complete(i, self.fail(self.items[i], _one_line(e)))]
