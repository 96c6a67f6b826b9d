"""`pipeline` command line: parse, call the library (pipeline.api), print.

A user error is one short red line and exit code 1; a run with failed tasks
prints a table of them and exits 2.
"""
from __future__ import annotations

import importlib
import json
import sys

import click

from pipeline.api import Project, project_module_name
from pipeline.errors import PipelineError
from pipeline.executor import DONE, FAILED, REUSED, SKIPPED
from pipeline.progress import SUMMARY_HEADER, RunProgress

CATALOG = click.option("--catalog", "catalog_path", default="data_catalog.yaml", show_default=True,
                       type=click.Path(dir_okay=False), help="Data catalog (YAML).")


def load_project(catalog_path: str) -> Project:
    return Project.load(catalog_path)


class PipelineGroup(click.Group):
    """Turns PipelineError into a short message and exit 1."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except PipelineError as exc:
            click.secho(f"error: {exc}", fg="red", err=True)
            sys.exit(1)


@click.group(cls=PipelineGroup)
def cli() -> None:
    """Cached, fingerprinted stages over clips: run what is stale, explain why, on one machine or a cluster."""


def table(rows: list[list], header: list[str]) -> str:
    rows = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


@cli.command()
@CATALOG
@click.option("--until", help="Run this stage and everything it needs.")
@click.option("--from", "from_", help="Run this stage and everything downstream of it.")
@click.option("--only", multiple=True, help="Run only these stages (repeatable).")
@click.option("--clips", help="Glob over clip ids, e.g. '201706*'.")
@click.option("--scheduler", default="local", show_default=True,
              help="sync (in-process), local (LocalCluster sized to the machine) or tcp://HOST:PORT.")
@click.option("--workers", type=int, help="Workers of the local cluster (default: one per core).")
@click.option("--dry-run", is_flag=True, help="Print the plan (from manifests alone) and stop.")
@click.option("--force", multiple=True, help="Rebuild this stage even if fresh (repeatable).")
@click.option("--log-every", type=float, default=30.0, show_default=True,
              help="Without a terminal: print each stage's progress at most every this many seconds.")
def run(catalog_path, until, from_, only, clips, scheduler, workers, dry_run, force, log_every) -> None:
    """Run the stale (stage, clip) tasks."""
    project = load_project(catalog_path)
    if dry_run:
        plan = project.plan(until, from_, only, clips, force)
        click.echo(table([[s, plan.counts()[s], sum(1 for n in plan.fresh if n.stage == s)] for s in plan.stages],
                         ["stage", "to run", "fresh"]))
        for task in plan.tasks[:20]:
            click.echo(f"  {task.key}")
        if len(plan.tasks) > 20:
            click.echo(f"  ... {len(plan.tasks) - 20} more")
        return
    progress: list[RunProgress] = []

    def on_start(plan, dashboard):
        if dashboard:
            click.echo(f"Dask dashboard: {dashboard}")
        if not plan.tasks:
            click.echo(f"Nothing to do: all {len(plan.fresh)} artifacts of {', '.join(plan.stages)} are fresh.")
            return
        progress.append(RunProgress(plan.counts(), sys.stderr, every_s=log_every))

    def on_result(result):
        if progress:
            progress[0].update(result)

    report = project.run(until, from_, only, clips, force, scheduler=scheduler, workers=workers,
                         progress=False, on_result=on_result, on_start=on_start)
    if progress:
        progress[0].close()
        click.echo(table(progress[0].summary(), SUMMARY_HEADER))
    counts = {k: len(report.by_status(k)) for k in (DONE, REUSED, FAILED, SKIPPED)}
    if report.results:
        click.echo(f"Ran {counts[DONE]} task(s), reused {counts[REUSED]}, failed {counts[FAILED]}, "
                   f"skipped {counts[SKIPPED]}; store: {project.store.url}")
    if report.failures:
        rows = [[r["clip_id"], r["stage"], r["status"],
                 f"{r['error']['type']}: {r['error']['message']}"[:160]] for r in report.failures]
        click.echo(table(rows, ["clip", "stage", "status", "error"]), err=True)
        sys.exit(2)


@cli.command()
@CATALOG
@click.option("--clips", help="Glob over clip ids.")
def status(catalog_path, clips) -> None:
    """Per stage: fresh / stale / missing / failed clips (no data is read)."""
    project = load_project(catalog_path)
    counts = project.status(clips)
    click.echo(table([[s, c["fresh"], c["stale"], c["missing"], c["failed"]] for s, c in counts.items()],
                     ["stage", "fresh", "stale", "missing", "failed"]))


@cli.command()
@CATALOG
@click.argument("stage")
@click.argument("clip", required=False)
def explain(catalog_path, stage, clip) -> None:
    """Why STAGE for CLIP is stale (fan-in stages need no CLIP)."""
    for line in load_project(catalog_path).explain(stage, clip):
        click.echo(line)


@cli.command()
@CATALOG
@click.option("--dry-run", is_flag=True, help="List what would be removed.")
def gc(catalog_path, dry_run) -> None:
    """Remove artifacts whose fingerprint is no longer current."""
    garbage = load_project(catalog_path).gc(dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    for stage, clip_id, fp, size in garbage:
        click.echo(f"{verb} {stage}/{clip_id}/{fp[:12]} ({size / 1e6:.1f} MB)")
    click.echo(f"{verb} {len(garbage)} artifact(s), {sum(g[3] for g in garbage) / 1e6:.1f} MB")


@cli.command(name="ls")
@CATALOG
@click.argument("stage")
def ls_command(catalog_path, stage) -> None:
    """List the clips of STAGE with their current fingerprint and state."""
    project = load_project(catalog_path)
    plan = project.plan(only=[stage])
    nodes = plan.nodes  # type: ignore[attr-defined]
    rows = [[c, n.fingerprint[:12], plan.states[(s, c)]] for (s, c), n in sorted(nodes.items()) if s == stage]
    click.echo(table(rows, ["clip", "fingerprint", "state"]))


@cli.command()
@CATALOG
@click.argument("stage")
@click.argument("clip", required=False)
def show(catalog_path, stage, clip) -> None:
    """Where the current artifact of STAGE/CLIP is, and its manifest."""
    project = load_project(catalog_path)
    node = project.current_node(stage, clip)
    path = project.store.full_url(project.store.artifact_dir(stage, node.clip_id, node.fingerprint))
    click.echo(f"artifact: {path}")
    manifest = project.store.manifest(stage, node.clip_id, node.fingerprint)
    if manifest is None:
        click.echo("state: not built (no manifest)")
        return
    click.echo(json.dumps({k: v for k, v in manifest.items() if k != "inputs"}, indent=1, sort_keys=True))


@cli.command()
@click.option("--markdown", is_flag=True, help="Print the reference as Markdown (docs/CATALOG.md).")
def params(markdown) -> None:
    """Every source kind's and stage's catalog keys with types and defaults."""
    from pipeline.catalog import catalog_reference
    module = importlib.import_module(project_module_name())
    text = catalog_reference(module.stages(), module.sources())
    click.echo(text if markdown else text.replace("`", ""))


@cli.command()
@click.option("--format", "fmt", type=click.Choice(["mermaid", "dot"]), default="mermaid", show_default=True,
              help="Mermaid (Markdown viewers draw it) or Graphviz dot.")
@click.option("--update", "update_path", type=click.Path(dir_okay=False, exists=True),
              help="Rewrite the generated Mermaid block of this Markdown file (the README) instead of printing.")
def graph(fmt, update_path) -> None:
    """The stage graph, drawn from the project's stage declarations."""
    from pipeline import graph as G
    stages = importlib.import_module(project_module_name()).stages()
    if update_path is None:
        click.echo(G.FORMATS[fmt](stages), nl=False)
        return
    with open(update_path, encoding="utf-8") as f:
        text = f.read()
    try:
        updated = G.replace_readme_block(text, stages)
    except ValueError as exc:
        raise PipelineError(f"{update_path}: {exc}") from None
    with open(update_path, "w", encoding="utf-8") as f:
        f.write(updated)
    click.echo(f"{update_path}: graph {'unchanged' if updated == text else 'updated'}")


def _add_project_commands() -> None:
    try:
        name = project_module_name()
    except PipelineError:  # no project: the generic commands still say what to set when they load one
        return
    module = importlib.import_module(name)
    for command in getattr(module, "commands", lambda: [])():
        cli.add_command(command)


_add_project_commands()


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
