"""Evaluation service: runs batches of requests serially, in a process pool, or on a Dask cluster.

Why a service: correctors ask for a mesh of evaluations at once and do not care where they run.
Every finished evaluation goes to the journal the moment it completes, and requests already in
the journal are answered from it (that is how --resume works). Each worker process holds its own
FMU instance, created on first use.
"""
from __future__ import annotations

import atexit
import math
import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, replace
from fractions import Fraction
from pathlib import Path
from typing import Callable

from .evaluation import EvalRequest, EvalResult, Evaluator, steps_for
from .journal import Journal
from .rig import Rig, RigConfig

_WORKER: dict = {}


class ServiceSetupError(RuntimeError):
    """What would run the evaluations cannot be had (no Dask, no scheduler at the address, a pool
    for an FMU without state snapshots): an option to change, named before any evaluation."""


def _evaluator(cfg: RigConfig, fmu_path: str, unzip_dir: str | None) -> Evaluator:
    if unzip_dir is not None and not os.path.isdir(unzip_dir):  # the master's extraction, on another machine (a
        unzip_dir = None                                         # Dask worker): this one extracts the FMU itself
    key = (fmu_path, repr(cfg))
    ev = _WORKER.get(key)
    if ev is None:
        ev = Evaluator(Rig(cfg, fmu_path, unzip_dir, instance_name=f"worker{len(_WORKER)}"))
        _WORKER[key] = ev
    return ev


def _watch_parent(parent: int) -> None:
    """Workers die with their parent: a kill -9 of the master must not leave them running."""

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _evaluate_in_worker(cfg: RigConfig, fmu_path: str, unzip_dir: str | None, req: EvalRequest) -> dict:
    return _evaluator(cfg, fmu_path, unzip_dir).evaluate(req).to_dict()


def _evaluate_together_in_worker(cfg: RigConfig, fmu_path: str, unzip_dir: str | None,
                                 reqs: list[EvalRequest]) -> list[dict]:
    """Requests of one warm-start anchor, one after the other on one worker: its anchor run made once."""
    ev = _evaluator(cfg, fmu_path, unzip_dir)
    return [ev.evaluate(r).to_dict() for r in reqs]


class _Pool(ProcessPoolExecutor):
    """A process pool that remembers every worker it started: when one dies, the pool forgets its workers,
    and what the dead one died of (its exit signal) is what names the failure. It also counts the tasks
    in flight (submitted, not finished) of every service sharing it: a background service submits only
    while fewer than `workers` are (see EvaluationService.background)."""

    def __init__(self, workers: int, **kwargs):
        super().__init__(workers, **kwargs)
        self.workers, self.in_flight, self.slots = workers, 0, threading.Condition()

    def submit(self, fn, /, *args, background: bool = False, **kwargs):
        with self.slots:
            while background and self.in_flight >= self.workers and not getattr(self, "_broken", False):
                self.slots.wait(0.5)
            self.in_flight += 1
        try:
            fut = super().submit(fn, *args, **kwargs)
        except BaseException:
            self._ended(None)
            raise
        fut.add_done_callback(self._ended)
        return fut

    def _ended(self, _fut) -> None:
        with self.slots:
            self.in_flight -= 1
            self.slots.notify_all()

    def free(self) -> int:
        """Workers not taken by any service's tasks in flight, now."""
        with self.slots:
            return max(0, self.workers - self.in_flight)

    def _spawn_process(self):
        super()._spawn_process()
        self.started = {**getattr(self, "started", {}), **self._processes}  # pid -> process


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _shared_pool(workers: int) -> ProcessPoolExecutor:
    """One pool of worker processes per size and process, kept for the next service (a study runs a
    trace and then its cross-checks: starting workers costs seconds each time); closed at exit.
    Workers keep their FMU instances between services of the same rig and FMU."""
    pool = _POOLS.get(workers)
    if pool is not None and getattr(pool, "_broken", False):
        _DEAD.extend(_died_of(pool))  # what broke it, for the report (the pool is replaced now)
        pool = None
    if pool is None:
        pool = _POOLS[workers] = _Pool(workers, mp_context=mp.get_context("spawn"),
                                       initializer=_watch_parent, initargs=(os.getpid(),))
    return pool


def _warm_worker(cfg: RigConfig, fmu_path: str, unzip_dir: str) -> None:
    """Make this worker's FMU instance (imports the plant, loads its compiled code): the start-up
    cost its first evaluation would otherwise pay."""
    _evaluator(cfg, fmu_path, unzip_dir)


_WARMED: set = set()


def start_workers(cfg: RigConfig, fmu_path: str | Path, workers: int) -> None:
    """Start the local pool's workers and their FMU instances now, in the background, so their
    start-up (a second or so each) overlaps the caller's own preparations instead of delaying the
    first batch. Once per pool, rig and FMU; nothing without a pool (workers <= 1) or for an FMU
    without state snapshots (the service refuses a pool for it: warming one would only delay that)."""
    if workers <= 1:
        return
    from .fmu import extract_cached, read_description

    if not read_description(fmu_path).coSimulation.canGetAndSetFMUstate:
        return

    pool = _shared_pool(workers)
    key = (id(pool), str(fmu_path), repr(cfg))
    if key in _WARMED:  # (reproduce starts them, then its trace asks again)
        return
    _WARMED.add(key)
    unzip_dir = str(extract_cached(fmu_path))
    for _ in range(workers):
        pool.submit(_warm_worker, cfg, str(fmu_path), unzip_dir)


_CLIENTS: dict[str, object] = {}
_CLIENTS_LOCK = threading.Lock()


def _shared_client(address: str, client_class):
    """One Dask client per scheduler address and process, shared by its services and closed at exit. Why: a
    chart runs two chains of services at once, in threads; a service that closed its own client at its end
    while another waited on its futures left that one waiting for ever."""
    with _CLIENTS_LOCK:
        client = _CLIENTS.get(address)
        if client is None or getattr(client, "status", "") in ("closing", "closed"):
            client = _CLIENTS[address] = client_class(address)
        return client


_DEAD: list[str] = []  # the signals the workers of replaced broken pools died of


def _died_of(pool: ProcessPoolExecutor) -> list[str]:
    """The exit signals of a broken pool's workers (those still running are being ended by the pool)."""
    import signal

    names = []
    for proc in list(getattr(pool, "started", {}).values()):
        if proc.exitcode is None:  # a broken pool ends its workers: give the dead one time to be reaped
            proc.join(timeout=0.5)
        code = proc.exitcode
        if code is not None and code < 0:
            try:
                names.append(signal.Signals(-code).name)
            except ValueError:
                names.append(f"signal {-code}")
    return names


def dead_worker_signals() -> list[str]:
    """The signals the shared pools' dead workers died of, as the operating system reports them
    ("SIGSEGV" for a plant FMU that crashed its process, "SIGKILL" for one killed by hand or by the
    out-of-memory killer): what names a broken pool's cause. Read once: the list is then emptied."""
    names = _DEAD + [n for pool in list(_POOLS.values()) if getattr(pool, "_broken", False) for n in _died_of(pool)]
    _DEAD.clear()
    return names


@atexit.register
def close_pools() -> None:
    """Shut the shared worker pools down (at exit, or earlier): a process that forks after using one
    must not hand its children a pool whose threads they lack (a child's first batch would wait for
    ever; mutmut forks a test process per mutant). The next service starts a fresh pool."""
    for pool in _POOLS.values():
        pool.shutdown(wait=True, cancel_futures=True)
    _POOLS.clear()
    _WARMED.clear()
    with _CLIENTS_LOCK:
        for client in _CLIENTS.values():
            try:
                client.close(timeout=5)
            except Exception:  # a scheduler already gone: nothing to close
                pass
        _CLIENTS.clear()


def _chain_in_worker(cfg: RigConfig, fmu_path: str, unzip_dir: str | None, fn, args: tuple):
    runner = LocalRunner(_evaluator(cfg, fmu_path, unzip_dir), cfg)
    return fn(runner, *args), runner.cost


class Cost:
    """Plant evaluations and simulated seconds the algorithm used (journal hits included, so a
    resumed run reports the same costs), wall seconds spent in this process, journal hits.

    Why the simulated seconds are summed exactly (as a fraction; ``sim_time`` is its float): with a
    pool, evaluations finish in any order, and a float sum depends on the order in its last bits; an
    exact sum does not, so serial, parallel and resumed runs report the same number to the bit."""

    def __init__(self, evaluations: int = 0, sim_time: float = 0.0, wall_time: float = 0.0, replayed: int = 0,
                 restarts: int = 0):
        self.evaluations = evaluations
        self._sim, self._odd = Fraction(0), 0.0  # finite seconds, exactly; nan/inf apart (they have no fraction)
        self.add_sim(sim_time)
        self.wall_time = wall_time
        self.replayed = replayed
        self.restarts = restarts  # new FMU instances made to change a fixed parameter

    @property
    def sim_time(self) -> float:
        """Simulated seconds: the exact sum, rounded once."""
        return float(self._sim) + self._odd

    @sim_time.setter
    def sim_time(self, seconds: float) -> None:
        self._sim, self._odd = Fraction(0), 0.0
        self.add_sim(seconds)

    def add_sim(self, seconds: float) -> None:
        """Add simulated seconds exactly (in any order, the same sum)."""
        if math.isfinite(seconds):
            self._sim += Fraction(seconds)
        else:
            self._odd += seconds

    def _fields(self) -> tuple:
        return self.evaluations, self.sim_time, self.wall_time, self.replayed, self.restarts

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Cost) and self._fields() == other._fields()

    def __repr__(self) -> str:
        return ("Cost(evaluations={}, sim_time={!r}, wall_time={!r}, replayed={}, restarts={})"
                .format(*self._fields()))

    def __sub__(self, other: "Cost") -> "Cost":
        d = Cost(self.evaluations - other.evaluations, 0.0, self.wall_time - other.wall_time,
                 self.replayed - other.replayed, self.restarts - other.restarts)
        d._sim, d._odd = self._sim - other._sim, self._odd - other._odd
        return d

    def copy(self) -> "Cost":
        c = Cost(self.evaluations, 0.0, self.wall_time, self.replayed, self.restarts)
        c._sim, c._odd = self._sim, self._odd
        return c

    def count(self, r: EvalResult) -> None:
        """One evaluation's own cost (its anchor's is counted by the service, once)."""
        self.evaluations += 1
        self.add_sim(r.sim_time)
        self.restarts += r.restarts

    def add_work(self, other: "Cost") -> None:
        """Another account's evaluations, simulated seconds and restarts (wall time is this process's).
        Its seconds as it reports them (rounded once): a sweep's cost taken from the journal adds the same."""
        self.evaluations += other.evaluations
        self.add_sim(other.sim_time)
        self.restarts += other.restarts


class LocalRunner:
    """What a chain of state-dependent runs needs (evaluate, rig, cfg, cost) on one FMU instance,
    here or in a worker: such a chain starts from a kick, so it gives the same results wherever it
    runs, and several chains can run at once."""

    def __init__(self, evaluator: Evaluator, cfg: RigConfig):
        self._ev, self.cfg, self.cost = evaluator, cfg, Cost()

    @property
    def rig(self) -> Rig:
        return self._ev.rig

    def evaluate(self, requests: list[EvalRequest]) -> list[EvalResult]:
        out = []
        for req in requests:
            w0 = time.perf_counter()
            res = self._ev.evaluate(req)
            self.cost.count(res)
            self.cost.wall_time += time.perf_counter() - w0
            out.append(res)
        return out


#: functions called with each new EvaluationService (a live progress display reads its ``cost``: live_progress)
SERVICE_CREATED: list[Callable[["EvaluationService"], None]] = []


class EvaluationService:
    def __init__(self, cfg: RigConfig, fmu_path: str | Path, journal: Journal | None = None, workers: int = 1,
                 scheduler: str | None = None, unzip_dir: str | Path | None = None):
        self.cfg = cfg
        self.fmu_path = str(fmu_path)
        self.journal = journal
        self.cost = Cost()
        self._anchors_seen: set = set()
        self.on_result = None  # progress callback(request, result)
        if unzip_dir is None:
            from .fmu import extract_cached

            unzip_dir = extract_cached(self.fmu_path)
        self.unzip_dir = str(unzip_dir)
        self._local = _evaluator(cfg, self.fmu_path, self.unzip_dir)
        self._pool = None
        self._client = None
        self._ahead: dict = {}  # request key -> future of a prefetched evaluation (local pool only)
        #: background work (a chart's branches beside its chains of folds): on a local pool, each request is
        #: submitted only when a worker is free of every service's work, so that work others wait for goes
        #: first; on Dask, at a lower priority. Where it runs never changes a result, only when.
        self.background = False
        # the cost account and anchors seen: evaluate may be called from two threads (a study's orbit
        # runs beside its separatrix), each on the pool's workers
        self._books = threading.Lock()
        if scheduler:
            try:
                from dask.distributed import Client
            except ImportError as e:
                raise ServiceSetupError("--scheduler needs the optional dependency: "
                                        "pip install 'shimmy-cbc[cluster]'") from e
            try:
                self._client = _shared_client(scheduler, Client)
            except (OSError, ValueError, TypeError) as e:  # unreachable, timed out, not an address
                raise ServiceSetupError(f"--scheduler {scheduler}: no Dask scheduler there ({e}); start one "
                                        "(dask scheduler) and give its address, or run without --scheduler") from e
        elif workers > 1:
            if not self._local.rig.supports_snapshots:
                raise ServiceSetupError("parallel evaluation needs an FMU with state snapshots (canGetAndSetFMUstate); "
                                        "without them evaluations run on from each other and depend on their "
                                        "order: run with --workers 1")
            self._pool = _shared_pool(workers)
            self._workers = workers
        for hook in SERVICE_CREATED:
            hook(self)

    @property
    def rig(self) -> Rig:
        return self._local.rig

    def evaluate(self, requests: list[EvalRequest]) -> list[EvalResult]:
        """Results in request order; journal hits are free, new results are journaled on arrival.
        With a pool or cluster, callable from several threads at once (serially: one thread only,
        the runs share the local instance)."""
        out: list[EvalResult | None] = [None] * len(requests)
        todo = []
        for i, r in enumerate(requests):
            hit = self.journal.evals.get(r.key()) if self.journal and not r.runs_on else None
            if hit is not None:
                with self._books:
                    out[i] = self._count(r, EvalResult.from_dict(hit))
                    self.cost.replayed += 1
            else:
                todo.append(i)
        w0 = time.perf_counter()
        serial = self._pool is None and self._client is None
        # state-dependent runs (and everything, when serial) stay on the local instance, in order
        local = todo if serial else [i for i in todo if requests[i].runs_on]
        for i in local:
            self._finish(requests[i], self._local.evaluate(requests[i]).to_dict(), out, i)
        todo = [] if serial else [i for i in todo if not requests[i].runs_on]
        if todo and self._pool is not None:
            futs = {}
            for group in self._tasks(requests, todo):
                if len(group) == 1:
                    i = group[0]
                    f = (self._ahead.pop(requests[i].key(), None)
                         or self._pool.submit(_evaluate_in_worker, self.cfg, self.fmu_path, self.unzip_dir, requests[i],
                                              background=self.background))
                else:
                    f = self._pool.submit(_evaluate_together_in_worker, self.cfg, self.fmu_path, self.unzip_dir,
                                          [requests[i] for i in group], background=self.background)
                futs[f] = group
            while futs:
                done, _ = wait(futs, return_when=FIRST_COMPLETED)
                for f in done:
                    group = futs.pop(f)
                    res = f.result()
                    for i, r in zip(group, res if len(group) > 1 else [res]):
                        self._finish(requests[i], r, out, i)
        elif todo:
            futs = {self._client.submit(_evaluate_in_worker, self.cfg, self.fmu_path, self.unzip_dir, requests[i],
                                        pure=False, priority=-1 if self.background else 0): i for i in todo}
            from dask.distributed import as_completed

            for f in as_completed(list(futs)):
                i = futs[f]
                self._finish(requests[i], f.result(), out, i)
        with self._books:
            self.cost.wall_time += time.perf_counter() - w0
        return out  # type: ignore[return-value]

    def _tasks(self, requests: list[EvalRequest], todo: list[int]) -> list[list[int]]:
        """The pool tasks for these requests: one each while free workers can take them all at once; else
        the requests that share a warm-start anchor (a step's held orbits) together, one task, so that one
        worker makes the anchor run once instead of each worker making it (the batch would wait for
        workers anyway). Prefetched requests stay their own tasks. Which way never changes a result."""
        if len(todo) <= 1 or self._pool.free() >= len(todo):
            return [[i] for i in todo]
        tasks: list[list[int]] = []
        by_anchor: dict = {}
        for i in todo:
            r = requests[i]
            if r.anchor is None or r.key() in self._ahead:
                tasks.append([i])
                continue
            a = self._anchor_run(r)
            if a in by_anchor:
                by_anchor[a].append(i)
            else:
                by_anchor[a] = [i]
                tasks.append(by_anchor[a])
        return tasks

    def prefetch(self, requests: list[EvalRequest]) -> None:
        """Start these requests on the local pool now; a later :meth:`evaluate` of the same requests
        waits for them instead of running them again (and journals and counts them then, as usual).
        Why: work that is known ahead (a study's orbit runs) fills workers a later batch leaves idle.
        Serial or on Dask nothing happens: evaluate computes them when asked. Results are the same."""
        if self._pool is None:
            return
        for r in requests:
            k = r.key()
            if r.runs_on or k in self._ahead or (self.journal and k in self.journal.evals):
                continue
            self._ahead[k] = self._pool.submit(_evaluate_in_worker, self.cfg, self.fmu_path, self.unzip_dir, r)

    @property
    def pool_workers(self) -> int:
        """Worker processes of the local pool (0 without one: serial, or on a Dask cluster)."""
        return self._workers if self._pool is not None else 0

    def run_chains(self, fn, arglist: list[tuple], cost: Cost | None = None,
                   capacity: Callable[[], int] | None = None) -> list:
        """fn(runner, *args) for each args, on the workers at once when there are any (else here, in
        order); returns the results in order and adds the chains' costs to `cost` (default: this
        service's). With `capacity` (local pool only) at most capacity() chains run at a time, asked
        again whenever one ends and every 50 ms: a chain is never queued ahead of evaluations, so
        another thread's evaluations (the trace beside the sweep) keep the workers it leaves them."""
        cost = self.cost if cost is None else cost
        w0 = time.perf_counter()
        if self._pool is not None:
            done: list = [None] * len(arglist)
            pending = list(enumerate(arglist))
            running: dict = {}
            while pending or running:
                limit = max(1, capacity()) if capacity else len(arglist)
                while pending and len(running) < limit:
                    i, a = pending.pop(0)
                    running[self._pool.submit(_chain_in_worker, self.cfg, self.fmu_path, self.unzip_dir, fn, a)] = i
                finished, _ = wait(running, timeout=0.05 if capacity and pending else None,
                                   return_when=FIRST_COMPLETED)
                for f in finished:
                    done[running.pop(f)] = f.result()
        elif self._client is not None:
            futs = [self._client.submit(_chain_in_worker, self.cfg, self.fmu_path, self.unzip_dir, fn, a, pure=False)
                    for a in arglist]
            done = [f.result() for f in futs]
        else:
            done = []
            for a in arglist:
                runner = LocalRunner(self._local, self.cfg)
                done.append((fn(runner, *a), runner.cost))
        for _, c in done:
            cost.add_work(c)
        cost.wall_time += time.perf_counter() - w0
        return [r for r, _ in done]

    def _anchor_run(self, req: EvalRequest):
        """The anchor run a request starts from: its anchor, at the request's own value where the parameter is
        fixed (a new instance at each value: evaluation.Evaluator runs the anchor there)."""
        return req.anchor if self.rig.tunable else replace(req.anchor, parameter=req.parameter)

    def _count(self, req: EvalRequest, r: EvalResult) -> EvalResult:
        """Count an evaluation (computed or replayed). Its warm-start anchor run is counted once, the
        first time a request names it, whichever process computed it: so serial, parallel and resumed
        runs report the same totals."""
        self.cost.count(r)
        if req.anchor is not None:
            a = self._anchor_run(req)
            if a not in self._anchors_seen:
                self._anchors_seen.add(a)
                self.cost.add_sim(steps_for(a.duration, self.cfg.dt) * self.cfg.dt)
        return r

    def _finish(self, req: EvalRequest, res: dict, out: list, i: int) -> None:
        if self.journal and not req.runs_on:
            self.journal.append({"kind": "eval", "key": req.key(), "request": asdict(req), "result": res})
        with self._books:
            r = out[i] = self._count(req, EvalResult.from_dict(res))
        if self.on_result:
            self.on_result(req, r)

    def close(self) -> None:
        for f in self._ahead.values():  # prefetched and never asked for
            f.cancel()
        self._ahead.clear()
        self._pool = None  # the pool is shared by the services of this process (see _shared_pool)
        self._client = None  # so is the Dask client (see _shared_client)
