"""`pipeline export risk-scores --to DIR|s3://...`: the analysts' hand-off.

Every current `score` artifact's risk_scores table (schemas/scores.py) as one
Parquet dataset, hive-partitioned by session (``session=<id>/part-0.parquet``),
with a data dictionary twice over: each column's description in its Parquet
field metadata (``description``), and a _README.md listing the columns, what was
exported and how to read it.  examples/ holds a DuckDB and a polars script that
read such an export.

An export never writes over data it did not write: a destination that is not
empty must hold an earlier export (the first line of its _README.md) and ``overwrite``
must be given.  The new export is then written beside it first and replaces it only once
complete, so a failed export leaves the earlier one as it was.
"""
from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from typing import Any, Mapping

import click
import fsspec
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs

from pipeline.api import Project
from pipeline.errors import PipelineError
from schemas import scores as SC
from schemas import scores_dictionary as SD

README_NAME = "_README.md"  # "_": readers of the directory (pyarrow, Spark) skip it as they skip _SUCCESS
README_TITLE = "# DROID risk scores (export)"  # the first line marks a directory as an export
SCHEMA_META_EXPORT = b"droid_export"


@dataclass(frozen=True)
class ExportSummary:
    destination: str
    rows: int
    clips: int
    sessions: int
    methods: tuple[str, ...]
    model_fingerprints: tuple[str, ...]


def described_schema(schema: pa.Schema) -> pa.Schema:
    """`schema` with each risk-scores column's description in its field metadata."""
    fields = []
    for f in schema:
        description = SD.RISK_SCORES_DESCRIPTIONS.get(f.name)
        metadata = dict(f.metadata or {})
        if description is not None:
            metadata[SD.FIELD_DESCRIPTION] = description.encode()
        fields.append(f.with_metadata(metadata))
    return pa.schema(fields, metadata=schema.metadata)


def collect_risk_scores(readers: Mapping[str, Any]) -> tuple[pa.Table, dict[str, str]]:
    """The risk_scores of score artifacts (clip -> reader), concatenated in clip order, and clip ->
    score fingerprint.  An artifact written under another schema version is an error naming the clip."""
    if not readers:
        raise PipelineError("no current `score` artifacts to export: run `pipeline run --until score` first")
    tables, fingerprints = [], {}
    for clip_id in sorted(readers):
        reader = readers[clip_id]
        table = reader.table(SC.RISK_SCORES_TABLE)
        version = (table.schema.metadata or {}).get(SC.META_SCHEMA_VERSION, b"").decode()
        if version != SC.SCHEMA_VERSION:
            raise PipelineError(f"score/{clip_id}: risk_scores has schema version {version or 'none'}, "
                                f"this code exports version {SC.SCHEMA_VERSION}; rerun `pipeline run --until score`")
        tables.append(table.select(list(SC.RISK_SCORES_COLUMNS)).replace_schema_metadata(None))
        fingerprints[clip_id] = reader.fingerprint
    return pa.concat_tables(tables), fingerprints


def _destination(dest: str, storage_options: Mapping[str, Any] | None) -> tuple[fsspec.AbstractFileSystem, str]:
    fs, path = fsspec.core.url_to_fs(dest, **dict(storage_options or {}))
    return fs, path.rstrip("/")


def _prepare(fs: fsspec.AbstractFileSystem, path: str, dest: str, overwrite: bool) -> bool:
    """Check the destination; True when it holds an earlier export that the new one will replace."""
    if not fs.exists(path):
        fs.makedirs(path, exist_ok=True)
        return False
    if not fs.isdir(path):
        raise PipelineError(f"{dest}: exists and is not a directory")
    if not fs.ls(path):
        return False
    readme = f"{path}/{README_NAME}"
    is_export = fs.exists(readme) and fs.cat_file(readme).decode(errors="replace").startswith(README_TITLE)
    if not is_export:
        raise PipelineError(f"{dest}: not empty and not an earlier export (no {README_NAME} written by this "
                            "command); choose an empty or new destination")
    if not overwrite:
        raise PipelineError(f"{dest}: holds an earlier export; pass --overwrite to replace it")
    return True


def readme_text(schema: pa.Schema, summary: ExportSummary, store_url: str,
                fingerprints: Mapping[str, str]) -> str:
    lines = [README_TITLE, "",
             f"{summary.rows} rows from {summary.clips} clips in {summary.sessions} sessions, exported from the "
             f"store `{store_url}` by `pipeline export risk-scores`.",
             "",
             "One row per (window, object present in the window, method). The dataset is partitioned by "
             "session (`session=<id>/part-0.parquet`, hive style); the column descriptions below are also "
             "in each Parquet field's metadata under `description`.",
             "",
             "Read it with DuckDB: `SELECT * FROM read_parquet('<dir>/**/*.parquet', hive_partitioning = true)`; "
             "with polars: `pl.scan_parquet('<dir>/**/*.parquet', hive_partitioning=True)`; with pyarrow: "
             "`pyarrow.dataset.dataset('<dir>', partitioning='hive')`.",
             "",
             f"Methods: {', '.join(summary.methods)}.",
             f"Driver models (train fingerprints): {', '.join(summary.model_fingerprints) or 'none'}.",
             f"Risk-scores schema version: {SC.SCHEMA_VERSION}.",
             "",
             "| column | type | description |", "|---|---|---|"]
    for f in schema:
        description = (f.metadata or {}).get(SD.FIELD_DESCRIPTION, b"").decode()
        lines.append(f"| `{f.name}` | {f.type} | {description} |")
    lines += ["", "Score artifacts exported (clip: fingerprint):", ""]
    lines += [f"- `{clip}`: `{fp}`" for clip, fp in sorted(fingerprints.items())]
    return "\n".join(lines) + "\n"


def export_risk_scores(project: Project, dest: str, *, storage_options: Mapping[str, Any] | None = None,
                       overwrite: bool = False) -> ExportSummary:
    """Write the project's current risk scores to `dest` (a path or an fsspec URL); see the module note."""
    table, fingerprints = collect_risk_scores(project.readers("score"))
    return write_export(table, fingerprints, dest, store_url=project.store.url, storage_options=storage_options,
                        overwrite=overwrite)


def write_export(table: pa.Table, fingerprints: Mapping[str, str], dest: str, *, store_url: str,
                 storage_options: Mapping[str, Any] | None = None, overwrite: bool = False) -> ExportSummary:
    """Write a risk_scores table (RISK_SCORES_COLUMNS) as the partitioned, described dataset."""
    missing = [c for c in SC.RISK_SCORES_COLUMNS if c not in table.column_names]
    if missing:
        raise PipelineError(f"risk scores to export lack the columns {', '.join(missing)}")
    schema = described_schema(table.select(list(SC.RISK_SCORES_COLUMNS)).schema)
    table = table.select(list(SC.RISK_SCORES_COLUMNS)).cast(schema)
    methods = tuple(sorted(set(table.column(SC.COL_METHOD).to_pylist())))
    models = tuple(sorted(set(table.column(SC.COL_MODEL_FINGERPRINT).to_pylist())))
    sessions = set(table.column(SC.COL_SESSION).to_pylist())
    summary = ExportSummary(destination=dest, rows=table.num_rows, clips=len(fingerprints),
                            sessions=len(sessions), methods=methods, model_fingerprints=models)
    readme = readme_text(schema, summary, store_url, fingerprints)
    fs, path = _destination(dest, storage_options)
    if not _prepare(fs, path, dest, overwrite):
        _write_dataset(fs, path, table, readme, store_url, fingerprints)
        return summary
    incoming = f"{path}.incoming-{uuid.uuid4().hex[:8]}"  # beside the earlier export, on the same filesystem
    try:
        _write_dataset(fs, incoming, table, readme, store_url, fingerprints)
    except BaseException:
        if fs.exists(incoming):
            fs.rm(incoming, recursive=True)
        raise
    fs.rm(path, recursive=True)
    # file by file (a recursive move on object stores trips over their pseudo-directories), the
    # _README.md last so that an interrupted move is never taken for a complete export
    files = sorted(fs.find(incoming), key=lambda f: f.endswith(f"/{README_NAME}"))
    for file in files:
        target = path + file[len(incoming):]
        fs.makedirs(target.rsplit("/", 1)[0], exist_ok=True)
        fs.mv(file, target)
    if fs.exists(incoming):
        fs.rm(incoming, recursive=True)
    return summary


def _write_dataset(fs: fsspec.AbstractFileSystem, path: str, table: pa.Table, readme: str, store_url: str,
                   fingerprints: Mapping[str, str]) -> None:
    """The partitioned dataset, then its _README.md."""
    export_meta = {"store": store_url, "schema_version": SC.SCHEMA_VERSION, "score": dict(fingerprints)}
    table = table.replace_schema_metadata({SCHEMA_META_EXPORT: json.dumps(export_meta, sort_keys=True).encode()})
    partitioning = ds.partitioning(pa.schema([table.schema.field(SC.COL_SESSION)]), flavor="hive")
    ds.write_dataset(table, path, filesystem=pafs.PyFileSystem(pafs.FSSpecHandler(fs)), format="parquet",
                     partitioning=partitioning, basename_template="part-{i}.parquet",
                     existing_data_behavior="overwrite_or_ignore")
    # written last: a destination without it is an interrupted export, which the next one may not replace
    with fs.open(f"{path}/{README_NAME}", "w") as f:
        f.write(readme)


@click.group("export")
def export_group() -> None:
    """Hand results to analysts."""


@export_group.command("risk-scores")
@click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
              type=click.Path(dir_okay=False), help="Data catalog (YAML).")
@click.option("--to", "dest", required=True, help="Destination directory or fsspec URL (s3://bucket/prefix).")
@click.option("--storage-option", "options", multiple=True, metavar="KEY=VALUE",
              help="fsspec option for the destination, e.g. endpoint_url=http://... (repeatable).")
@click.option("--overwrite", is_flag=True, help="Replace an earlier export at the destination.")
def export_risk_scores_command(catalog_path: str, dest: str, options: tuple[str, ...], overwrite: bool) -> None:
    """Every current risk score as one Parquet dataset partitioned by session, with a data dictionary."""
    storage = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise PipelineError(f"--storage-option {option!r}: expected KEY=VALUE")
        storage[key] = value
    summary = export_risk_scores(Project.load(catalog_path), dest, storage_options=storage, overwrite=overwrite)
    click.echo(f"exported {summary.rows} risk-score rows ({summary.clips} clips, {summary.sessions} sessions, "
               f"{len(summary.methods)} methods) to {dest}; data dictionary: {dest.rstrip('/')}/{README_NAME}")


COMMANDS = [export_group]
