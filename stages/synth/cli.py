"""`pipeline synth`: generate a SynthHDD release (thin wrapper over stages.synth.generate)."""
from __future__ import annotations

import json

import click


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = value.lower().split("x")
        return int(w), int(h)
    except ValueError as exc:
        raise click.BadParameter(f"expected WxH like 640x360, got {value!r}") from exc


@click.command("synth")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="release directory")
@click.option("--sessions", default=24, show_default=True, type=int)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--size", default="1280x720", show_default=True, help="WxH source pixels")
@click.option("--fps", default=30.0, show_default=True, type=float)
@click.option("--duration", default=60.0, show_default=True, type=float, help="seconds per session")
@click.option("--test-fraction", default=0.3, show_default=True, type=float, help="share of test sessions")
@click.option("--val-fraction", default=0.1, show_default=True, type=float,
              help="share of validation sessions (taken from the non-test ones)")
@click.option("--recipe", default="v1", show_default=True, type=click.Choice(["v1", "v2"]),
              help="v1: HDD-like; v2: plus bystanders nearer than the cause of a stop")
@click.option("--workers", default=0, show_default=True, type=int, help="processes (0 = auto)")
@click.option("--stats", is_flag=True, help="print the Table-1 style statistics")
def synth_command(out, sessions, seed, size, fps, duration, test_fraction, val_fraction, recipe, workers, stats):
    """Generate a SynthHDD release in the HDD layout."""
    from stages.synth import SynthParams, generate
    from stages.synth.stats import format_table, table1

    try:
        params = SynthParams(sessions=sessions, seed=seed, size=_size(size), fps=fps, duration=duration,
                             test_fraction=test_fraction, val_fraction=val_fraction, recipe=recipe,
                             workers=workers)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    summary = generate(out, params)
    click.echo(json.dumps({k: v for k, v in summary.items() if k != "params"}, sort_keys=True))
    if stats:
        click.echo(format_table(table1(out)))


COMMANDS = [synth_command]
