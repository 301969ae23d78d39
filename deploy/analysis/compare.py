"""``teleop compare``: every scheme on one task over a grid of delay, jitter and loss.

A cell is one scheme on one task (a scenario, :func:`deploy.scenarios.resolve`) with
both links at one one-way delay (``constant``, or ``varying`` with the jitter, order
kept) and one random loss probability, run in lockstep in one process
(:func:`deploy.lockstep.run_lockstep`, ``split=False``) with an early stop on divergence
(:func:`deploy.analysis.comparison.early_stop`); its metrics are
:func:`deploy.analysis.comparison.cell_metrics`. The channel's seed is derived from the
cell's config without its scheme (every scheme sees the same losses and jitter), never
from time: a cell is deterministic. In a cell with jitter, both stations' playout
buffers hold each sample long enough to cover it (``[playout] max_extra_s`` at least the
jitter plus :data:`JITTER_BUFFER_MARGIN_S`), as a deployed pair sizes its jitter buffer:
the schemes then see the jitter as the part of the delay it adds, and each one's
reaction to the raw jitter (none of them is designed for samples that come on no
schedule) is not what the grid compares.

The cells run in parallel, on a local process pool (every core by default,
``--workers``) or on an existing Dask cluster (``--dask ADDRESS``, the ``dask`` extra).
The grid is resumable: each cell's row is cached as ``DIR/cells/<key>.json``, ``key``
the SHA-256 of the cell's full config TOML and the metrics' code version; a rerun
skips the cached cells (a cell that raised is not cached: a rerun tries it again).

Outputs: ``DIR/cells.parquet`` (one row per cell, :func:`columns`), ``DIR/comparison.md``
and ``DIR/figures/<task>/`` (a scenario file's stem for a task given as a path): each
metric against delay, a line per scheme, one panel per jitter x loss, and
``stability.png``, the stability map of scheme against delay x loss, one panel per
jitter. With ``--keep-tables`` each computed cell's station tables go to
``DIR/cells/<key>/master.parquet`` and ``slave.parquet`` (written by the worker: on a
Dask cluster of several machines DIR must be on a shared file system).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ScenarioConfig, from_mapping, replace_path, to_dict, to_toml
from common.errors import ConfigError
from common.schemes import NAMES, check_gains

JITTER_BUFFER_MARGIN_S = 0.001
"""What a jitter cell's playout hold adds beyond the jitter (one period at 1 ms)."""

DEFAULT_DELAYS = (0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0)
DEFAULT_JITTER = (0.0, 0.005)
DEFAULT_LOSS = (0.0, 0.05)
DEFAULT_TASKS = ("paper-td0",)
GRID_KEYS = ("schemes", "delays", "jitter", "loss", "tasks", "duration")
"""The keys of a ``--grid`` TOML file."""


def columns() -> dict[str, str]:
    """The columns of ``cells.parquet`` and their Arrow types."""
    from deploy.analysis.comparison import METRICS, VERDICT_COLUMNS

    return {
        "scheme": "string",
        "gains": "string",
        "tuning": "string",
        "task": "string",
        "delay_s": "float64",
        "jitter_s": "float64",
        "loss": "float64",
        "stable": "bool",
        **dict.fromkeys(METRICS, "float64"),
        **dict.fromkeys(VERDICT_COLUMNS, "string"),
        "wall_s": "float64",
        "duration_s": "float64",
        "simulated_s": "float64",
        "stopped": "bool",
        "unstable_reason": "string",
        "error": "string",
        "seed": "int64",
        "key": "string",
    }


# --------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class Grid:
    """What ``teleop compare`` runs: every combination of these."""

    schemes: tuple[str, ...] = NAMES
    delays: tuple[float, ...] = DEFAULT_DELAYS
    jitter: tuple[float, ...] = DEFAULT_JITTER
    loss: tuple[float, ...] = DEFAULT_LOSS
    tasks: tuple[str, ...] = DEFAULT_TASKS
    duration_s: float | None = None  # None: each task's own

    @property
    def size(self) -> int:
        """Number of cells."""
        return (len(self.schemes) * len(self.delays) * len(self.jitter) * len(self.loss)) * len(
            self.tasks
        )


@dataclass(frozen=True)
class Cell:
    """One run of the grid: its coordinates and its full config."""

    scheme: str
    task: str
    delay_s: float
    jitter_s: float
    loss: float
    config: ScenarioConfig
    toml: str
    key: str
    gains: str = "published"  # or "tuned" (--tune: deploy.analysis.tuning)
    tuning: str = ""  # what the tuned gains changed

    @property
    def label(self) -> str:
        """The scheme as the tables name it: ``pd``, ``pd tuned``."""
        return self.scheme if self.gains == "published" else f"{self.scheme} {self.gains}"


def _listed(value: Any, source: str, key: str) -> list:
    """A comma-separated string, a list or a scalar as a list of items."""
    if isinstance(value, str):
        items = [v.strip() for v in value.split(",")]
        return [v for v in items if v]
    if isinstance(value, list | tuple):
        return list(value)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [value]
    raise ConfigError(source, key, f"expected a list or a comma-separated string, got {value!r}")


def _numbers(value: Any, source: str, key: str) -> tuple[float, ...]:
    out = []
    for item in _listed(value, source, key):
        try:
            if isinstance(item, bool):
                raise ValueError
            number = float(item)
        except (TypeError, ValueError):
            raise ConfigError(source, key, f"not a number: {item!r}") from None
        if not math.isfinite(number):
            raise ConfigError(source, key, f"not finite: {item!r}")
        out.append(number)
    return tuple(dict.fromkeys(out))


def _names(value: Any, source: str, key: str) -> tuple[str, ...]:
    items = _listed(value, source, key)
    if not all(isinstance(v, str) for v in items):
        raise ConfigError(source, key, f"expected names, got {value!r}")
    return tuple(dict.fromkeys(items))


def grid_from(args: argparse.Namespace) -> Grid:
    """The grid of the command line: defaults, then ``--grid`` FILE, then the flags.

    Raises :class:`ConfigError` (exit status 2) on any bad value, before anything runs.
    """
    values: dict[str, tuple[Any, str]] = {}
    if args.grid:
        path = Path(args.grid)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(str(path), "<file>", f"cannot read: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(str(path), "<file>", f"not valid TOML: {exc}") from None
        for key, value in data.items():
            if key not in GRID_KEYS:
                raise ConfigError(str(path), key, f"unknown key (known: {', '.join(GRID_KEYS)})")
            values[key] = (value, str(path))
    for key in GRID_KEYS:
        flag = getattr(args, key, None)
        if flag is not None:
            values[key] = (flag, "<command line>")

    grid = Grid()
    fields: dict[str, Any] = {}
    if "schemes" in values:
        fields["schemes"] = _names(*values["schemes"], "schemes")
    if "tasks" in values:
        fields["tasks"] = _names(*values["tasks"], "tasks")
    for key in ("delays", "jitter", "loss"):
        if key in values:
            fields[key] = _numbers(*values[key], key)
    if "duration" in values:
        duration, source = values["duration"]
        numbers = _numbers(duration, source, "duration")
        if len(numbers) != 1:
            raise ConfigError(source, "duration", f"expected one number, got {duration!r}")
        fields["duration_s"] = numbers[0]
    grid = dataclasses.replace(grid, **fields)
    check_grid(grid, {k: v[1] for k, v in values.items()})
    return grid


def check_grid(grid: Grid, sources: dict[str, str] | None = None) -> None:
    """Refuse a grid that cannot run (:class:`ConfigError`)."""
    sources = sources or {}

    def bad(key: str, problem: str) -> ConfigError:
        return ConfigError(sources.get(key, "<grid>"), key, problem)

    for key in ("schemes", "delays", "jitter", "loss", "tasks"):
        if not getattr(grid, key):
            raise bad(key, "empty")
    for name in grid.schemes:
        if name not in NAMES:
            raise bad("schemes", f"unknown scheme {name!r} (known: {', '.join(NAMES)})")
        try:
            from common import schemes

            schemes.module(name)
        except ModuleNotFoundError as exc:
            raise bad(
                "schemes", f"scheme {name!r} is not available in this checkout ({exc})"
            ) from None
    for value in grid.delays:
        if value < 0:
            raise bad("delays", f"a delay must be >= 0, got {value:g}")
    for value in grid.jitter:
        if value < 0:
            raise bad("jitter", f"a jitter must be >= 0, got {value:g}")
    for value in grid.loss:
        if not 0.0 <= value < 1.0:
            raise bad("loss", f"a loss probability must be in [0, 1), got {value:g}")
    if grid.duration_s is not None and not grid.duration_s > 0:
        raise bad("duration", f"must be > 0, got {grid.duration_s:g}")


def channel_seed(config: ScenarioConfig) -> int:
    """The cell's channel seed: a hash of what shapes its channel -- the task, its length,
    period and seed, the ``[channel]`` table without the seed itself. Every scheme sees the
    same channel whatever its tables, and a key added elsewhere (a device's, a scheme's)
    leaves every cell's channel as it was."""
    data = to_dict(config)
    data["channel"].pop("seed")
    shaping = {k: data[k] for k in ("name", "duration_s", "period_s", "seed", "channel")}
    text = json.dumps(shaping, sort_keys=True)
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16) & 0x7FFFFFFF


def cell_config(
    base: ScenarioConfig,
    scheme: str,
    delay_s: float,
    jitter_s: float,
    loss: float,
    *,
    duration_s: float | None = None,
    unsafe_gains: bool = False,
) -> ScenarioConfig:
    """The task's scenario as one cell of the grid (module docstring)."""
    from deploy.scenarios import with_overrides

    src = "<grid>"
    config = base
    for d in ("m2s", "s2m"):
        prefix = f"channel.{d}"
        config = replace_path(config, f"{prefix}.model", "varying" if jitter_s else "constant", src)
        config = replace_path(config, f"{prefix}.delay_s", float(delay_s), src)
        config = replace_path(config, f"{prefix}.jitter_s", float(jitter_s), src)
        config = replace_path(config, f"{prefix}.reorder", False, src)
        config = replace_path(config, f"{prefix}.loss.model", "random" if loss else "none", src)
        config = replace_path(config, f"{prefix}.loss.probability", float(loss), src)
    if jitter_s:  # the jitter buffer covers the jitter (module docstring)
        extra = max(config.playout.max_extra_s, float(jitter_s) + JITTER_BUFFER_MARGIN_S)
        config = replace_path(config, "playout.max_extra_s", extra, src)
    config = replace_path(config, "channel.seed", channel_seed(config), src)
    return with_overrides(
        config, duration_s=duration_s, scheme=scheme, unsafe_gains=unsafe_gains, source=src
    )


def cell_key(toml_text: str) -> str:
    """The cache key of a cell: its config TOML and the metrics' code version."""
    from deploy.analysis.comparison import metrics_version

    return hashlib.sha256((toml_text + "\n#metrics " + metrics_version()).encode()).hexdigest()


def resolve_task(task: str, duration_s: float | None = None) -> ScenarioConfig:
    """A task's scenario (a shipped name or a path), with the grid's duration if set."""
    from deploy.scenarios import resolve

    base = resolve(task)
    if duration_s is not None:
        base = replace_path(base, "duration_s", duration_s, "--duration")
    return base


def build_cells(grid: Grid, unsafe_gains: bool = False) -> list[Cell]:
    """Every cell of ``grid``, in table order (task, scheme, jitter, loss, delay)."""
    cells = []
    for task in grid.tasks:
        base = resolve_task(task, grid.duration_s)
        for scheme in grid.schemes:
            for jitter in grid.jitter:
                for loss in grid.loss:
                    for delay in grid.delays:
                        config = cell_config(
                            base, scheme, delay, jitter, loss, unsafe_gains=unsafe_gains
                        )
                        text = to_toml(config)
                        cells.append(
                            Cell(scheme, task, delay, jitter, loss, config, text, cell_key(text))
                        )
    return cells


# --------------------------------------------------------------------------- one cell


def _empty_metrics() -> dict[str, Any]:
    from deploy.analysis.comparison import METRICS, VERDICT_COLUMNS

    empty = {**dict.fromkeys(METRICS), **dict.fromkeys(VERDICT_COLUMNS, "")}
    return {**empty, "stable": False, "unstable_reason": "", "ticks": 0}


def run_cell(config_toml: str, tables_dir: str | None = None) -> dict[str, Any]:
    """Run one cell (its config as TOML) and return its metrics; never raises.

    A cell that raises comes back with ``stable`` False and the error's text in
    ``error``. ``tables_dir``: also write its two station tables there (Parquet).
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = _empty_metrics()
    row.update(error="", stopped=False, simulated_s=0.0)
    try:
        from deploy.analysis.comparison import cell_metrics, early_stop
        from deploy.lockstep import run_lockstep

        config = from_mapping(ScenarioConfig, tomllib.loads(config_toml), "<cell>")
        result = run_lockstep(config, split=False, stop=early_stop(config))
        row.update(cell_metrics(result.master, result.slave, config, stopped=result.stopped))
        row.update(stopped=result.stopped, simulated_s=result.cycles * config.period_s)
        if tables_dir is not None:
            from deploy.run.tables import write_table

            folder = Path(tables_dir)
            folder.mkdir(parents=True, exist_ok=True)
            write_table(folder / "master.parquet", result.master)
            write_table(folder / "slave.parquet", result.slave)
    except Exception as exc:  # noqa: BLE001 - a cell never crashes the grid
        row.update(_empty_metrics())
        row["unstable_reason"] = row["verdict"] = "error"
        row["error"] = f"{type(exc).__name__}: {exc}\n" + "".join(
            traceback.format_exception(exc)[-3:]
        )
    row["wall_s"] = time.perf_counter() - t0
    return row


def _row(cell: Cell, result: dict[str, Any]) -> dict[str, Any]:
    """The full ``cells.parquet`` row of ``cell``."""
    row = {
        "scheme": cell.scheme,
        "gains": cell.gains,
        "tuning": cell.tuning,
        "task": cell.task,
        "delay_s": cell.delay_s,
        "jitter_s": cell.jitter_s,
        "loss": cell.loss,
        "duration_s": cell.config.duration_s,
        "seed": cell.config.channel.seed,
        "key": cell.key,
    }
    row.update({k: result.get(k) for k in columns() if k not in row})
    return row


# --------------------------------------------------------------------------- running


class GridProgress:
    """Cells done of the total, elapsed and ETA, on stderr: in place on a terminal, one
    line per 10 % otherwise (logs and CI)."""

    def __init__(self, total: int, stream: Any = sys.stderr) -> None:
        self.total, self.stream = total, stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.perf_counter()
        self._decile = -1

    def __call__(self, done: int) -> None:
        """Report ``done`` cells of the total."""
        share = done / self.total if self.total else 1.0
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (self.total - done) if done else float("nan")
        eta_text = f"{eta:6.0f} s" if math.isfinite(eta) else "     ? s"
        line = (
            f"compare [{'#' * int(30 * share):<30}] {done}/{self.total} cells, "
            f"elapsed {elapsed:6.0f} s, ETA {eta_text}"
        )
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done >= self.total else ""))
            self.stream.flush()
        elif int(share * 10) != self._decile:
            self._decile = int(share * 10)
            self.stream.write(line + "\n")
            self.stream.flush()


def _cached(path: Path, key: str) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if data.get("key") != key or not isinstance(data.get("result"), dict):
        return None
    return data["result"]


def _save(path: Path, cell: Cell, result: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    from deploy.run.tables import json_clean

    tmp.write_text(
        json.dumps(json_clean({"key": cell.key, "config": cell.toml, "result": result}), indent=1)
    )
    os.replace(tmp, path)


def _local_pool(workers: int) -> Any:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # fork is the cheapest start, and safe from a process with no other thread.
    method = "fork" if threading.active_count() == 1 and sys.platform == "linux" else "spawn"
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method))


def _dask_client(address: str) -> Any:
    try:
        import distributed
    except ImportError:
        raise ConfigError(
            "--dask",
            address,
            "needs the optional `distributed` package: pip install -e '.[dask]'",
        ) from None
    return distributed.Client(address, timeout="20s")


def _from_cache(cells: Sequence[Cell], cache: Path) -> dict[str, dict[str, Any]]:
    """The results of the cells that ``cache`` already holds, by key."""
    results: dict[str, dict[str, Any]] = {}
    for cell in cells:
        hit = _cached(cache / f"{cell.key}.json", cell.key)
        if hit is not None:
            results[cell.key] = hit
    return results


def _failed(exc: BaseException) -> dict[str, Any]:
    """The row of a cell whose worker raised ``exc``."""
    result = _empty_metrics()
    result.update(unstable_reason="error", verdict="error", stopped=False)
    result.update(simulated_s=0.0, wall_s=0.0)
    result["error"] = f"{type(exc).__name__}: {exc}"
    return result


Finish = Callable[[Cell, dict[str, Any]], None]
"""What :func:`run_cells` does with each cell's result as it comes."""


def _collect(futures: dict[Any, Cell], as_completed: Callable, finish: Finish) -> None:
    """Each cell's result as its future completes (``as_completed``: the executor's)."""
    for future in as_completed(futures):
        try:
            result = future.result()
        except Exception as exc:  # noqa: BLE001 - a lost or crashed worker, not the grid
            result = _failed(exc)
        finish(futures[future], result)


def _run_on_dask(
    address: str, pending: Sequence[Cell], tables: Callable[[Cell], str | None], finish: Finish
) -> None:
    """The ``pending`` cells on the Dask scheduler at ``address``."""
    import distributed

    client = _dask_client(address)
    try:
        futures = {
            client.submit(run_cell, c.toml, tables(c), key=f"cell-{c.key}", pure=False): c
            for c in pending
        }
        _collect(futures, distributed.as_completed, finish)
    finally:
        client.close()


def _run_here(
    workers: int | None,
    pending: Sequence[Cell],
    tables: Callable[[Cell], str | None],
    finish: Finish,
) -> None:
    """The ``pending`` cells in a pool of ``workers`` processes here (default: a core each)."""
    from concurrent.futures import as_completed

    n = max(1, min(workers or os.cpu_count() or 1, len(pending)))
    with _local_pool(n) as pool:
        futures = {pool.submit(run_cell, c.toml, tables(c)): c for c in pending}
        _collect(futures, as_completed, finish)


def run_cells(
    cells: Sequence[Cell],
    out: Path,
    *,
    workers: int | None = None,
    dask: str | None = None,
    keep_tables: bool = False,
    progress: Callable[[int], None] | None = None,
) -> tuple[list[dict[str, Any]], int]:
    """Run (or read from the cache) every cell; ``(rows in cells' order, cells cached)``."""
    cache = out / "cells"
    cache.mkdir(parents=True, exist_ok=True)
    results = _from_cache(cells, cache)
    n_cached = len(results)
    pending = list({c.key: c for c in cells if c.key not in results}.values())
    done = n_cached
    if progress is not None:
        progress(done)

    def finish(cell: Cell, result: dict[str, Any]) -> None:
        nonlocal done
        results[cell.key] = result
        if not result.get("error"):
            _save(cache / f"{cell.key}.json", cell, result)
        done += 1
        if progress is not None:
            progress(done)

    def tables(cell: Cell) -> str | None:
        return str((cache / cell.key).resolve()) if keep_tables else None

    if pending and dask:
        _run_on_dask(dask, pending, tables, finish)
    elif pending:
        _run_here(workers, pending, tables, finish)
    return [_row(c, results[c.key]) for c in cells], n_cached


# --------------------------------------------------------------------------- outputs


def write_parquet(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """``cells.parquet``: one row per cell, the :func:`columns`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {
        "string": pa.string(),
        "float64": pa.float64(),
        "bool": pa.bool_(),
        "int64": pa.int64(),
    }
    names = columns()
    schema = pa.schema([(name, types[kind]) for name, kind in names.items()])
    data = {name: [row.get(name) for row in rows] for name in names}
    pq.write_table(pa.table(data, schema=schema), path)


_UNITS = {
    "free_rmse_m": ("free-motion tracking RMS", "mm", 1e3),
    "force_rmse_n": ("force tracking RMS in contact", "N", 1.0),
    "free_force_n": ("operator's force in free motion (feel), RMS", "N", 1.0),
    "drift_m": ("drift at rest at the end", "mm", 1e3),
    "peak_force_n": ("peak contact force", "N", 1.0),
    "penetration_m": ("penetration", "mm", 1e3),
    "energy_min_j": ("min terminal energy E(t), from the applied forces", "J", 1.0),
    "energy_min_t_s": ("when the terminal energy is lowest", "s", 1.0),
    "channel_energy_min_j": ("min of the scheme's own channel observer", "J", 1.0),
    "osc_amplitude": ("amplitude of the sustained oscillation (N, or mm for x_err)", "", 1.0),
    "osc_frequency_hz": ("frequency of the sustained oscillation", "Hz", 1.0),
}
MARKS = {
    "stable": "✓",
    "oscillating": "~",
    "diverging": "↑",
    "held": "H",
    "error": "error",
}
"""How a verdict shows in the tables (:mod:`deploy.analysis.stability`)."""


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:g} ms"


def _fmt(value: Any, scale: float) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    v = value * scale
    return "0" if v == 0 else f"{v:.3g}"


def verdict_of(row: dict[str, Any]) -> str:
    """A row's verdict (``error`` for a cell that raised)."""
    if row.get("error"):
        return "error"
    return row.get("verdict") or ("stable" if row["stable"] else "diverging")


def _mark(row: dict[str, Any]) -> str:
    return MARKS[verdict_of(row)]


def _channel(row_or_pair: Any) -> str:
    jitter, loss = row_or_pair
    return f"jitter {_ms(jitter)}, loss {loss * 100:g} %"


def row_label(row: dict[str, Any]) -> str:
    """The scheme as the tables name it: ``pd``, ``pd tuned``."""
    gains = row.get("gains") or "published"
    return row["scheme"] if gains == "published" else f"{row['scheme']} {gains}"


def labels(rows: Sequence[dict[str, Any]], grid: Grid) -> list[str]:
    """Every scheme label of ``rows``, in the grid's order, the tuned after the published."""
    present = {row_label(r) for r in rows}
    ordered = [s for s in grid.schemes] + [f"{s} tuned" for s in grid.schemes]
    return [name for name in ordered if name in present]


def _index(rows: Sequence[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    return {(r["task"], row_label(r), r["jitter_s"], r["loss"], r["delay_s"]): r for r in rows}


def _md_header(grid: Grid, rows: Sequence[dict[str, Any]], wall_s: float, n_cached: int) -> list:
    cell_s = sum(r["wall_s"] or 0.0 for r in rows)
    duration = (
        f"duration {grid.duration_s:g} s." if grid.duration_s is not None else "each task's own."
    )
    return [
        "# Scheme comparison (`teleop compare`)",
        "",
        f"Grid: schemes {', '.join(grid.schemes)}; one-way delay "
        f"{', '.join(_ms(d) for d in grid.delays)} (both directions); jitter "
        f"{', '.join(_ms(j) for j in grid.jitter)}; loss "
        f"{', '.join(f'{p * 100:g} %' for p in grid.loss)}; tasks {', '.join(grid.tasks)}; "
        f"duration: {duration}",
        f"{len(rows)} cells ({n_cached} from the cache); grid wall time {wall_s:.1f} s; "
        f"the cells' own wall time {cell_s:.1f} s in all.",
        "",
        "Verdicts: ✓ stable, ~ oscillating, ↑ diverging, H held by the safety layer; after "
        "a value, the cell's verdict when it is not stable; – no data (e.g. no contact). "
        "Definitions: `deploy/analysis/comparison.py`, `deploy/analysis/stability.py`, "
        "docs/SCHEMES.md.",
        "",
    ]


def _md_table(
    by: dict[tuple, dict[str, Any]],
    task: str,
    names: list[str],
    grid: Grid,
    cell: Callable[[dict[str, Any]], str],
) -> list[str]:
    out = [
        "| scheme | channel | " + " | ".join(_ms(d) for d in grid.delays) + " |",
        "|---|---|" + "---:|" * len(grid.delays),
    ]
    for name in names:
        for jitter in grid.jitter:
            for loss in grid.loss:
                keys = [(task, name, jitter, loss, d) for d in grid.delays]
                cells = ["" if by.get(k) is None else cell(by[k]) for k in keys]
                out.append(f"| {name} | {_channel((jitter, loss))} | " + " | ".join(cells) + " |")
    return out


def _metric_cell(row: dict[str, Any], metric: str, scale: float) -> str:
    if row.get("error"):
        return "error"
    mark = "" if row["stable"] else " " + _mark(row)
    return _fmt(row.get(metric), scale) + mark


def _md_not_stable(rows: Sequence[dict[str, Any]]) -> list[str]:
    bad = [r for r in rows if not r["stable"]]
    if not bad:
        return []
    lines = ["## Cells that are not stable", ""]
    for r in bad:
        why = r["error"].splitlines()[0] if r.get("error") else r["unstable_reason"]
        lines.append(
            f"- {r['task']}, {row_label(r)}, delay {_ms(r['delay_s'])}, "
            f"{_channel((r['jitter_s'], r['loss']))}: {verdict_of(r)}, {why} "
            f"(ran {r['simulated_s'] or 0:g} of {r['duration_s']:g} s)"
        )
    return lines + [""]


def write_markdown(
    path: Path,
    rows: Sequence[dict[str, Any]],
    grid: Grid,
    wall_s: float,
    n_cached: int,
    tuning: Sequence[str] = (),
) -> None:
    """``comparison.md``: per task, per metric, a table of scheme x channel against delay."""
    from deploy.analysis.comparison import METRICS

    lines = _md_header(grid, rows, wall_s, n_cached)
    by, names = _index(rows), labels(rows, grid)
    for task in grid.tasks:
        lines += [f"## Task {task}", "", "### Verdict", ""]
        lines += _md_table(by, task, names, grid, _mark)
        for metric in METRICS:
            text, unit, scale = _UNITS[metric]
            lines += ["", f"### `{metric}`: {text}" + (f" ({unit})" if unit else ""), ""]
            lines += _md_table(
                by, task, names, grid, lambda r, m=metric, k=scale: _metric_cell(r, m, k)
            )
        lines.append("")
    if tuning:
        lines += ["## Tuned gains (`--tune`, deploy/analysis/tuning.py)", ""]
        lines += [f"- {line}" for line in tuning] + [""]
    lines += _md_not_stable(rows)
    path.write_text("\n".join(lines), encoding="utf-8")


def task_label(task: str) -> str:
    """A task's name as a folder name: a scenario file's stem."""
    return Path(task).stem if task.endswith(".toml") or "/" in task else task


VERDICT_COLOURS = {
    "error": "#bbbbbb",
    "diverging": "#d73027",
    "oscillating": "#fdae61",
    "held": "#4575b4",
    "stable": "#1a9850",
}
"""The verdict map's colours (missing cells are grey, as errors)."""


def _metric_figure(plt: Any, by: dict, task: str, names: list[str], grid: Grid, metric: str):
    """One metric against delay, a line per scheme, a panel per jitter x loss."""
    text, unit, scale = _UNITS[metric]
    delays = list(grid.delays)
    positive = [d for d in delays if d > 0]
    fig, axes = plt.subplots(
        len(grid.jitter),
        len(grid.loss),
        figsize=(4.2 * len(grid.loss), 3.2 * len(grid.jitter)),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    for a, jitter in enumerate(grid.jitter):
        for b, loss in enumerate(grid.loss):
            ax = axes[a][b]
            for i, name in enumerate(names):
                rows = [by.get((task, name, jitter, loss, d)) for d in delays]
                pts = [
                    (d, r[metric] * scale, r["stable"])
                    for d, r in zip(delays, rows, strict=True)
                    if r is not None and r.get(metric) is not None and math.isfinite(r[metric])
                ]
                style = "o-" if not name.endswith(" tuned") else "s--"
                ax.plot([p[0] for p in pts], [p[1] for p in pts], style, color=f"C{i}", ms=4)
                ax.lines[-1].set_label(name)
                bad = [(p[0], p[1]) for p in pts if not p[2]]
                if bad:
                    ax.plot(*zip(*bad, strict=True), "x", color="k", ms=8, mew=2)
            ax.set_xscale("symlog", linthresh=min(positive) if positive else 1.0)
            ax.set_xticks(delays)
            ax.set_xticklabels([f"{d * 1e3:g}" for d in delays], fontsize=7)
            ax.set_title(_channel((jitter, loss)), fontsize=9)
            ax.grid(True, alpha=0.3)
            if a == len(grid.jitter) - 1:
                ax.set_xlabel("one-way delay (ms)")
            if b == 0:
                ax.set_ylabel(f"{metric} ({unit})" if unit else metric)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{task}: {text} (x: not stable)", fontsize=10)
    fig.tight_layout()
    return fig


def _verdict_map(plt: Any, by: dict, task: str, names: list[str], grid: Grid):
    """The verdict of every cell: scheme against delay x loss, a panel per jitter."""
    import numpy as np
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    kinds = list(VERDICT_COLOURS)
    cols = [(d, p) for d in grid.delays for p in grid.loss]
    fig, axes = plt.subplots(
        1,
        len(grid.jitter),
        figsize=(0.45 * len(cols) * len(grid.jitter) + 3.5, 0.45 * len(names) + 2.0),
        squeeze=False,
    )
    for a, jitter in enumerate(grid.jitter):
        ax = axes[0][a]
        values = np.zeros((len(names), len(cols)))
        for i, name in enumerate(names):
            for j, (d, p) in enumerate(cols):
                row = by.get((task, name, jitter, p, d))
                values[i, j] = kinds.index("error" if row is None else verdict_of(row))
        cmap = ListedColormap(list(VERDICT_COLOURS.values()))
        ax.imshow(values, cmap=cmap, vmin=0, vmax=len(kinds) - 1, aspect="auto")
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels(names)
        ax.set_xticks(range(len(cols)))
        ax.set_xticklabels([f"{d * 1e3:g} ms\n{p * 100:g} %" for d, p in cols], fontsize=6)
        ax.set_xticks(np.arange(-0.5, len(cols)), minor=True)
        ax.set_yticks(np.arange(-0.5, len(names)), minor=True)
        ax.grid(which="minor", color="w", linewidth=1.5)
        ax.tick_params(which="minor", length=0)
        ax.set_title(f"jitter {_ms(jitter)}", fontsize=9)
        ax.set_xlabel("one-way delay / loss")
    handles = [Patch(color=c, label=k) for k, c in VERDICT_COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=len(kinds), fontsize=7)
    fig.suptitle(f"{task}: verdict of each cell", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return fig


def write_figures(folder: Path, rows: Sequence[dict[str, Any]], grid: Grid) -> list[Path]:
    """Per task: a PNG per metric against delay and the verdict map (module docstring)."""
    import matplotlib

    from deploy.analysis.comparison import METRICS

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    by, names = _index(rows), labels(rows, grid)
    for task in grid.tasks:
        out = folder / task_label(task)
        out.mkdir(parents=True, exist_ok=True)
        figures = {m: _metric_figure(plt, by, task, names, grid, m) for m in METRICS}
        figures["stability"] = _verdict_map(plt, by, task, names, grid)
        for name, fig in figures.items():
            path = out / f"{name}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(path)
    return written


# --------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``teleop compare`` (their defaults: the issue's grid)."""
    p.add_argument(
        "--schemes",
        "--scheme",
        dest="schemes",
        help=f"comma-separated schemes (default: all, {','.join(NAMES)}); --scheme as on sim",
    )
    p.add_argument(
        "--delays",
        help="one-way delays in s, both directions (default: "
        + ",".join(f"{d:g}" for d in DEFAULT_DELAYS)
        + ")",
    )
    p.add_argument(
        "--jitter",
        help="jitter in s (0: a constant delay; else `varying`, order kept) "
        f"(default: {','.join(f'{d:g}' for d in DEFAULT_JITTER)})",
    )
    p.add_argument(
        "--loss",
        help="random loss probabilities in [0, 1) "
        f"(default: {','.join(f'{d:g}' for d in DEFAULT_LOSS)})",
    )
    p.add_argument(
        "--tasks",
        help="comma-separated scenarios whose motion plan is the task (default: paper-td0; "
        "paper-td0,paper-td1 adds the slower plan)",
    )
    p.add_argument(
        "--duration", type=float, help="simulated duration of a cell, s (default: the task's)"
    )
    p.add_argument("--out", required=True, help="output directory (its cells/ is the cache)")
    p.add_argument("--grid", help="TOML file with any of: " + ", ".join(GRID_KEYS))
    p.add_argument("--workers", type=int, help="local worker processes (default: every core)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the cells on this Dask scheduler")
    p.add_argument(
        "--keep-tables",
        action="store_true",
        help="also write each computed cell's station tables under DIR/cells/<key>/",
    )
    p.add_argument(
        "--unsafe-gains",
        action="store_true",
        help="run gains that violate a scheme's own stability condition",
    )
    p.add_argument(
        "--tune",
        action="store_true",
        help="also search each scheme's own gains at each delay (deploy/analysis/tuning.py) "
        "and add a tuned row per scheme",
    )


def trial_cells(grid: Grid, cells: Sequence[Cell]) -> dict[tuple, list[tuple[float, Any]]]:
    """``--tune``'s candidates: per (task, scheme, delay), ``(factor, Cell)`` on the
    nominal channel, or ``(factor, why)`` where refused (:mod:`deploy.analysis.tuning`)."""
    from deploy.analysis import tuning

    nominal = (grid.jitter[0], grid.loss[0])
    trials: dict[tuple, list[tuple[float, Any]]] = {}
    for cell in cells:
        if (cell.jitter_s, cell.loss) != nominal:
            continue
        options = trials.setdefault((cell.task, cell.scheme, cell.delay_s), [])
        for factor, config in tuning.candidates(cell.config):
            if isinstance(config, str):
                options.append((factor, config))
                continue
            text = to_toml(config)
            label = tuning.label(cell.scheme, factor)
            trial = dataclasses.replace(
                cell, config=config, toml=text, key=cell_key(text), gains="trial", tuning=label
            )
            options.append((factor, trial))
    return trials


def tuned_cells(cells: Sequence[Cell], choices: dict[tuple, float]) -> list[Cell]:
    """Every cell again with its scheme's tuned gains at its delay (``gains`` "tuned")."""
    from deploy.analysis import tuning

    out = []
    for cell in cells:
        factor = choices.get((cell.task, cell.scheme, cell.delay_s), 1.0)
        config, label = tuning.apply(cell.config, factor), tuning.label(cell.scheme, factor)
        try:
            check_gains(config, "--tune")
        except ConfigError:  # the channel's jitter asks more of the condition: as published
            config, label = cell.config, "as published (tuned gains refused on this channel)"
        text = to_toml(config)
        out.append(
            dataclasses.replace(
                cell, config=config, toml=text, key=cell_key(text), gains="tuned", tuning=label
            )
        )
    return out


def _tune(grid: Grid, cells: list[Cell], out: Path, run: Callable) -> tuple[list, list, int]:
    """Run ``--tune``'s search and the tuned cells; ``(tuned rows, tuning lines, tuned
    cells from the cache)``; the candidates' rows go to ``DIR/tuning.parquet``."""
    from deploy.analysis import tuning

    trials = trial_cells(grid, cells)
    trial_list = [c for options in trials.values() for _, c in options if isinstance(c, Cell)]
    print(f"teleop compare --tune: {len(trial_list)} candidate cells", file=sys.stderr)
    trial_rows, _ = run(trial_list)
    result = {c.key: r for c, r in zip(trial_list, trial_rows, strict=True)}
    choices = {
        k: tuning.choose([(f, result[c.key]) for f, c in opts if isinstance(c, Cell)])
        for k, opts in trials.items()
    }
    write_parquet(out / "tuning.parquet", trial_rows)
    tuned_rows, tuned_cached = run(tuned_cells(cells, choices))
    return tuned_rows, tuning.describe(choices), tuned_cached


def run(args: argparse.Namespace) -> int:
    """``teleop compare``: check the grid, run it, write the outputs; exit status."""
    t0 = time.perf_counter()
    grid = grid_from(args)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("<command line>", "--workers", f"must be >= 1, got {args.workers}")
    cells = build_cells(grid, unsafe_gains=args.unsafe_gains)
    if args.dask:
        try:
            import distributed  # noqa: F401
        except ImportError:
            _dask_client(args.dask)  # raises the clear error
    out = Path(args.out)
    where = f"Dask {args.dask}" if args.dask else f"{args.workers or os.cpu_count()} workers"
    print(f"teleop compare: {len(cells)} cells on {where}, out {out}", file=sys.stderr)

    def run_some(some: Sequence[Cell]) -> tuple[list[dict[str, Any]], int]:
        return run_cells(
            some,
            out,
            workers=args.workers,
            dask=args.dask,
            keep_tables=args.keep_tables,
            progress=GridProgress(len(some)),
        )

    rows, n_cached = run_some(cells)
    tuning_lines: list[str] = []
    if args.tune:
        tuned_rows, tuning_lines, tuned_cached = _tune(grid, cells, out, run_some)
        rows, n_cached = rows + tuned_rows, n_cached + tuned_cached
    wall_s = time.perf_counter() - t0
    write_parquet(out / "cells.parquet", rows)
    write_markdown(out / "comparison.md", rows, grid, wall_s, n_cached, tuning_lines)
    figures = write_figures(out / "figures", rows, grid)
    _print_summary(rows, n_cached, wall_s, time.perf_counter() - t0 - wall_s, out, figures)
    return 0


def _print_summary(
    rows: Sequence[dict[str, Any]],
    n_cached: int,
    wall_s: float,
    outputs_s: float,
    out: Path,
    figures: Sequence[Path],
) -> None:
    counts = {kind: 0 for kind in MARKS}
    for row in rows:
        counts[verdict_of(row)] += 1
    verdicts = ", ".join(f"{n} {kind}" for kind, n in counts.items() if n)
    print(
        f"teleop compare: {len(rows)} cells ({len(rows) - n_cached} computed, "
        f"{n_cached} cached), {verdicts}; "
        f"grid wall time {wall_s:.1f} s (outputs {outputs_s:.1f} s)"
    )
    print(f"  table    {out / 'comparison.md'}")
    print(f"  cells    {out / 'cells.parquet'}")
    print(f"  figures  {out / 'figures'} ({len(figures)} PNG)")
