"""Ray start-up and scheduling: worker actors (one per slot, models loaded once), shards handed out until done,
lost workers replaced, shards of lost workers retried a bounded number of times.

Each worker actor builds its operators once, loads the models once (`ShardWorker.setup`, before it gets its first
shard) and then processes shard after shard. Scheduling only: workers read videos and write stages, markers and
ledgers to the run directory themselves, so the driver's memory does not grow with the corpus.

Live progress: workers send a cumulative report of their shard (videos finished, frames so far) to a small
`_ProgressSink` actor at every finished video and while frames go through; the driver polls it every LIVE_POLL_S
and its `Progress` line counts those running shards until their final reports replace them.

Failures:
- an error of a video itself is recorded by the worker in the shard's ledger (error_kind "video") and never
  retried unless `resume --retry-failed`;
- a lost worker or node (the actor died: a crashed process, an OOM kill, a removed node) loses the shard in flight:
  a fresh actor is started and gets the shard again, at most `run.max_system_retries` times; a shard that
  exhausts them is recorded with error_kind "system", which the next `resume` always retries. Transient storage
  errors inside a shard are retried the same way; any other error of a shard (a bug, a broken backend) is
  recorded as "system" at once;
- an actor whose model loading (`setup`) raises stops the run with that error: every actor would fail the same way.
"""
from __future__ import annotations

import logging
import os
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from tamaththul3d import operators as ops_pkg

from tamaththul3d.workflow.config import Config, from_dict
from tamaththul3d.workflow.run.plan import manifest_rows
from tamaththul3d.workflow.run.rundir import RunDir
from tamaththul3d.workflow.run.runner import ShardWorker

if TYPE_CHECKING:
    from tamaththul3d.workflow.run.progress import Progress

log = logging.getLogger(__name__)


#: How long the driver waits for a replacement actor to start when no shard is running (e.g. the cluster lost
#: nodes and has no free slot left) before it records the remaining shards as system failures and stops.
ACTOR_START_TIMEOUT_S = 600.0


class WorkerSetupError(RuntimeError):
    """A worker actor could not load its models: every actor would fail the same way, so the run stops."""


def init_ray(address: str | None) -> bool:
    """Connect to `address`, or start a local Ray on this machine (the embedded default). True if this call
    started or connected Ray (and so must shut it down).

    Token authentication: a local Ray is private to this run, so it runs with RAY_AUTH_MODE=disabled unless the
    environment says otherwise (Ray reads the variable when it is imported, hence before `import ray`). To join a
    cluster that uses tokens, set RAY_AUTH_MODE / RAY_AUTH_TOKEN_PATH as that cluster requires."""
    if not (address or os.environ.get("RAY_ADDRESS")) and "ray" not in sys.modules:
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    import ray
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    # Inside a Ray job (`ray job submit`, a KubeRay RayJob) RAY_ADDRESS names the cluster the job runs on.
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, **kwargs)
        return True
    # Ray's socket paths must stay under 107 bytes: a short folder under the system temp dir, one per user.
    tmp = os.environ.get("TAMATHTHUL3D_RAY_TMPDIR") or os.path.join(tempfile.gettempdir(), f"t3d-ray-{os.getuid()}")
    ray.init(num_cpus=os.cpu_count(), _temp_dir=tmp, **kwargs)
    return True


def actor_resources(config: Config) -> dict[str, float]:
    """CPUs and GPUs one worker actor reserves: [run] num_cpus_per_worker, and [run] num_gpus_per_worker or, when
    that is 0, the most that any operator of the run declares (`Operator.resources()`; e.g. an onnx hand backend
    with providers = ["CUDAExecutionProvider"] needs one GPU). Reads declarations only; loads no model."""
    declared = [op.resources() for op in ops_pkg.build_operators(config).values()]
    gpus = config.run.num_gpus_per_worker or max((r.get("GPU", 0.0) for r in declared), default=0.0)
    return {"CPU": float(config.run.num_cpus_per_worker), "GPU": float(gpus)}


def _worker_count(config: Config, requested: int | None) -> int:
    """Worker actors to start: as requested (config run.workers or --workers), capped to what the cluster can
    host at once; 0 / None means one per slot (GPUs / num_gpus_per_worker, else CPUs / num_cpus_per_worker)."""
    import ray
    res = ray.cluster_resources()
    run = config.run
    need = actor_resources(config)
    slots = []
    if need["GPU"] > 0:
        slots.append(int(res.get("GPU", 0) / need["GPU"] + 1e-9))
    if need["CPU"] > 0:
        slots.append(int(res.get("CPU", 0) / need["CPU"] + 1e-9))
    capacity = min(slots) if slots else 1 << 30
    if capacity < 1:
        raise WorkerSetupError(
            f"the Ray cluster ({dict(res)}) cannot host one worker actor of {need['CPU']} CPU(s) and {need['GPU']} "
            "GPU(s) (from [run] num_cpus_per_worker / num_gpus_per_worker and the operators' declared resources); "
            "lower them, use CPU providers, or add nodes")
    n = requested or run.workers or capacity
    if n > capacity:
        log.warning("%d workers requested but the cluster hosts only %d at once; starting %d", n, capacity, capacity)
    return max(1, min(n, capacity))


class _ShardActor:
    """The Ray actor: one ShardWorker, models loaded once (`setup`), shards one after another."""

    def __init__(self, config_dict: dict[str, Any]):
        self.worker = ShardWorker(from_dict(config_dict))

    def setup(self) -> dict[str, Any]:
        import socket
        return {"setup_seconds": self.worker.setup(), "pid": os.getpid(), "host": socket.gethostname()}

    def run_shard(self, rundir: RunDir, shard: str, videos: list[dict], attempt: int, keep: list[str],
                  sink: Any = None) -> dict:
        """Run one shard; live reports go to the driver's `_ProgressSink` actor `sink` (fire and forget)."""
        send = None if sink is None else (lambda event: sink.report.remote(event))
        return self.worker.run_shard(rundir, shard, videos, attempt=attempt, keep_existing=keep,
                                     progress=send).as_dict()


@dataclass
class Outcome:
    reports: int = 0
    retried: int = 0
    lost: int = 0
    workers: int = 0
    system_failures: dict[str, str] = field(default_factory=dict)


#: Worker actors kept between driver calls in one process when the caller owns the Ray session (tests, notebooks):
#: pool key (Ray job, worker config) -> idle actors whose models are loaded. A driver that starts Ray itself shuts
#: it down at the end, actors included, and never uses this.
_POOL: dict[str, list[Any]] = {}


def _pool_key(config: Config) -> str:
    import json

    import ray
    settings = config.to_dict()
    run = settings.pop("run")  # scheduling settings do not change what an actor computes, its resources do
    context = ray.get_runtime_context()
    # Job ids repeat across Ray sessions (01000000 ...); the driver's node id does not.
    return json.dumps([context.get_node_id(), context.get_job_id(), settings, run["num_cpus_per_worker"],
                       run["num_gpus_per_worker"]], sort_keys=True, default=str)


def release_workers() -> None:
    """Kill the worker actors kept for reuse (see `_POOL`); handles of an ended Ray session are just dropped."""
    import ray
    for actors in _POOL.values():
        for actor in actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception as error:  # noqa: BLE001 - an actor of a finished session is gone already
                log.debug("dropping a worker actor of an ended Ray session: %s", error)
    _POOL.clear()


class _ProgressSink:
    """The Ray actor workers send their live shard reports to (`progress.ShardProgress`, fire and forget); the
    driver polls `latest`. Keeps only the latest report per shard (reports are cumulative)."""

    def __init__(self):
        self.reports: dict[str, dict[str, Any]] = {}

    def report(self, event: dict[str, Any]) -> None:
        current = self.reports.get(event["shard"])
        if current is None or event["attempt"] >= current["attempt"]:
            self.reports[event["shard"]] = event

    def latest(self) -> dict[str, dict[str, Any]]:
        return self.reports


#: How often the driver polls the workers' live reports (s); the line itself is printed every Progress.every_s.
LIVE_POLL_S = 0.5


def run_shards(rundir: RunDir, config: Config, shards: list[str], keep: dict[str, list[str]],
               workers: int | None, progress: Progress, lock, *, reuse_workers: bool = False) -> Outcome:
    """Give `shards` to worker actors until every one is done or out of system retries.

    reuse_workers: take set-up actors kept by an earlier call with the same config, and keep the idle ones for the
    next call (only when the caller owns the Ray session)."""
    return _Scheduler(rundir, config, shards, keep, progress, lock, reuse_workers).run(workers)


class _Scheduler:
    """The state of one `run_shards` call: the queue of shards, the actors starting, idle and busy, and the
    retries, advanced one Ray event at a time."""

    def __init__(self, rundir: RunDir, config: Config, shards: list[str], keep: dict[str, list[str]],
                 progress: Progress, lock, reuse_workers: bool):
        self.rundir, self.config, self.keep, self.progress, self.lock = rundir, config, keep, progress, lock
        self.out = Outcome()
        self.manifest = rundir.manifest()
        self.key = _pool_key(config) if reuse_workers else None
        self.queue = deque(shards)
        self.attempts = {s: 0 for s in shards}
        self.starting: dict[Any, Any] = {}   # setup ref -> actor (loading its models)
        self.idle: list[Any] = []
        self.in_flight: dict[Any, tuple[Any, str]] = {}
        self.starts = self.max_starts = 0
        self.last_event = time.monotonic()
        self.sink = self.actor_cls = None

    # -- actors
    def start_actor(self) -> None:
        if self.starts >= self.max_starts:
            return
        self.starts += 1
        actor = self.actor_cls.remote(self.config.to_dict())
        self.starting[actor.setup.remote()] = actor

    def _start_pool(self, workers: int | None) -> None:
        import ray
        if self.key is None or self.key not in _POOL:
            release_workers()  # idle actors of another config would hold the slots the new ones need
        reused = _POOL.pop(self.key, []) if self.key is not None else []
        n_workers = min(_worker_count(self.config, workers), len(self.queue))
        self.out.workers = n_workers
        need = actor_resources(self.config)
        self.actor_cls = ray.remote(_ShardActor).options(
            num_cpus=need["CPU"], num_gpus=need["GPU"],
            max_restarts=0, max_concurrency=1, scheduling_strategy="SPREAD")
        # Replacements are bounded: a cluster that keeps killing actors (OOM at model load) must not spin forever.
        self.max_starts = n_workers * (self.config.run.max_system_retries + 2)
        # The sink reserves no CPU: it only holds a few counters, and must not take a worker's slot.
        self.sink = ray.remote(_ProgressSink).options(num_cpus=0).remote()
        self.idle.extend(reused[:n_workers])
        for actor in reused[n_workers:]:
            ray.kill(actor, no_restart=True)
        for _ in range(n_workers - len(self.idle)):
            self.start_actor()

    # -- shards
    def give_up(self, shard: str, why: str) -> None:
        self.out.system_failures[shard] = why
        self.progress.lost(shard)
        try:
            _record_system_failure(self.rundir, shard, why)
        except OSError as error:
            # E.g. the disk is full: the shard's ledger keeps its unfinished rows, which resume reruns anyway.
            log.error("could not record the system failure of shard %s (%s): %s", shard, why, error)

    def lost_shard(self, shard: str, why: str) -> None:
        self.progress.lost(shard)
        if self.attempts[shard] <= self.config.run.max_system_retries:
            self.out.retried += 1
            self.queue.appendleft(shard)
        else:
            self.give_up(shard, f"{why} (after {self.attempts[shard]} attempts)")

    def _hand_out(self) -> None:
        while self.queue and self.idle:
            actor, shard = self.idle.pop(), self.queue.popleft()
            self.attempts[shard] += 1
            self.progress.started(shard, self.attempts[shard])
            ref = actor.run_shard.remote(self.rundir, shard, manifest_rows(self.manifest, shard),
                                         self.attempts[shard], self.keep.get(shard, []), self.sink)
            self.in_flight[ref] = (actor, shard)

    def _poll_live(self) -> None:
        import ray
        from ray.exceptions import RayError
        try:
            self.progress.live(ray.get(self.sink.latest.remote(), timeout=10))
        except RayError as error:  # live counts are advisory; the final reports still count every video
            log.debug("live progress unavailable: %s", error)
        self.progress.show()

    def run(self, workers: int | None) -> Outcome:
        import ray
        try:
            self._start_pool(workers)
            while self.queue or self.in_flight:
                self.lock.check()
                self._hand_out()
                pending = list(self.in_flight) + list(self.starting)
                if not pending or (not self.in_flight
                                   and time.monotonic() - self.last_event > ACTOR_START_TIMEOUT_S):
                    why = ("no worker actor could be started (all replacements used up)" if not pending else
                           f"no worker actor started within {ACTOR_START_TIMEOUT_S:.0f} s (the cluster has no free "
                           "slot)")
                    while self.queue:
                        self.give_up(self.queue.popleft(), why)
                    break
                ready, _ = ray.wait(pending, num_returns=1, timeout=min(LIVE_POLL_S, self.progress.every_s))
                self._poll_live()
                if ready:
                    self.last_event = time.monotonic()
                    self._handle(ready[0])
            if self.key is not None:
                _POOL[self.key], self.idle = self.idle, []
        finally:
            for actor in [*self.idle, *self.starting.values(), *(a for a, _ in self.in_flight.values())]:
                ray.kill(actor, no_restart=True)
            if self.sink is not None:
                ray.kill(self.sink, no_restart=True)
        return self.out

    def _handle(self, ref) -> None:
        """One finished Ray call: an actor's setup or a shard."""
        import ray
        from ray.exceptions import ActorUnschedulableError, RayError, RayTaskError, RuntimeEnvSetupError
        if ref in self.starting:
            actor = self.starting.pop(ref)
            try:
                ray.get(ref)
            except (RayTaskError, ActorUnschedulableError, RuntimeEnvSetupError) as error:
                raise WorkerSetupError(f"a worker actor could not load its models: {error}") from error
            except RayError as error:
                log.warning("a worker actor died while loading its models: %s", error)
                self.out.lost += 1
                self.start_actor()
                return
            self.idle.append(actor)
            return
        actor, shard = self.in_flight.pop(ref)
        attempt = self.attempts[shard]
        try:
            report = ray.get(ref)
        except RayTaskError as error:
            # An error raised inside run_shard: storage trouble is retried, anything else is a bug or a broken
            # backend, recorded at once (resume retries it after the fix).
            cause = error.cause if getattr(error, "cause", None) is not None else error
            log.error("shard %s failed (attempt %d): %s: %s", shard, attempt, type(cause).__name__, cause)
            if _transient(cause):
                self.lost_shard(shard, f"{type(cause).__name__}: {cause}")
            else:
                self.give_up(shard, f"{type(cause).__name__}: {cause}")
            self.idle.append(actor)
            return
        except RayError as error:
            # The worker (or its node) died: the shard's partial output has no valid markers; give it again.
            log.warning("shard %s lost with its worker (attempt %d): %s", shard, attempt, type(error).__name__)
            self.out.lost += 1
            ray.kill(actor, no_restart=True)
            self.lost_shard(shard, f"worker lost: {type(error).__name__}")
            self.start_actor()
            return
        self.out.reports += 1
        self.progress.update(report)
        self.idle.append(actor)


def _transient(error: BaseException) -> bool:
    from tamaththul3d.storage import is_transient
    return is_transient(error) or isinstance(error, (OSError, TimeoutError, ConnectionError))


def _record_system_failure(rundir: RunDir, shard: str, error: str) -> None:
    """Mark the shard's unfinished videos failed with error_kind "system" (resume always retries them)."""
    ledger = rundir.shard_ledger(shard)
    for row in list(ledger):
        if row.state != "done":
            ledger.fail(row.video_id, error, "system")
    rundir.write_ledger(shard, ledger)
