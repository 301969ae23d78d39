"""Reading a run of any length a chunk at a time (issue 25): logs in parts read as fixed
chunks, parts rolled at exactly their size, percentiles in bounded memory, plots thinned
from disk as from memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.bounded import Quantiles
from deploy.analysis.report import thin_for_plots, thin_log
from deploy.run.log_writer import ParquetSink
from deploy.run.parts import LogSource, iter_log, log_files, log_rows, read_log, write_log
from deploy.run.tables import RunTableError


def _table(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "t": np.arange(n) * 1e-3,
        "x": rng.normal(size=n),
        "phase": rng.integers(0, 4, size=n).astype(np.float64),
    }


def _written_in_row_groups(path: Path, table: dict, group: int, part_rows: int | None) -> None:
    sink = ParquetSink(path, part_rows)
    for a in range(0, len(table["t"]), group):
        sink.write({c: v[a : a + group] for c, v in table.items()})
    sink.close({c: v[:0] for c, v in table.items()})


def test_a_sink_rolls_its_parts_at_exactly_their_rows(tmp_path: Path) -> None:
    table = _table(4321)
    _written_in_row_groups(tmp_path / "m.parquet", table, group=300, part_rows=1000)
    files = log_files(tmp_path, "m.parquet")
    assert [log_rows(tmp_path, f.name) for f in files] == [1000, 1000, 1000, 1000, 321]
    got = read_log(tmp_path, "m.parquet")
    assert all(np.array_equal(got[c], table[c]) for c in table)


@pytest.mark.parametrize("rows", [1, 7, 128, 999, 1000, 1001, 5000])
def test_a_log_in_parts_reads_in_chunks_of_exactly_the_rows_asked(
    tmp_path: Path, rows: int
) -> None:
    table = _table(3000, seed=1)
    write_log(tmp_path / "m.parquet", table, part_rows=1000)  # three parts
    _written_in_row_groups(tmp_path / "s.parquet", table, group=333, part_rows=None)
    for name in ("m.parquet", "s.parquet"):
        chunks = list(iter_log(tmp_path, name, rows))
        sizes = [len(c["t"]) for c in chunks]
        assert sizes[:-1] == [rows] * (len(sizes) - 1) and 0 < sizes[-1] <= rows
        for c in table:
            assert np.array_equal(np.concatenate([k[c] for k in chunks]), table[c])
        only_x = next(iter_log(tmp_path, name, rows, columns=["x"]))
        assert list(only_x) == ["x"]


def test_a_missing_log_or_column_is_named(tmp_path: Path) -> None:
    write_log(tmp_path / "m.parquet", _table(10), part_rows=4)
    with pytest.raises(RunTableError, match="x_s"):
        next(iter_log(tmp_path, "m.parquet", required=["t", "x_s"]))
    with pytest.raises(RunTableError, match="slave.parquet"):
        next(iter_log(tmp_path, "slave.parquet"))


def test_a_held_table_and_the_same_log_on_disk_read_the_same(tmp_path: Path) -> None:
    table = _table(2500, seed=2)
    write_log(tmp_path / "m.parquet", table, part_rows=700)
    held, disk = LogSource.of(table), LogSource(directory=tmp_path, name="m.parquet")
    assert held.rows == disk.rows == 2500 and held.columns() == disk.columns()
    for a, b in zip(held.chunks(600), disk.chunks(600), strict=True):
        assert all(np.array_equal(a[c], b[c]) for c in table)
    # Thinned for plots from disk, a chunk at a time: the rows of the whole table thinned.
    thin_disk = thin_log(disk, rows=300, chunk_rows=250)  # k = 9: chunks not on its stride
    thin_held = thin_for_plots(table, rows=300)
    assert all(np.array_equal(thin_disk[c], thin_held[c]) for c in table)
    assert len(thin_disk["t"]) <= 300


def test_quantiles_are_exact_up_to_their_cap_then_within_the_histogram() -> None:
    rng = np.random.default_rng(3)
    values = rng.lognormal(mean=0.0, sigma=0.5, size=30_000)
    q = Quantiles(cap=30_000)
    for a in range(0, values.size, 4096):
        q.add(values[a : a + 4096])
    q.add(np.array([np.nan, np.inf]))  # never counted
    assert q.exact and q.n == values.size
    for p in (0, 50, 99, 100):
        assert q.percentile(p) == np.percentile(values, p)
    q.add(values[:1])  # one past the cap: the values are let go
    both = np.concatenate([values, values[:1]])
    assert not q.exact
    for p in (50, 99):
        assert q.percentile(p) == pytest.approx(np.percentile(both, p), rel=0.003)
    assert (q.min, q.max) == (both.min(), both.max())
    assert Quantiles().percentile(50) is None and Quantiles().max is None


def test_a_corrupt_part_is_named_not_a_traceback(tmp_path: Path) -> None:
    write_log(tmp_path / "m.parquet", _table(3000), part_rows=1000)
    second = log_files(tmp_path, "m.parquet")[1]
    data = second.read_bytes()
    second.write_bytes(data[: len(data) // 2] + bytes(len(data) - len(data) // 2))
    with pytest.raises(RunTableError, match=second.name):
        for _ in iter_log(tmp_path, "m.parquet", rows=500):
            pass
