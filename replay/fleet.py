"""A library of session logs replayed against the current exam code: ``auscultate replay PATH...``.

Each log is one task (:func:`replay_one`), run in process one after another, or on a Dask cluster
(:mod:`auscultate.replay.cluster`). A task never raises: whatever happens to one log (not MCAP, cut
short, an exception of the exam code) becomes its result, so every log gets exactly one
:class:`LogResult`. Statuses:

``identical``
    every decision and device command bit for bit the logged one;
``within_tolerance``
    the same decisions, some floats equal only to within the replay's relative tolerance;
``diverged``
    the re-run decided differently; ``first_divergence`` says where;
``unreadable``
    the file is no session log (not MCAP, no events, no exam metadata), or it was cut short and the
    replay was the same up to where it ends (``detail`` says how far);
``failed``
    the replay raised, or the worker running it died more often than the scheduler retries.
"""

from __future__ import annotations

import glob
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

STATUSES = ("identical", "within_tolerance", "diverged", "unreadable", "failed")
LABELS = {"identical": "identical", "within_tolerance": "equal within tolerance", "diverged": "diverged",
          "unreadable": "unreadable", "failed": "failed"}
GLOB_CHARS = set("*?[")


class FleetInputError(ValueError):
    """A PATH that names no log (nothing there, an empty folder, a glob matching nothing)."""


@dataclass(frozen=True)
class ReplayOptions:
    config: str | None = None
    overrides: tuple[str, ...] = ()
    tolerance: float = 1e-9
    all_divergences: bool = False
    cache: str | None = None
    """A :class:`auscultate.replay.memo.DerivationCache` folder that every worker can read and write."""


@dataclass
class LogResult:
    log: str
    status: str
    detail: str = ""
    compared: int = 0
    logged_decisions: int = 0
    rounded: int = 0
    max_rel_diff: float = 0.0
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    """CPU time of the process running the task (all its threads), for the benchmark's per-log cost."""
    first_divergence: dict[str, Any] | None = None
    divergences: list[dict[str, Any]] = field(default_factory=list)
    log_note: str = ""
    worker: str = ""
    pid: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def ok(self) -> bool:
        return self.status in ("identical", "within_tolerance")


def expand_paths(args: Iterable[str | Path]) -> list[Path]:
    """The logs named by ``args``: files as given, folders searched for ``*.mcap`` (recursively), glob
    patterns expanded (``**`` recursive); each log once, in the order found (folders and globs sorted)."""
    out: list[Path] = []
    seen: set[str] = set()

    def add(p: Path) -> None:
        k = os.path.realpath(p)
        if k not in seen:
            seen.add(k)
            out.append(p)

    for a in args:
        s = str(a)
        p = Path(s)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.mcap") if q.is_file())
            if not found:
                raise FleetInputError(f"{p}: the folder holds no .mcap log")
            for q in found:
                add(q)
        elif p.exists():
            add(p)
        elif GLOB_CHARS & set(s):
            found = sorted(Path(q) for q in glob.glob(s, recursive=True))
            files = [q for q in found if q.is_file()]
            for q in found:
                if q.is_dir():
                    files.extend(sorted(r for r in q.rglob("*.mcap") if r.is_file()))
            if not files:
                raise FleetInputError(f"{s}: the pattern matches no log")
            for q in files:
                add(q)
        else:
            raise FleetInputError(f"log file {p} does not exist")
    return out


def replay_one(path: str | Path, opts: ReplayOptions = ReplayOptions()) -> LogResult:
    """Replay one log and classify the outcome; never raises (a failure is the result)."""
    t0, c0 = time.perf_counter(), time.process_time()
    res = _replay_one(str(path), opts)
    res.wall_s = time.perf_counter() - t0
    res.cpu_s = time.process_time() - c0
    res.pid = os.getpid()
    if "distributed" in sys.modules:  # on a Dask worker: say which (in process nothing imports Dask)
        try:
            res.worker = sys.modules["distributed"].get_worker().address
        except (AttributeError, ValueError):
            pass
    return res


def _replay_one(path: str, opts: ReplayOptions) -> LogResult:
    from auscultate.logs.codec import CodecError
    from auscultate.logs.mcap_log import LogError
    from auscultate.replay.replayer import ReplayError, replay_log
    from auscultate.statemachine.config import ConfigError

    try:
        rep = replay_log(Path(path), config=Path(opts.config) if opts.config else None, overrides=list(opts.overrides),
                         stop_at_first=not opts.all_divergences, tolerance=opts.tolerance, cache=_cache(opts.cache))
    except (LogError, ReplayError, CodecError, ConfigError, OSError) as e:
        return LogResult(path, "unreadable", detail=_one_line(e))
    except Exception as e:  # noqa: BLE001 - the exam code raised on this log: its result, the others go on
        return LogResult(path, "failed", detail=f"the replay raised {type(e).__name__}: {_one_line(e)}")
    d = rep.to_dict()
    res = LogResult(path, "", compared=rep.compared, logged_decisions=rep.logged_decisions, rounded=rep.rounded,
                    max_rel_diff=rep.max_rel_diff, sim_time_s=rep.sim_time_s, divergences=d["divergences"],
                    first_divergence=d["divergences"][0] if d["divergences"] else None, log_note=rep.log_note)
    if rep.identical and rep.cut_at:
        # a log cut short (or damaged): the same decisions as far as it goes
        res.status = "unreadable"
        res.detail = f"{rep.log_note}; the replay is the same for its {rep.compared} decisions (up to seq {rep.cut_at})"
        return res
    if rep.identical:
        res.status = "identical" if rep.rounded == 0 else "within_tolerance"
        if rep.rounded:
            res.detail = f"{rep.rounded} equal to within {rep.tolerance:g} (largest difference {rep.max_rel_diff:.1e})"
        return res
    first = rep.divergences[0]
    if rep.log_note and _ends_with_the_log(first):
        # a log cut short: the same decisions as far as it goes, then it simply ends
        res.status = "unreadable"
        res.detail = f"{rep.log_note}; the replay is the same for its {rep.compared} decisions"
        return res
    res.status = "diverged"
    res.detail = f"after {rep.compared} of {rep.logged_decisions} decisions, at seq {first.seq} ({first.type})"
    return res


_CACHES: dict[str, Any] = {}


def _cache(folder: str | None) -> Any:
    """The process's :class:`DerivationCache` on ``folder`` (one per folder: its memory is kept between tasks)."""
    if folder is None:
        return None
    if folder not in _CACHES:
        from auscultate.replay.memo import DerivationCache

        _CACHES[folder] = DerivationCache(folder)
    return _CACHES[folder]


def _ends_with_the_log(d: Any) -> bool:
    return d.type == "auscultate.replay.stopped" or d.logged == "(log ends)" or d.new == "(re-run ends)"


def _one_line(e: object) -> str:
    return " ".join(str(e).split())


def lost_result(path: str | Path, error: BaseException) -> LogResult:
    """The result of a log whose task never came back (its worker died too often, the cluster went away)."""
    name = type(error).__name__
    if name == "KilledWorker":
        why = "every worker that ran it died (the scheduler gave up after its retries)"
    else:
        why = f"{name}: {_one_line(error)}"
    return LogResult(str(path), "failed", detail=f"the task was lost: {why}")


def counts(results: Iterable[LogResult]) -> dict[str, int]:
    c = dict.fromkeys(STATUSES, 0)
    for r in results:
        c[r.status] = c.get(r.status, 0) + 1
    return c


def run(paths: Sequence[Path], opts: ReplayOptions, client: Any = None,
        task: Callable[[str, ReplayOptions], LogResult] = replay_one) -> Iterable[LogResult]:
    """Replay every log (``task``, one per log); yields one result per log as it finishes (in order when
    ``client`` is None). A task that never comes back (its worker died too often) is a ``failed`` result."""
    from auscultate.replay.cluster import map_unordered

    items = [str(p) for p in paths]
    if client is not None:
        # largest logs first (the longest exams, as a rule): the last task to finish is then a short
        # one, so the workers run out of work at nearly the same time (results come as they finish)
        items.sort(key=_size, reverse=True)
    for i, res, err in map_unordered(task, items, client, opts, key_prefix="replay"):
        yield res if err is None else lost_result(items[i], err)


def _size(path: str) -> int:
    try:
        return os.stat(path).st_size
    except OSError:
        return 0


def progress_line(done: int, total: int, c: dict[str, int], last: LogResult) -> str:
    parts = ", ".join(f"{LABELS[s]} {c[s]}" for s in STATUSES if c[s] or s in ("identical", "diverged", "unreadable"))
    return f"[{done}/{total}] {parts}; {last.log}: {LABELS[last.status]} ({last.wall_s:.1f} s)"
