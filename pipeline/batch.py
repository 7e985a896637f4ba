"""Many objects as one Dask job: ``svbrdf batch CAPTURE_OR_DIR... -o OUT``.

Each object is a chain of stage tasks on a ``dask.distributed`` cluster (a ``LocalCluster``
sized to the machine unless ``scheduler`` names one): ``ingest`` (the manifest checked as
``svbrdf run`` checks it, then the capture and mesh stages), one task per later stage, then
``evaluate`` (when a ``heldout.json`` sits beside the manifest) and ``report``. Objects run in
parallel; a task's stage uses the worker's threads (numba) and samples shots in-process.

- **Resumable**: every task is :func:`pipeline.runner.run_stage`, which skips a stage whose
  digest is current and commits atomically, so a batch killed at any point and run again redoes
  nothing that finished. The outputs are ``svbrdf run``'s: the same stage configs, and the
  execution fields that differ (threads, processes) are not part of any digest.
- **Isolated failures**: a task returns its error instead of raising, so a stage error is never
  retried and the object's later tasks pass it on. A task whose process dies (killed at the
  worker's memory limit, see :class:`MainThreadExecutor`, or killed from outside) is retried
  once by the scheduler (``retries=1``; a lost worker: ``distributed.scheduler.allowed-failures``
  = 1), then its object is reported with the stage and the reason. The other objects go on.
- **Main threads**: a Dask worker runs tasks in threads, and a stage run outside a process's
  main thread has corrupted the heap here (a glibc abort when the process ends, after the
  lumitexels stage: reproduced with a plain ``threading.Thread``, no Dask; the library at fault
  was not pinned down: pymeshlab, xatlas and Embree pass alone). Each worker therefore runs its
  stage tasks in one child process of its own (:class:`MainThreadExecutor`), in that child's
  main thread; the child stays up across tasks (imports and compiled kernels are paid once)
  and is started again if it dies.
- **Summary**: ``OUT/batch.json`` and ``OUT/index.html`` (one row per object: status, error,
  figures of the fit, held-out relighting error, time, a thumbnail, its ``report.html``).

A scheduler on other machines needs ``OUT`` and the captures at the same paths on every worker
(a shared filesystem); the client writes only the summary.
"""
from __future__ import annotations

import html
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

log = logging.getLogger("svbrdf")

#: The name of a held-out manifest beside a capture manifest (what ``svbrdf synth`` writes).
HELDOUT = "heldout.json"


class BatchError(ValueError):
    """A batch that cannot start: no capture found, a bad option."""


def find_captures(paths) -> list[Path]:
    """Capture manifests from files and folders: a ``.json`` file is one; a folder with a
    ``capture.json`` is one; any other folder holds one per sub-folder (``*/capture.json``).

    Raises
    ------
    BatchError naming a path that is none of those.
    """
    found = []
    for path in map(Path, paths):
        if path.is_file():
            found.append(path.resolve())
        elif (path / "capture.json").is_file():
            found.append((path / "capture.json").resolve())
        elif path.is_dir() and sorted(path.glob("*/capture.json")):
            found.extend(p.resolve() for p in sorted(path.glob("*/capture.json")))
        else:
            raise BatchError(f"{path}: not a capture manifest, nor a folder with capture.json or */capture.json")
    if not found:
        raise BatchError("no capture manifest given")
    return list(dict.fromkeys(found))


# --------------------------------------------------------------------------- where tasks run
#: Thread settings Dask's nanny gives its workers (``distributed.nanny.pre-spawn-environ``: one
#: BLAS / OpenMP thread each). A stage child gets the client's instead: BLAS sums in another
#: order with another thread count, and the outputs must be ``svbrdf run``'s, bit for bit
#: (measured: 2 of 8 small objects' fits differed with one BLAS thread).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


class MemoryLimitExceeded(MemoryError):
    """A stage child killed by its worker's memory limit (its task is retried once, then its
    object is reported with this message)."""


class MainThreadExecutor:
    """A ``concurrent.futures`` executor that runs each task in the main thread of one child
    process (spawned, so it shares no state with the worker's threads), started again when a
    task kills it: the task then fails and the scheduler retries it once (``retries=1``).

    Dask's nanny watches only its worker's own memory, not the worker's children, so this
    executor applies the worker's limit to its child the nanny's way: a child whose resident
    memory (with its own children) passes ``distributed.worker.memory.terminate`` (95 %) of
    ``memory_limit`` bytes (0: none) is killed, and its task fails with
    :class:`MemoryLimitExceeded`. ``environment``: the thread variables of
    :data:`THREAD_VARIABLES` the child starts with (None: unset)."""

    #: Seconds between two looks at the child's memory (the nanny's monitor looks every 0.1 s).
    POLL = 0.1

    def __init__(self, memory_limit: int = 0, threads: int = 1, environment: dict | None = None):
        import threading

        import dask

        self.memory_limit, self.threads = int(memory_limit or 0), int(threads)
        self.terminate_at = self.memory_limit * float(dask.config.get("distributed.worker.memory.terminate") or 1.0)
        self.environment = dict(environment or {})
        self._pool = None
        self._killed: str | None = None  # why the watchdog killed the current child
        self._busy = threading.Event()

    def _fresh_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # A spawned child reads its environment when it starts (BLAS at numpy's import).
        for name in THREAD_VARIABLES:
            if self.environment.get(name) is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = self.environment[name]
        return ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_child_init,
                                   initargs=(self.threads,))

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        if self._pool is None or getattr(self._pool, "_broken", False):
            self._pool = self._fresh_pool()
            self._killed = None
        if self.terminate_at > 0 and not hasattr(self, "_watchdog"):
            import threading

            self._watchdog = threading.Thread(target=self._watch, name="svbrdf-memory-watchdog", daemon=True)
            self._watchdog.start()
        inner, outer = self._pool.submit(fn, *args, **kwargs), Future()
        self._busy.set()

        def relay(done):
            self._busy.clear()
            if self._killed and done.exception() is not None:
                outer.set_exception(MemoryLimitExceeded(self._killed))
            elif done.exception() is not None:
                outer.set_exception(done.exception())
            else:
                outer.set_result(done.result())

        inner.add_done_callback(relay)
        return outer

    def _watch(self) -> None:
        """Kill the child when its memory passes :attr:`terminate_at` (runs in a daemon thread)."""
        import psutil
        from dask.utils import format_bytes

        worker = psutil.Process()
        while True:
            self._busy.wait()
            time.sleep(self.POLL)
            for pid in list(getattr(self._pool, "_processes", None) or {}):
                try:  # the worker's own memory counts too: the limit is the worker's
                    child = psutil.Process(pid)
                    resident = sum(p.memory_info().rss for p in [worker, child, *child.children(recursive=True)])
                except psutil.Error:
                    continue
                if resident > self.terminate_at:
                    self._killed = (f"killed at the memory limit: the worker and its stage process used "
                                    f"{format_bytes(resident)}, over {self.terminate_at / self.memory_limit:.0%} "
                                    f"of the worker's {format_bytes(self.memory_limit)}")
                    log.warning("batch: %s", self._killed)
                    child.kill()

    def shutdown(self, wait: bool = True, **kwargs) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)


def _child_init(threads: int) -> None:
    """A stage child's set-up: its thread count (numba's kernels)."""
    global _CHILD_THREADS
    _CHILD_THREADS = max(1, threads)


#: Threads of this stage child (set by :func:`_child_init`; 1 elsewhere).
_CHILD_THREADS = 1


def _threads() -> int:
    return _CHILD_THREADS


def thread_environment() -> dict:
    """This process's :data:`THREAD_VARIABLES` (a task: what a stage child runs with)."""
    return {name: os.environ.get(name) for name in THREAD_VARIABLES}


class StageChildren(WorkerPlugin):
    """A Dask worker plugin: the worker's ``"stages"`` executor, a :class:`MainThreadExecutor`
    held to the worker's own memory limit (``--memory-limit`` of a LocalCluster, or what a
    studio's ``dask worker --memory-limit`` says)."""

    name = "svbrdf-stage-children"

    def __init__(self, threads: int, environment: dict):
        self.threads, self.environment = threads, environment

    def setup(self, worker) -> None:
        limit = getattr(worker.memory_manager, "memory_limit", None) or 0
        worker.executors["stages"] = MainThreadExecutor(limit, self.threads, self.environment)

    def teardown(self, worker) -> None:
        worker.executors["stages"].shutdown(wait=False)


# --------------------------------------------------------------------------- the tasks (run on workers)

def _configs(preset, overrides: dict) -> dict:
    """Every stage's config as ``svbrdf run`` builds it, sampling shots in-process (on the
    worker's threads: ``workers`` is an execution field, in no digest)."""
    import dataclasses

    from .api import stage_configs

    configs = stage_configs(preset, **{k: dict(v) for k, v in overrides.items()})
    return {**configs, "lumitexels": dataclasses.replace(configs["lumitexels"], workers=1)}


def _use_worker_threads() -> None:
    import numba

    numba.set_num_threads(min(_threads(), numba.config.NUMBA_NUM_THREADS))


def _result(stage: str, start: float, previous: dict | None = None, **fields) -> dict:
    """A task's result: ``previous``'s, with this task's fields and its wall time in ``timings``."""
    timings = {**(previous or {}).get("timings", {}), stage: round(time.perf_counter() - start, 3)}
    return {**(previous or {}), "stage": stage, "timings": timings, **fields}


def ingest_task(manifest: str, out: str, preset, overrides: dict) -> dict:
    """The manifest checked (every image decoded), then the capture and mesh stages."""
    import dataclasses

    from .api import INGEST_STAGES
    from .manifest import load_manifest
    from .runner import ObjectFolder, run_stage

    start = time.perf_counter()
    try:
        _use_worker_threads()
        configs = _configs(preset, overrides)
        capture = load_manifest(manifest)
        configs["capture"] = dataclasses.replace(configs["capture"], manifest=capture.path)
        folder = ObjectFolder(Path(out).resolve() / capture.name)
        folder.path.mkdir(parents=True, exist_ok=True)
        ran = [run_stage(folder, name, configs[name]) for name in INGEST_STAGES]
        return _result("ingest", start, ok=True, folder=str(folder.path), name=capture.name,
                       statuses={r["stage"]: r["status"] for r in ran})
    except Exception as error:  # noqa: BLE001  (reported per object; the batch goes on)
        return _result("ingest", start, ok=False, error=str(error), manifest=manifest)


def stage_task(previous: dict, stage: str, preset, overrides: dict) -> dict:
    """One stage of an object whose previous task succeeded (else its failure passed on)."""
    from .runner import ObjectFolder, run_stage

    if not previous.get("ok"):
        return previous
    start = time.perf_counter()
    try:
        _use_worker_threads()
        result = run_stage(ObjectFolder(Path(previous["folder"])), stage, _configs(preset, overrides)[stage])
        statuses = {**previous["statuses"], stage: result["status"]}
        return _result(stage, start, previous, ok=True, statuses=statuses)
    except Exception as error:  # noqa: BLE001
        return _result(stage, start, previous, ok=False, error=f"{stage}: {error}")


def finish_task(previous: dict, manifest: str) -> dict:
    """Held-out relighting (when ``heldout.json`` is beside the manifest) and ``report.html``."""
    from .evaluate import evaluate_asset
    from .report import write_report
    from .runner import ObjectFolder

    if not previous.get("ok"):
        return previous
    start = time.perf_counter()
    try:
        folder = ObjectFolder(Path(previous["folder"]))
        heldout = Path(manifest).with_name(HELDOUT)
        evaluation, relight = None, None
        if heldout.is_file():
            evaluation = folder.path / "evaluate"
            relight = evaluate_asset(folder.interface, heldout, evaluation, progress=False)["mean_relight_error"]
        report = write_report(folder.path, evaluation)
        return _result("finish", start, previous, ok=True, relight_error=relight, report=str(report))
    except Exception as error:  # noqa: BLE001
        return _result("finish", start, previous, ok=False, error=f"evaluate/report: {error}")


# --------------------------------------------------------------------------- the client
@dataclass
class BatchOptions:
    """How a batch runs (``svbrdf batch`` options)."""

    scheduler: str | None = None
    """A running scheduler's address (``tcp://HOST:8786``); None starts a LocalCluster."""
    workers: int | None = None
    """LocalCluster worker processes (default: the machine's cores, one thread each)."""
    threads_per_worker: int = 1
    """Threads per LocalCluster worker (a stage's numba kernels use them)."""
    memory_limit: str = "auto"
    """Per-worker memory limit of the LocalCluster (Dask's syntax: "4GB"; "auto": the machine's
    memory shared out). A worker's stage process with the worker above 95 % of it is killed
    (:class:`MainThreadExecutor`). A remote scheduler's workers keep their own limits."""
    preset: str | None = None
    """A preset for every object (docs/presets.md)."""
    overrides: dict = field(default_factory=dict)
    """Per-stage config fields for every object, as ``pipeline.reconstruct`` takes them."""
    verbose: bool = False
    """Keep Dask's own INFO log lines."""


def _cluster(options: BatchOptions):
    """``(client, cluster or None)``: connected to the scheduler, or to a new LocalCluster;
    every worker gets its stage child (:class:`StageChildren`)."""
    import dask
    from distributed import Client, LocalCluster

    if not options.verbose:  # Dask's INFO lines (workers, nannies, comms) would drown the progress
        for name in [n for n in logging.root.manager.loggerDict if n.startswith("distributed")] + ["distributed"]:
            logging.getLogger(name).setLevel(logging.WARNING)
    # A worker that dies takes its task with it: retried once, then the object fails (not 3x).
    # Workers start their stage children: not daemonic (a daemon may not have children).
    dask.config.set({"distributed.scheduler.allowed-failures": 1, "distributed.worker.daemon": False})
    # Local workers start with the client's thread settings, not Dask's one BLAS thread each
    # (:data:`THREAD_VARIABLES`); the stage children inherit them.
    environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
               if k not in THREAD_VARIABLES}
    environ.update({k: os.environ[k] for k in THREAD_VARIABLES if k in os.environ})
    dask.config.set({"distributed.nanny.pre-spawn-environ": environ})
    threads = max(1, options.threads_per_worker)
    if options.scheduler:
        client, cluster = Client(options.scheduler), None
    else:
        workers = options.workers or max(1, (os.cpu_count() or 1) // threads)
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, memory_limit=options.memory_limit,
                               processes=True, dashboard_address=":0")
        client = Client(cluster)
    client.register_plugin(StageChildren(threads, thread_environment()))
    return client, cluster


def submit_object(client, index: int, manifest: Path, out: Path, stages: list[str], options: BatchOptions) -> list:
    """The object's chain of futures: ingest, each later stage, finish (the last is its result)."""
    from .api import INGEST_STAGES

    import dask

    key = f"{index:05d}-{manifest.parent.name}"
    common = dict(pure=False, retries=1)  # a retry only ever follows a crash: stage errors are values
    with dask.annotate(executor="stages"):
        futures = [client.submit(ingest_task, str(manifest), str(out), options.preset, options.overrides,
                                 key=f"ingest-{key}", **common)]
        for stage in stages:
            if stage in INGEST_STAGES:
                continue
            futures.append(client.submit(stage_task, futures[-1], stage, options.preset, options.overrides,
                                         key=f"{stage}-{key}", **common))
        futures.append(client.submit(finish_task, futures[-1], str(manifest), key=f"finish-{key}", **common))
    return futures


def run_batch(paths, out, options: BatchOptions = BatchOptions(), progress: bool = True) -> dict:
    """Run every capture of ``paths`` through the pipeline on a Dask cluster.

    Returns
    -------
    dict, also written as ``OUT/batch.json``: ``objects`` (one per capture: manifest, name,
    status "ok"/"failed", error, per-stage status, ``timings`` per task and their sum
    ``seconds``, fit figures, relight_error, report), ``failed`` (count), ``seconds``,
    ``dashboard``.
    """
    from distributed import as_completed

    from .progress import progress as progress_bar
    from .runner import available_stages

    manifests = find_captures(paths)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    from .api import stage_configs

    stage_configs(options.preset, **{k: dict(v) for k, v in options.overrides.items()})  # bad options fail here
    stages = available_stages()
    start = time.perf_counter()
    client, cluster = _cluster(options)
    dashboard = client.dashboard_link
    log.info("batch: %d objects on %s (dashboard %s)", len(manifests), client.scheduler.address, dashboard)
    duplicates = _duplicate_names(manifests)
    try:
        chains = [None if m in duplicates else submit_object(client, i, m, out, stages, options)
                  for i, m in enumerate(manifests)]
        total = sum(len(chain) for chain in chains if chain)
        with progress_bar(total, f"batch: {len(manifests)} objects", enabled=progress) as bar:
            for _ in as_completed([f for chain in chains if chain for f in chain]):
                bar.update(1)
        results = []
        for manifest, chain in zip(manifests, chains):
            if chain is None:
                results.append({"ok": False, "error": duplicates[manifest], "manifest": str(manifest)})
                continue
            try:
                results.append(chain[-1].result())
            except Exception as error:  # noqa: BLE001  (its task crashed twice: a retry failed too)
                results.append(_crashed(chain, error, manifest))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    summary = _summary(manifests, results, time.perf_counter() - start, dashboard)
    write_summary(out, summary)
    return summary


def _crashed(chain: list, error: Exception, manifest: Path) -> dict:
    """The result of an object whose task raised (its process killed twice): the stage that
    crashed, why, and what the tasks before it had found."""
    failed = next((i for i, f in enumerate(chain) if f.status == "error"), len(chain) - 1)
    stage = chain[failed].key.split("-", 1)[0]
    previous = chain[failed - 1].result() if failed > 0 else {}
    why = str(error) if isinstance(error, MemoryLimitExceeded) else f"its process died ({type(error).__name__}: {error})"
    return {**previous, "ok": False, "error": f"{stage}: {why}", "manifest": str(manifest)}


def _duplicate_names(manifests: list[Path]) -> dict:
    """Manifests whose object name an earlier one of the batch has (both would write
    ``OUT/<name>``): {manifest: message}. A manifest that does not parse is left to ingest."""
    seen, duplicates = {}, {}
    for manifest in manifests:
        try:
            name = json.loads(manifest.read_text()).get("name")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(name, str) and name in seen:
            duplicates[manifest] = f"{manifest}: name {name!r} is also {seen[name]}'s (both would write OUT/{name})"
        elif isinstance(name, str):
            seen[name] = manifest
    return duplicates


def _fit_figures(folder: str | None) -> dict:
    if not folder:
        return {}
    report = Path(folder) / "report.json"
    if not report.is_file():
        return {}
    data = json.loads(report.read_text())
    keys = ("clusters", "basis_count", "lobe_count", "rms_single", "rms_clusters", "rms_projected", "lumitexels",
            "samples_per_lumitexel")
    return {k: data[k] for k in keys if k in data}


def _summary(manifests, results, seconds: float, dashboard: str) -> dict:
    objects = []
    for manifest, result in zip(manifests, results):
        objects.append({"manifest": str(manifest), "name": result.get("name"),
                        "status": "ok" if result.get("ok") else "failed", "error": result.get("error"),
                        "folder": result.get("folder"), "stages": result.get("statuses", {}),
                        "seconds": round(sum(result.get("timings", {}).values()), 2),
                        "timings": result.get("timings", {}),
                        "fit": _fit_figures(result.get("folder")), "relight_error": result.get("relight_error"),
                        "report": result.get("report")})
    return {"objects": objects, "failed": sum(o["status"] == "failed" for o in objects),
            "seconds": round(seconds, 2), "dashboard": dashboard}


def write_summary(out: Path, summary: dict) -> None:
    """``OUT/batch.json`` and ``OUT/index.html`` (written atomically)."""
    for name, text in (("batch.json", json.dumps(summary, indent=1)), ("index.html", _index_html(out, summary))):
        temporary = out / f".{name}.{os.getpid()}"
        temporary.write_text(text)
        os.replace(temporary, out / name)


def _thumbnail(folder: str | None, out: Path) -> str:
    """A relative link to the object's first held-out comparison image, or ''."""
    if not folder:
        return ""
    images = sorted((Path(folder) / "evaluate").glob("*_compare.png"))
    return os.path.relpath(images[0], out) if images else ""


def _index_html(out: Path, summary: dict) -> str:
    rows = []
    for o in summary["objects"]:
        fit = o["fit"]
        thumb = _thumbnail(o["folder"], out)
        report = os.path.relpath(o["report"], out) if o.get("report") else ""
        cells = [html.escape(o["name"] or Path(o["manifest"]).parent.name),
                 "ok" if o["status"] == "ok" else f"<b>failed</b>: {html.escape(o['error'] or '')}",
                 str(fit.get("clusters", "")), str(fit.get("basis_count", "")),
                 f"{fit['rms_projected']:.4f}" if "rms_projected" in fit else "",
                 f"{o['relight_error']:.4f}" if o.get("relight_error") is not None else "",
                 f"{o['seconds']:.1f}",
                 f'<img src="{html.escape(thumb)}" height="64">' if thumb else "",
                 f'<a href="{html.escape(report)}">report</a>' if report else ""]
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "".join(f"<th>{h}</th>" for h in ("object", "status", "clusters", "basis", "P-RMS", "held-out relighting",
                                             "time (s)", "held-out shot", "report"))
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>svbrdf batch</title>"
            "<style>body{font-family:sans-serif}td,th{padding:2px 8px;border-bottom:1px solid #ddd}</style></head>"
            f"<body><h1>svbrdf batch: {len(summary['objects'])} objects, {summary['failed']} failed, "
            f"{summary['seconds']:.0f} s</h1><table><tr>{head}</tr>{''.join(rows)}</table></body></html>")
