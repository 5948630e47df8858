"""Batches: many fits (``diffffd fit --batch``), many films (``diffffd animate --batch``) or
many tracked films (``diffffd track --batch``), one result per row of a CSV, run on Dask
(:mod:`dask.distributed`).

**Where it runs.** ``BatchSettings(workers=N)`` starts a ``LocalCluster`` of ``N`` worker
processes on this machine (one thread each: a fit or a film already uses the cores through
XLA, and several processes sidestep the GIL of the host solver); ``scheduler="tcp://host:8786"``
sends the items to a running Dask cluster instead (its workers need diffffd installed and the
files at the same paths: a shared file system). ``workers=0`` runs a plain loop in this
process, without Dask. Dask is an optional dependency: ``pip install 'diffffd[batch]'``.

**One process, many items.** A worker process imports diffffd once and keeps JAX's compiled
programs for all its items: items of the same image size and mesh size bucket (the surface's
sizes are bucketed) compile nothing after the first. Worker processes on one machine share
diffffd's persistent compilation cache (:mod:`diffffd._cache`: the cache settings travel to
the workers in the environment), so the second worker loads what the first compiled. Within an
item, frames and poses are batched with ``vmap`` as in a single ``diffffd animate``.

**Resume and results.** After every finished item the batch rewrites (atomically) its results
file, a CSV with one line per row::

    line,output,status,success,seconds,message,worker,key

``status`` is ``done`` (ran now), ``skipped`` (done before) or ``failed`` (the item raised:
``message`` says why, e.g. a missing picture; the other rows still run); ``success`` is
whether the row's result is good (a fit whose solver did not succeed is ``done`` with
``success`` false, as ``diffffd fit`` exits 1 but writes its files); ``key`` is a digest of the
row, its input files (size and modification time) and the settings. A batch run again with
``resume`` skips every row whose previous result is ``done``/``skipped`` with the same key and
whose output files all exist (each output is written all or none, so an existing output is
complete); changed inputs or settings run again. (The inputs are the files the row names: a
picture that a scene file names is not looked at; rerun with ``resume=False``, ``--redo``,
after changing only that.)

**The CSV formats** (a header line naming the columns, in any order; ``#`` comment lines and
blank lines are skipped; relative paths are relative to the CSV's folder):

- fits: ``source,target,output`` and optionally ``mesh`` (a mesh or scene file whose rest
  pose lives in ``source``; empty or absent: :func:`diffffd.register` makes one, as ``diffffd fit`` without
  ``--mesh`` does) and
  ``landmarks`` (a ``sx,sy,tx,ty`` CSV) and ``field`` (an ``.npz`` path: the dense
  displacement field of the fit, both directions, as ``diffffd fit --field``). ``output`` is
  the fitted scene (``.json``; the warped picture and the difference are written beside it, as
  ``diffffd fit`` does).
- films: ``scene,output`` and optionally ``image`` (instead of the scene's). ``output`` is a
  ``.gif``, a ``.mp4`` or a folder (``frames/``) as ``diffffd animate -o``.
- tracks: ``film,output`` and optionally ``mesh`` (a mesh on the reference frame; empty or
  absent: one is made there, as ``diffffd track`` without ``--mesh``) and ``image`` (the
  scene's picture instead of the reference frame). ``output`` is the tracked scene
  (``.json``; the reference frame is written beside it unless ``image`` is given).

A CSV that cannot be read as a batch (no header, an unknown or missing column, two rows with
one output, no rows) raises :class:`~diffffd._errors.BatchError` before anything runs; a row
with an empty field or an output that cannot be written fails alone.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from diffffd._atomic import check_output, write_bytes_atomic
from diffffd._commands.fit import FitSettings, fit_output_paths
from diffffd._errors import BatchError, DiffffdError

__all__ = [
    "BatchSettings",
    "AnimateSettings",
    "FitRow",
    "FilmRow",
    "TrackRow",
    "BatchItem",
    "BatchReport",
    "read_fit_rows",
    "read_film_rows",
    "read_track_rows",
    "fit_row",
    "animate_row",
    "track_row",
    "batch_fit",
    "batch_animate",
    "batch_track",
    "results_path",
]

RESULT_COLUMNS = ("line", "output", "status", "success", "seconds", "message", "worker", "key")
_INSTALL = "pip install 'diffffd[batch]'"


@dataclasses.dataclass(frozen=True)
class BatchSettings:
    """Where and how a batch runs.

    Attributes:
        workers: worker processes of a local Dask cluster (``0``: a plain loop in this
            process, no Dask); ignored with ``scheduler``.
        scheduler: address of a running Dask scheduler (``"tcp://host:8786"``), or ``None``.
        processes: local workers as processes (default) or as threads of this process.
        resume: skip the rows done before (see the module's "Resume and results").
        results: the results CSV (default: ``STEM.results.csv`` beside a batch CSV; none for
            rows given in Python).
        progress: a progress bar over the items.

    Examples:
        >>> BatchSettings(workers=2).processes
        True
        >>> BatchSettings(workers=-1)
        Traceback (most recent call last):
        ...
        diffffd._errors.BatchError: `workers` must be an integer >= 0 (0: a loop in this process); got -1.
    """

    workers: int = 1
    scheduler: str | None = None
    processes: bool = True
    resume: bool = True
    results: str | os.PathLike | None = None
    progress: bool = True

    def __post_init__(self):
        w = self.workers
        if isinstance(w, bool) or not isinstance(w, int) or w < 0:
            raise BatchError(
                f"`workers` must be an integer >= 0 (0: a loop in this process); got {w!r}."
            )


@dataclasses.dataclass(frozen=True)
class AnimateSettings:
    """What every film of an animate batch shares: the playback fields that override each
    scene's (``None``: the scene's), frames per render batch, and the frames folder options
    (as ``diffffd animate``'s options of the same names).

    Examples:
        >>> AnimateSettings(fps=6.0).playback_changes()
        {'fps': 6.0}
    """

    fps: float | None = None
    frames: int | None = None
    duration: float | None = None
    method: str | None = None
    background: object = None
    antialias: int | None = None
    batch_size: int = 8
    keep_frames: bool = False
    resume_frames: bool = False

    def playback_changes(self) -> dict:
        """The playback fields given (not ``None``)."""
        names = ("fps", "frames", "duration", "method", "background", "antialias")
        return {k: v for k in names if (v := getattr(self, k)) is not None}


@dataclasses.dataclass(frozen=True)
class FitRow:
    """One fit of a batch: paths (absolute once read from a CSV) and the CSV line.

    Examples:
        >>> FitRow("a.png", "b.png", "out/a.json").mesh is None
        True
    """

    source: str
    target: str
    output: str
    mesh: str | None = None
    landmarks: str | None = None
    line: int = 0
    field: str | None = None


@dataclasses.dataclass(frozen=True)
class FilmRow:
    """One film of a batch: the scene, the output and optionally another image.

    Examples:
        >>> FilmRow("scene.json", "film.gif").image is None
        True
    """

    scene: str
    output: str
    image: str | None = None
    line: int = 0


@dataclasses.dataclass(frozen=True)
class TrackRow:
    """One film to track: the film, the scene to write, and optionally a mesh on the
    reference frame and the scene's picture.

    Examples:
        >>> TrackRow("walk.mp4", "walk.json").mesh is None
        True
    """

    film: str
    output: str
    mesh: str | None = None
    image: str | None = None
    line: int = 0


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """The outcome of one row (one line of the results CSV).

    Examples:
        >>> BatchItem(3, "out.json", "failed", False, 0.0, "ImageError: bad").ok
        False
    """

    line: int
    output: str
    status: str  # "done", "skipped" or "failed"
    success: bool
    seconds: float
    message: str = ""
    worker: str = ""
    key: str = ""

    @property
    def ok(self) -> bool:
        """The row has a good result (done now or before, and successful)."""
        return self.status != "failed" and self.success


@dataclasses.dataclass(frozen=True)
class BatchReport:
    """The outcome of a batch: one :class:`BatchItem` per row (in row order), the results
    file (or ``None``) and the wall time.

    Examples:
        >>> report = BatchReport((BatchItem(2, "a.json", "done", True, 1.5),), None, 2.0)
        >>> report.ok, report.summary()
        (True, '1 rows: 1 done, 0 skipped, 0 failed, 0 unsuccessful in 2.0 s')
    """

    items: tuple[BatchItem, ...]
    results: Path | None
    wall_s: float

    @property
    def ok(self) -> bool:
        """Every row has a good result."""
        return all(item.ok for item in self.items)

    def count(self, status: str) -> int:
        """How many rows have this status."""
        return sum(item.status == status for item in self.items)

    @property
    def failures(self) -> tuple[BatchItem, ...]:
        """The rows without a good result (failed, or a fit that did not succeed)."""
        return tuple(item for item in self.items if not item.ok)

    def summary(self) -> str:
        """One line: rows done, skipped, failed and unsuccessful, and the time."""
        unsuccessful = sum(i.status != "failed" and not i.success for i in self.items)
        return (
            f"{len(self.items)} rows: {self.count('done')} done, {self.count('skipped')} "
            f"skipped, {self.count('failed')} failed, {unsuccessful} unsuccessful in "
            f"{self.wall_s:.1f} s"
        )


# --- reading the CSV -----------------------------------------------------------------------


def _csv_records(path: Path, required: Sequence[str], optional: Sequence[str]):
    """``[(line, {column: text})]`` of a batch CSV; raises BatchError for the file's faults."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise BatchError(f"{path}: cannot read the batch CSV ({exc.strerror or exc}).") from None
    lines = [
        (i, line)
        for i, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise BatchError(f"{path}: no header line; expected columns {','.join(required)}.")
    numbers = [i for i, _ in lines]
    reader = csv.reader(io.StringIO("\n".join(line for _, line in lines)))
    header = [h.strip().lower() for h in next(reader)]
    unknown = [h for h in header if h not in (*required, *optional)]
    missing = [c for c in required if c not in header]
    if unknown or missing or len(set(header)) != len(header):
        raise BatchError(
            f"{path}:{numbers[0]}: the header must name the columns {','.join(required)} "
            f"(and optionally {','.join(optional)}), each once; got {','.join(header)!r}"
            + (f" (unknown: {', '.join(unknown)})" if unknown else "")
            + "."
        )
    records = []
    for line, fields in zip(numbers[1:], reader, strict=True):
        if len(fields) != len(header):
            raise BatchError(
                f"{path}:{line}: expected {len(header)} fields ({','.join(header)}); "
                f"got {len(fields)}."
            )
        records.append((line, {h: f.strip() for h, f in zip(header, fields, strict=True)}))
    if not records:
        raise BatchError(f"{path}: a header but no rows; add one row per item.")
    return records


def _resolved(folder: Path, text: str) -> str | None:
    if not text:
        return None
    path = str((folder / Path(text).expanduser()).resolve())
    return path + os.sep if text.endswith(("/", os.sep)) else path  # a folder stays one


def _read_rows(path, required, optional, row_type):
    path = Path(path)
    folder = path.resolve().parent
    rows, seen = [], {}
    for line, rec in _csv_records(path, required, optional):
        values = {k: _resolved(folder, rec.get(k, "")) for k in optional}
        values.update({k: _resolved(folder, rec[k]) or "" for k in required})
        out = values["output"]
        if out and out in seen:
            raise BatchError(
                f"{path}:{line}: the output {rec['output']} is also the output of line "
                f"{seen[out]}; give every row its own output."
            )
        seen[out] = line
        rows.append(row_type(line=line, **values))
    return rows


def read_fit_rows(path: str | os.PathLike) -> list[FitRow]:
    """The rows of a fit batch CSV (``source,target,output[,mesh][,landmarks]``; relative
    paths made absolute from the CSV's folder; an empty optional field is ``None``, an empty
    required one ``""``: that row fails alone).

    Raises:
        BatchError: no header, a missing or unknown column, a row with the wrong number of
            fields, two rows with one output, no rows (naming the file and line).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = (Path(folder) / "pairs.csv").write_text(
        ...         "source,target,output\\n# a comment\\na.png,b.png,out/a.json\\n")
        ...     rows = read_fit_rows(Path(folder) / "pairs.csv")
        >>> [(r.line, Path(r.output).name, r.mesh) for r in rows]
        [(3, 'a.json', None)]
    """
    optional = ("mesh", "landmarks", "field")
    return _read_rows(path, ("source", "target", "output"), optional, FitRow)


def read_film_rows(path: str | os.PathLike) -> list[FilmRow]:
    """The rows of an animate batch CSV (``scene,output[,image]``), as :func:`read_fit_rows`.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = (Path(folder) / "films.csv").write_text("output,scene\\na.gif,a.json\\n")
        ...     [Path(r.scene).name for r in read_film_rows(Path(folder) / "films.csv")]
        ['a.json']
    """
    return _read_rows(path, ("scene", "output"), ("image",), FilmRow)


def read_track_rows(path: str | os.PathLike) -> list[TrackRow]:
    """The rows of a track batch CSV (``film,output[,mesh][,image]``), as
    :func:`read_fit_rows`.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = (Path(folder) / "films.csv").write_text("film,output\\nwalk.gif,walk.json\\n")
        ...     [Path(r.output).name for r in read_track_rows(Path(folder) / "films.csv")]
        ['walk.json']
    """
    return _read_rows(path, ("film", "output"), ("mesh", "image"), TrackRow)


def results_path(csv_path: str | os.PathLike) -> Path:
    """The default results file of a batch CSV: ``STEM.results.csv`` beside it.

    Examples:
        >>> results_path("jobs/pairs.csv").as_posix()
        'jobs/pairs.results.csv'
    """
    p = Path(csv_path)
    return p.with_name(f"{p.stem}.results.csv")


# --- one item (runs on a worker) -------------------------------------------------------------


def _failure(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def _worker_name() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def fit_row(row: FitRow, settings: FitSettings, subdiv: int | None = None) -> dict:
    """Fit one row and write its files (what a worker runs; every exception becomes a failed
    outcome). Returns ``{"status", "success", "message", "seconds", "worker"}``.

    Examples:
        >>> fit_row(FitRow("/no/a.png", "/no/b.png", "/no/a.json"), FitSettings())["status"]
        'failed'
    """
    t0 = time.perf_counter()
    try:
        from diffffd._commands.fit import (
            fit_scene,
            read_landmark_pairs,
            register_pictures,
            write_fit,
        )
        from diffffd._errors import FitError, FitWarning
        from diffffd._fit import RegisterSettings
        from diffffd._io.meshfile import load_scene_or_mesh

        if not row.mesh and row.landmarks:
            raise FitError("landmarks need a mesh (register fits images only); add a mesh.")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)  # reported from result.success
            if row.mesh:
                scene = load_scene_or_mesh(row.mesh)
                landmarks = read_landmark_pairs(row.landmarks) if row.landmarks else None
                result = fit_scene(
                    scene, row.source, row.target, landmarks=landmarks, settings=settings,
                    levels=subdiv, progress=False,
                )  # fmt: skip
            else:  # no mesh: diffffd.register makes one, as `diffffd fit` without --mesh
                scene = None
                keywords = {} if subdiv is None else {"subdivision": subdiv}
                if settings.max_steps is not None:
                    keywords["max_steps"] = settings.max_steps
                result = register_pictures(
                    row.source, row.target, settings=RegisterSettings(**keywords)
                )
        write_fit(
            row.output, scene, result, source=row.source, target=row.target,
            field=row.field, settings=settings,
        )  # fmt: skip
        status, success = "done", bool(result.success)
        message = "" if success else f"the solver did not succeed: {result.message}"
    except Exception as exc:  # one row's failure is reported, not fatal
        status, success, message = "failed", False, _failure(exc)
    seconds = time.perf_counter() - t0
    return dict(
        status=status, success=success, message=message, seconds=seconds, worker=_worker_name()
    )


def animate_row(row: FilmRow, settings: AnimateSettings) -> dict:
    """Render one row's film (what a worker runs), as :func:`fit_row`.

    Examples:
        >>> animate_row(FilmRow("/no/scene.json", "/no/a.gif"), AnimateSettings())["status"]
        'failed'
    """
    t0 = time.perf_counter()
    try:
        from diffffd._animate import RenderSettings
        from diffffd._commands.film import playback_with, write_scene_animation
        from diffffd._io.film import FilmOptions
        from diffffd._io.meshfile import load_scene

        scene = load_scene(row.scene)
        result = write_scene_animation(
            row.output,
            scene,
            image=row.image,
            playback=playback_with(scene, **settings.playback_changes()),
            render=RenderSettings(batch_size=settings.batch_size),
            film=FilmOptions(resume=settings.resume_frames, keep_frames=settings.keep_frames),
            progress=False,
        )
        status, success, message = "done", True, f"{result.n_frames} frames"
    except Exception as exc:  # one row's failure is reported, not fatal
        status, success, message = "failed", False, _failure(exc)
    seconds = time.perf_counter() - t0
    return dict(
        status=status, success=success, message=message, seconds=seconds, worker=_worker_name()
    )


def track_row(row: TrackRow, job) -> dict:
    """Track one row's film and write its scene (what a worker runs), as :func:`fit_row`;
    ``job`` is the :class:`~diffffd._commands.track.TrackJob` every row shares (the row's
    ``mesh``, when given, replaces the job's). A track with failed frames is ``done`` with
    ``success`` false (``diffffd track`` exits 1 but writes its scene).

    Examples:
        >>> from diffffd._commands.track import TrackJob
        >>> track_row(TrackRow("/no/walk.gif", "/no/walk.json"), TrackJob())["status"]
        'failed'
    """
    t0 = time.perf_counter()
    try:
        from diffffd._commands.track import write_track

        if row.mesh:
            job = dataclasses.replace(job, mesh=row.mesh)
        result, scene, _ = write_track(row.film, row.output, job, image=row.image, progress=False)
        status, success = "done", bool(result.success)
        message = f"{result.message}; {len(scene.poses)} keys of {result.n_frames} frames"
    except Exception as exc:  # one row's failure is reported, not fatal
        status, success, message = "failed", False, _failure(exc)
    seconds = time.perf_counter() - t0
    return dict(
        status=status, success=success, message=message, seconds=seconds, worker=_worker_name()
    )


# --- the batch -------------------------------------------------------------------------------


def _stat(path: str | None):
    if not path:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def _key(row, inputs: Sequence[str | None], settings: dict) -> str:
    doc = {
        "row": {k: v for k, v in dataclasses.asdict(row).items() if k != "line"},
        "inputs": [_stat(p) for p in inputs],
        "settings": settings,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _read_results(path: Path | None) -> dict[str, dict]:
    """The previous results by output (an unreadable file: none)."""
    if path is None or not path.is_file():
        return {}
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            return {rec["output"]: rec for rec in csv.DictReader(fh) if rec.get("output")}
    except (OSError, csv.Error, UnicodeDecodeError):
        return {}


def _write_results(path: Path | None, items: dict[int, BatchItem]) -> None:
    if path is None:
        return
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(RESULT_COLUMNS)
    for line in sorted(items):
        it = items[line]
        writer.writerow(
            [it.line, it.output, it.status, str(it.success).lower(), f"{it.seconds:.3f}",
             it.message, it.worker, it.key]
        )  # fmt: skip
    write_bytes_atomic(path, buf.getvalue().encode("utf-8"), fsync=False, error=BatchError)


@dataclasses.dataclass(frozen=True)
class _Job:
    """What differs between a fit batch and an animate batch."""

    kind: str  # "fit" or "animate"
    function: Callable
    arguments: tuple
    outputs: Callable  # row -> the paths that must all exist when the row is done
    check: Callable  # row -> None, or raises DiffffdError for a row that cannot run
    inputs: Callable  # row -> input paths (for the key)
    settings: dict


def _plan(job: _Job, rows, previous: dict, resume: bool):
    """``(todo [(row, key)], settled {line: BatchItem})``: rows to run, and rows skipped or
    failed before running (an empty field, an output that cannot be written)."""
    todo, settled = [], {}
    for row in rows:
        key = _key(row, job.inputs(row), job.settings)
        try:
            job.check(row)
        except DiffffdError as exc:
            settled[row.line] = BatchItem(
                row.line, row.output or "", "failed", False, 0.0, _failure(exc), key=key
            )
            continue
        rec = previous.get(row.output)
        done_before = rec is not None and rec.get("status") in ("done", "skipped")
        if resume and done_before and rec.get("key") == key:
            if all(Path(p).exists() for p in job.outputs(row)):
                settled[row.line] = BatchItem(
                    row.line, row.output, "skipped", rec.get("success") == "true",
                    float(rec.get("seconds") or 0.0), rec.get("message", ""),
                    rec.get("worker", ""), key,
                )  # fmt: skip
                continue
        todo.append((row, key))
    return todo, settled


def _dask():
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise BatchError(
            f"batches run on Dask (dask.distributed), which cannot be imported ({exc}); "
            f"install it with `{_INSTALL}`, or run a plain loop in this process with "
            "--workers 0 (workers=0)."
        ) from None
    return Client, LocalCluster, as_completed


def _worker_environ(workers: int) -> dict:
    """The environment of local worker processes: the cores shared out, one share each.

    Dask's default (``distributed.nanny.pre-spawn-environ``) is one BLAS thread and glibc
    trimming freed memory back to the system after every 64 KiB: tuned for many small NumPy
    tasks (one probe on the loaded 2-core machine, one worker, 128² fits: 2.8 s an item
    without it, 4-5 s with either setting). A fit is one long task: no trimming, and
    ``cores // workers`` BLAS/OpenMP threads per worker, so that N workers do not run N times
    the threads of the cores (a thread count a user set in the environment is kept).

    ``XLA_FLAGS`` is left as it is (the user's, if any): JAX's persistent cache keys every
    program by the XLA flags of its process, so workers with flags of their own (such as
    ``--xla_cpu_multi_thread_eigen=false``) could load nothing that a plain ``diffffd fit``
    or a batch of another worker count compiled: every worker of a first batch compiled every
    program again.
    """
    per = max(1, (os.cpu_count() or 1) // max(1, workers))
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    return {name: str(per) for name in names if name not in os.environ}


@contextlib.contextmanager
def _client(batch: BatchSettings):
    """A Dask client: of the scheduler named, or of a new local cluster (closed after)."""
    Client, LocalCluster, _ = _dask()
    if batch.scheduler:
        try:
            client = Client(batch.scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise BatchError(
                f"cannot reach the Dask scheduler at {batch.scheduler} ({exc}); check the "
                "address (tcp://host:8786) and that the scheduler is running."
            ) from None
        with client:
            yield client
        return
    import dask

    with (
        dask.config.set(
            {
                "distributed.nanny.pre-spawn-environ": _worker_environ(batch.workers),
                "distributed.worker.profile.enabled": False,
            }
        ),
        LocalCluster(
            n_workers=batch.workers,
            threads_per_worker=1,
            processes=batch.processes,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


@contextlib.contextmanager
def _pool(batch: BatchSettings, todo):
    """A Dask client for the rows to run, or ``None`` (a plain loop, or nothing to run)."""
    if not todo or (batch.workers == 0 and not batch.scheduler):
        yield None
        return
    with _client(batch) as client:
        yield client


def _outcomes(job: _Job, todo, client) -> Iterator[tuple]:
    """``(row, key, outcome dict)`` as items finish: on the Dask ``client``, else in a loop."""
    if client is None:
        for row, key in todo:
            yield row, key, job.function(row, *job.arguments)
        return
    *_, as_completed = _dask()
    futures = {
        client.submit(
            job.function, row, *job.arguments, key=f"diffffd-{job.kind}-{row.line}-{key[:16]}"
        ): (row, key)
        for row, key in todo
    }
    for future in as_completed(futures):
        row, key = futures[future]
        try:
            outcome = future.result()
        except Exception as exc:  # a worker lost, or what the item could not catch
            outcome = dict(status="failed", success=False, message=_failure(exc), seconds=0.0)
        yield row, key, outcome


def _run(job: _Job, rows, batch: BatchSettings, results: Path | None) -> BatchReport:
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    if results is not None:
        check_output(results, suffixes=(".csv",), what="the batch results (CSV)", error=BatchError)
    if batch.workers or batch.scheduler:
        _dask()  # Dask missing: say so before anything runs
    todo, items = _plan(job, rows, _read_results(results), batch.resume)
    with _pool(batch, todo) as client:  # a scheduler not reached: nothing written
        _write_results(results, items)
        bar = tqdm(
            total=len(rows), initial=len(items), desc=f"{job.kind} batch", unit="item",
            disable=not batch.progress, dynamic_ncols=True,
        )  # fmt: skip
        try:
            for row, key, out in _outcomes(job, todo, client):
                items[row.line] = BatchItem(
                    row.line, row.output, out["status"], bool(out["success"]),
                    float(out.get("seconds", 0.0)), out.get("message", ""),
                    out.get("worker", ""), key,
                )  # fmt: skip
                _write_results(results, items)
                bar.update(1)
                bar.set_postfix(failed=sum(not it.ok for it in items.values()), refresh=False)
        finally:
            bar.close()
    ordered = tuple(items[row.line] for row in rows)
    return BatchReport(ordered, results, time.perf_counter() - t0)


def _rows(rows, reader, row_type, batch: BatchSettings):
    """``(rows, results path)`` from a CSV path or a sequence of rows."""
    if isinstance(rows, str | os.PathLike):
        default = results_path(rows)
        return reader(rows), Path(batch.results) if batch.results is not None else default
    rows = [
        dataclasses.replace(r, line=i) if r.line == 0 else r for i, r in enumerate(rows, start=1)
    ]
    if not all(isinstance(r, row_type) for r in rows):
        raise BatchError(f"batch rows must be {row_type.__name__} records or a CSV path.")
    outputs = [r.output for r in rows]
    if len(set(outputs)) != len(outputs):
        raise BatchError("two batch rows have the same output; give every row its own output.")
    return rows, Path(batch.results) if batch.results is not None else None


def _check_fit_row(row: FitRow) -> None:
    empty = [k for k in ("source", "target", "output") if not getattr(row, k)]
    if empty:
        raise BatchError(f"line {row.line}: empty {', '.join(empty)}; fill in every column.")
    out, *pictures = fit_output_paths(row.output)
    check_output(out, suffixes=(".json",), what="the fitted scene (JSON)", error=BatchError)
    for p in pictures:
        check_output(p, suffixes=(".png",), what="an image", error=BatchError)
    if row.field:
        what = "the displacement field (.npz)"
        check_output(row.field, suffixes=(".npz",), what=what, error=BatchError)


def batch_fit(
    rows: str | os.PathLike | Sequence[FitRow],
    *,
    settings: FitSettings | None = None,
    batch: BatchSettings | None = None,
    subdiv: int | None = None,
) -> BatchReport:
    """Fit many pairs, one result per row (what ``diffffd fit --batch PAIRS.csv`` does): each
    row is a ``diffffd fit`` (the fitted scene, the warped source and its difference to the
    target), run on Dask workers or in a loop; see the module's CSV format and "Resume and
    results".

    Args:
        rows: a batch CSV (``source,target,output[,mesh][,landmarks]``) or :class:`FitRow`
            records.
        settings: the fit settings of every row (:class:`FitSettings`; default: ``diffffd
            fit``'s).
        batch: where it runs, resume, results file, progress (:class:`BatchSettings`).
        subdiv: subdivision levels (default: the scene's; 3 for a mesh file or a made mesh).

    Returns:
        The :class:`BatchReport`: ``report.ok`` when every row succeeded.

    Raises:
        BatchError: a CSV that is not a batch, Dask missing, a scheduler not reached (before
            any row runs). A bad row does not raise: it is a failed item.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[:24, :24]
        >>> a = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     f = Path(folder)
        ...     _ = diffffd.write_image(f / "a.png", a)
        ...     _ = diffffd.write_image(f / "b.png", np.roll(a, 1, axis=1))
        ...     _ = (f / "pairs.csv").write_text("source,target,output\\n"
        ...                                      "a.png,b.png,ab.json\\nmissing.png,b.png,m.json\\n")
        ...     report = batch_fit(f / "pairs.csv", settings=FitSettings(levels=1, max_steps=3),
        ...                        batch=BatchSettings(workers=1, processes=False, progress=False),
        ...                        subdiv=1)
        ...     again = batch_fit(f / "pairs.csv", settings=FitSettings(levels=1, max_steps=3),
        ...                       batch=BatchSettings(workers=0, progress=False), subdiv=1)
        >>> [(item.line, item.status) for item in report.items]
        [(2, 'done'), (3, 'failed')]
        >>> [item.status for item in again.items]
        ['skipped', 'failed']
    """
    settings = FitSettings() if settings is None else settings
    batch = BatchSettings() if batch is None else batch
    rows, results = _rows(rows, read_fit_rows, FitRow, batch)
    job = _Job(
        kind="fit",
        function=fit_row,
        arguments=(settings, subdiv),
        outputs=lambda r: [*fit_output_paths(r.output), *([r.field] if r.field else [])],
        check=_check_fit_row,
        inputs=lambda r: (r.source, r.target, r.mesh, r.landmarks),
        settings={**dataclasses.asdict(settings), "subdiv": subdiv},
    )
    return _run(job, rows, batch, results)


def _film_outputs(row: FilmRow) -> list[Path]:
    from diffffd._io.film import MANIFEST, output_kind

    p = Path(row.output)
    return [p] if output_kind(p) in ("gif", "mp4") else [p, p / MANIFEST]


def _check_film_row(row: FilmRow) -> None:
    from diffffd._io.film import output_kind

    empty = [k for k in ("scene", "output") if not getattr(row, k)]
    if empty:
        raise BatchError(f"line {row.line}: empty {', '.join(empty)}; fill in every column.")
    kind = output_kind(row.output)
    folder = kind not in ("gif", "mp4")
    what = "a folder of PNG frames" if folder else f"a .{kind} animation"
    check_output(row.output, folder=folder, what=what, error=BatchError)


def batch_animate(
    rows: str | os.PathLike | Sequence[FilmRow],
    *,
    settings: AnimateSettings | None = None,
    batch: BatchSettings | None = None,
) -> BatchReport:
    """Render many scenes' films, one per row (what ``diffffd animate --batch SCENES.csv``
    does), as :func:`batch_fit`; each row is a ``diffffd animate SCENE -o OUTPUT`` with the
    playback overrides of ``settings``.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Pose, Scene, save_scene, write_image
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     f = Path(folder)
        ...     _ = write_image(f / "p.png", np.linspace(0, 1, 256).reshape(16, 16))
        ...     scene = Scene(mesh, image=f / "p.png", levels=1,
        ...                   poses=[Pose(time=0.0), Pose(points + 1.0, time=1.0)])
        ...     _ = save_scene(f / "s.json", scene)
        ...     _ = (f / "films.csv").write_text("scene,output\\ns.json,s.gif\\n")
        ...     report = batch_animate(f / "films.csv", settings=AnimateSettings(fps=3.0),
        ...                            batch=BatchSettings(workers=0, progress=False))
        ...     report.items[0].message, (f / "s.gif").exists()
        ('4 frames', True)
    """
    settings = AnimateSettings() if settings is None else settings
    batch = BatchSettings() if batch is None else batch
    rows, results = _rows(rows, read_film_rows, FilmRow, batch)
    job = _Job(
        kind="animate",
        function=animate_row,
        arguments=(settings,),
        outputs=_film_outputs,
        check=_check_film_row,
        inputs=lambda r: (r.scene, r.image),
        settings=dataclasses.asdict(settings),
    )
    return _run(job, rows, batch, results)


def _track_outputs(row: TrackRow) -> list[Path]:
    from diffffd._commands.track import track_output_paths

    out, texture, _ = track_output_paths(row.output)
    return [out] if row.image else [out, texture]


def _check_track_row(row: TrackRow) -> None:
    from diffffd._commands.track import track_output_paths

    empty = [k for k in ("film", "output") if not getattr(row, k)]
    if empty:
        raise BatchError(f"line {row.line}: empty {', '.join(empty)}; fill in every column.")
    out, texture, checkpoint = track_output_paths(row.output)
    check_output(out, suffixes=(".json",), what="a scene file (JSON)", error=BatchError)
    if not row.image:
        check_output(texture, suffixes=(".png",), what="the reference frame", error=BatchError)
    check_output(checkpoint, what="the checkpoint", error=BatchError)


def batch_track(
    rows: str | os.PathLike | Sequence[TrackRow],
    *,
    job=None,
    batch: BatchSettings | None = None,
) -> BatchReport:
    """Track many films, one scene per row (what ``diffffd track --batch FILMS.csv`` does), as
    :func:`batch_fit`; each row is a ``diffffd track FILM -o OUTPUT [--mesh M] [--image I]``
    with the options of ``job`` (a :class:`~diffffd._commands.track.TrackJob`: reference
    frame, keys, tolerance, levels, points of a mesh made, the :class:`~diffffd.TrackSettings`;
    ``job.resume`` continues each row's checkpoint of an interrupted track).

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> import diffffd
        >>> from diffffd._commands.track import TrackJob
        >>> yy, xx = np.mgrid[0:32, 0:32]
        >>> frames = [0.5 + 0.4 * np.sin((xx - 0.3 * i) / 3.0) * np.cos(yy / 4.0) for i in range(4)]
        >>> mesh = diffffd.ControlMesh([[-4, -4], [36, -4], [-4, 36], [36, 36]],
        ...                            [[0, 1, 3], [0, 3, 2]])
        >>> job = TrackJob(levels=1, fps=10, settings=diffffd.TrackSettings(levels=1))
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     f = Path(folder)
        ...     (f / "film").mkdir()
        ...     for i, frame in enumerate(frames):
        ...         _ = diffffd.write_image(f / "film" / f"frame_{i:03d}.png", frame)
        ...     _ = diffffd.save_mesh(f / "mesh.json", mesh)
        ...     _ = (f / "films.csv").write_text("film,mesh,output\\nfilm/,mesh.json,walk.json\\n"
        ...                                      "nothere.gif,,gone.json\\n")
        ...     report = batch_track(f / "films.csv", job=job,
        ...                          batch=BatchSettings(workers=0, progress=False))
        ...     (f / "walk.reference.png").exists()
        True
        >>> [(item.line, item.status, item.success) for item in report.items]
        [(2, 'done', True), (3, 'failed', False)]
    """
    from diffffd._commands.track import TrackJob

    job = TrackJob() if job is None else job
    batch = BatchSettings() if batch is None else batch
    rows, results = _rows(rows, read_track_rows, TrackRow, batch)
    spec = _Job(
        kind="track",
        function=track_row,
        arguments=(job,),
        outputs=_track_outputs,
        check=_check_track_row,
        inputs=lambda r: (r.film, r.mesh, r.image),
        settings=dataclasses.asdict(job),
    )
    return _run(spec, rows, batch, results)
