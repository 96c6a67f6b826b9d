"""`pipeline export risk-scores`: a hive-partitioned Parquet dataset with its data dictionary,
on a local directory and on a moto S3 server; never over data it did not write."""
from __future__ import annotations

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from pipeline.errors import PipelineError
from pipeline.store import Store
from schemas import scores as SC
from schemas import scores_dictionary as SD
from stages.report import export as export_module
from stages.report.export import README_NAME, README_TITLE, collect_risk_scores, write_export


def risk_table(rows_per_clip: dict[tuple[str, str], int]) -> pa.Table:
    """A risk_scores table: `n` rows for each (session, clip)."""
    columns: dict[str, list] = {name: [] for name in SC.RISK_SCORES_COLUMNS}
    for (session, clip_id), n in rows_per_clip.items():
        for i in range(n):
            row = {name: None for name in SC.RISK_SCORES_COLUMNS}
            row.update({SC.COL_SESSION: session, SC.COL_CLIP_ID: clip_id, SC.COL_WINDOW_END_FRAME: 30 * i,
                        SC.COL_TIMESTAMP_MS: 100 * i, SC.COL_TRACK_ID: i, SC.COL_CLASS: "car",
                        "x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0, SC.COL_GO_BASELINE: 0.25,
                        SC.COL_GO_REMOVED: 0.5, SC.COL_RISK_SCORE: 0.5, SC.COL_DELTA: 0.25, SC.COL_RANK: 1,
                        SC.COL_METHOD: SC.METHOD_CAUSATION if i % 2 == 0 else SC.METHOD_NEAREST,
                        SC.COL_MODEL_FINGERPRINT: "m0", SC.COL_CODE_VERSION: "v", SC.COL_SPLIT: "test1",
                        SC.COL_TEST2: True, SC.COL_CANDIDATE: True, SC.COL_FRAGMENTS: 1})
            for name, value in row.items():
                columns[name].append(value)
    return pa.table(columns, schema=SC.risk_scores_schema())


def test_every_risk_scores_column_has_one_description():
    assert list(SD.RISK_SCORES_DESCRIPTIONS) == list(SC.RISK_SCORES_COLUMNS)
    assert all(text.strip() for text in SD.RISK_SCORES_DESCRIPTIONS.values())


def read_back(path) -> pa.Table:
    return ds.dataset(str(path), format="parquet", partitioning="hive").to_table()


def test_local_export_is_partitioned_by_session_and_described(tmp_path):
    table = risk_table({("s1", "s1_a"): 3, ("s1", "s1_b"): 2, ("s2", "s2_a"): 4})
    dest = tmp_path / "export"
    summary = write_export(table, {"s1_a": "f1", "s1_b": "f2", "s2_a": "f3"}, str(dest), store_url="/store")
    assert (summary.rows, summary.clips, summary.sessions) == (9, 3, 2)
    assert summary.methods == (SC.METHOD_CAUSATION, SC.METHOD_NEAREST)
    assert sorted(p.name for p in dest.iterdir()) == [README_NAME, "session=s1", "session=s2"]
    part = dest / "session=s2" / "part-0.parquet"
    assert pq.read_table(part).num_rows == 4
    # every column of a part file carries its description; the session is the partition key
    schema = pq.read_schema(part)
    assert SC.COL_SESSION not in schema.names
    for field in schema:
        assert field.metadata[SD.FIELD_DESCRIPTION].decode() == SD.RISK_SCORES_DESCRIPTIONS[field.name]
    back = read_back(dest).to_pandas().sort_values([SC.COL_CLIP_ID, SC.COL_WINDOW_END_FRAME])
    assert back[SC.COL_CLIP_ID].tolist() == ["s1_a"] * 3 + ["s1_b"] * 2 + ["s2_a"] * 4
    assert back[SC.COL_SESSION].astype(str).tolist() == ["s1"] * 5 + ["s2"] * 4
    assert back[SC.COL_TRACK_ID].tolist() == [0, 1, 2, 0, 1, 0, 1, 2, 3]
    readme = (dest / README_NAME).read_text()
    assert readme.startswith(README_TITLE) and "9 rows from 3 clips in 2 sessions" in readme
    for name in SC.RISK_SCORES_COLUMNS:
        assert f"| `{name}` |" in readme
    assert "- `s2_a`: `f3`" in readme


def test_an_earlier_export_is_replaced_only_with_overwrite(tmp_path):
    dest = tmp_path / "export"
    write_export(risk_table({("s1", "s1_a"): 3, ("s2", "s2_a"): 1}), {"s1_a": "f", "s2_a": "g"}, str(dest),
                 store_url="/store")
    second = risk_table({("s3", "s3_a"): 2})
    with pytest.raises(PipelineError, match="earlier export; pass --overwrite"):
        write_export(second, {"s3_a": "h"}, str(dest), store_url="/store")
    assert read_back(dest).num_rows == 4  # untouched
    write_export(second, {"s3_a": "h"}, str(dest), store_url="/store", overwrite=True)
    assert sorted(p.name for p in dest.iterdir()) == [README_NAME, "session=s3"]  # no stale partition
    assert read_back(dest).num_rows == 2


def test_a_failed_replacement_leaves_the_earlier_export_as_it_was(tmp_path, monkeypatch):
    dest = tmp_path / "export"
    write_export(risk_table({("s1", "s1_a"): 3}), {"s1_a": "f"}, str(dest), store_url="/store")
    before = {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    real_write = export_module.ds.write_dataset

    def write_then_fail(*args, **kwargs):  # the disk fills up after the data files are written
        real_write(*args, **kwargs)
        raise OSError("No space left on device")

    monkeypatch.setattr(export_module.ds, "write_dataset", write_then_fail)
    with pytest.raises(OSError, match="No space left"):
        write_export(risk_table({("s2", "s2_a"): 2}), {"s2_a": "g"}, str(dest), store_url="/store", overwrite=True)
    assert {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["export"]  # nothing half-written left beside it


def score_readers(tmp_path, tables: dict[str, pa.Table], schema_version: str = SC.SCHEMA_VERSION) -> dict:
    """Committed score artifacts in a real store: clip -> reader."""
    store = Store(str(tmp_path / "store"))
    readers = {}
    for clip_id, table in tables.items():
        writer = store.writer("score", clip_id, f"fp-{clip_id}", schema_version)
        writer.write_table(SC.RISK_SCORES_TABLE, table)
        files, arrays = writer.describe()
        writer.commit({"files": files, "arrays": arrays, "attrs": True})
        readers[clip_id] = store.reader("score", clip_id, f"fp-{clip_id}")
    return readers


def test_artifacts_are_collected_in_clip_order_and_an_old_schema_is_refused(tmp_path):
    readers = score_readers(tmp_path, {"s2_a": risk_table({("s2", "s2_a"): 1}),
                                       "s1_a": risk_table({("s1", "s1_a"): 2})})
    table, fingerprints = collect_risk_scores(readers)
    assert table.column(SC.COL_CLIP_ID).to_pylist() == ["s1_a", "s1_a", "s2_a"]
    assert fingerprints == {"s1_a": "fp-s1_a", "s2_a": "fp-s2_a"}
    readers = score_readers(tmp_path / "old", {"s3_a": risk_table({("s3", "s3_a"): 1})}, schema_version="2")
    with pytest.raises(PipelineError, match=f"score/s3_a: risk_scores has schema version 2, this code exports "
                                            f"version {SC.SCHEMA_VERSION}"):
        collect_risk_scores(readers)
    with pytest.raises(PipelineError, match="no current `score` artifacts to export"):
        collect_risk_scores({})


def test_a_directory_the_export_did_not_write_is_never_touched(tmp_path):
    dest = tmp_path / "analysis"
    dest.mkdir()
    (dest / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(PipelineError, match="analysis: not empty and not an earlier export"):
            write_export(risk_table({("s1", "s1_a"): 1}), {"s1_a": "f"}, str(dest), store_url="/store",
                         overwrite=overwrite)
    assert [p.name for p in dest.iterdir()] == ["notes.txt"] and (dest / "notes.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(PipelineError, match="file: exists and is not a directory"):
        write_export(risk_table({("s1", "s1_a"): 1}), {"s1_a": "f"}, str(tmp_path / "file"), store_url="/store")


def test_missing_columns_are_named(tmp_path):
    table = risk_table({("s1", "s1_a"): 1}).drop_columns([SC.COL_GO_REMOVED, SC.COL_RANK])
    with pytest.raises(PipelineError, match="lack the columns go_removed, rank"):
        write_export(table, {"s1_a": "f"}, str(tmp_path / "export"), store_url="/store")
    assert not (tmp_path / "export").exists()


@pytest.mark.slow
def test_export_to_s3(s3):
    import s3fs

    options = {"endpoint_url": s3}
    write_export(risk_table({("s1", "s1_a"): 2, ("s2", "s2_a"): 3}), {"s1_a": "f", "s2_a": "g"},
                 "s3://droid/exports/run1", store_url="/store", storage_options=options)
    fs = s3fs.S3FileSystem(client_kwargs=options)
    assert sorted(p.rsplit("/", 1)[-1] for p in fs.ls("droid/exports/run1")) == [README_NAME, "session=s1",
                                                                                  "session=s2"]
    dataset = ds.dataset("droid/exports/run1", format="parquet", partitioning="hive",
                         filesystem=pa.fs.PyFileSystem(pa.fs.FSSpecHandler(fs)))
    back = dataset.to_table()
    assert back.num_rows == 5
    assert back.schema.field(SC.COL_GO_REMOVED).metadata[SD.FIELD_DESCRIPTION].decode() == \
        SD.RISK_SCORES_DESCRIPTIONS[SC.COL_GO_REMOVED]
    assert fs.cat_file(f"droid/exports/run1/{README_NAME}").decode().startswith(README_TITLE)
    # replaced with --overwrite: written beside it, then moved into place
    write_export(risk_table({("s3", "s3_a"): 4}), {"s3_a": "h"}, "s3://droid/exports/run1", store_url="/store",
                 storage_options=options, overwrite=True)
    fs.invalidate_cache()
    assert sorted(p.rsplit("/", 1)[-1] for p in fs.ls("droid/exports/run1")) == [README_NAME, "session=s3"]
    assert [p.rsplit("/", 1)[-1] for p in fs.ls("droid/exports")] == ["run1"]
    assert ds.dataset("droid/exports/run1", format="parquet", partitioning="hive",
                      filesystem=pa.fs.PyFileSystem(pa.fs.FSSpecHandler(fs))).to_table().num_rows == 4
    assert "- `s3_a`: `h`" in fs.cat_file(f"droid/exports/run1/{README_NAME}").decode()
