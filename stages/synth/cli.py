"""`pipeline synth`: generate a SynthHDD release (thin wrapper over stages.synth.generate);
`pipeline synth-counterfactual`: render one window of it without an object
(stages/synth/counterfactual_video.py)."""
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


WINDOW_SECONDS = 19 / 3.0  # a model window: T = 20 frames sampled at 3 fps (schemas/labels.py)


@click.command("synth-counterfactual")
@click.option("--release", required=True, type=click.Path(file_okay=False, exists=True), help="SynthHDD release")
@click.option("--session", "session_id", required=True, help="session id, e.g. 201706010900")
@click.option("--frame", "end_frame", required=True, type=int, help="last source frame of the window")
@click.option("--object", "instance_id", required=True, type=int, help="instance id of the object to take out")
@click.option("--seconds", default=WINDOW_SECONDS, show_default=True, type=float,
              help="window length before --frame (default: one model window)")
@click.option("--kind", "kinds", multiple=True, type=click.Choice(["removed", "resimulated"]),
              help="counterfactuals to render (default: both)")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="output folder")
def counterfactual_command(release, session_id, end_frame, instance_id, seconds, kinds, out):
    """Render a window of a SynthHDD session as filmed and without one object.

    Writes factual.mp4 and, per kind, <kind>.mp4 (removed: the same camera path, the object
    not drawn; resimulated: the ego re-simulated without it from the window's first frame),
    plus counterfactual.json with the frames and the re-simulated ego's true response.
    """
    import os

    from schemas import synth as SY
    from stages.synth import counterfactual_video as CV
    from stages.synth.session import encode_video

    try:
        world = CV.release_world(release, session_id)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    if not 0 <= end_frame < world.n_frames:
        raise click.UsageError(f"session {session_id}: --frame {end_frame} outside 0..{world.n_frames - 1}")
    start = max(end_frame - int(round(seconds * world.camera.fps)), 0)
    frames = list(range(start, end_frame + 1))
    present = world.agents[(world.agents[SY.COL_INSTANCE_ID] == instance_id)
                           & world.agents[SY.COL_FRAME].between(start, end_frame)]
    if not len(present):
        raise click.UsageError(f"session {session_id}: object {instance_id} is not in frames {start}..{end_frame}")
    os.makedirs(out, exist_ok=True)
    size = (world.camera.width, world.camera.height)
    record = {"session_id": session_id, "frames": [start, end_frame], "instance_id": instance_id,
              "class": str(present[SY.COL_CLASS].iloc[0]), "fps": world.camera.fps, "videos": {}}
    scenes = {"factual": (world.scene(), None)}
    for kind in kinds or SY.CF_VIDEO_KINDS:
        scenes[kind] = CV.counterfactual_scene(world, kind, instance_id, start, end_frame)
    for name, (scene, response) in scenes.items():
        path = os.path.join(out, f"{name}.mp4")
        encode_video(CV.render_frames(world, scene, frames), path, world.camera.fps, size)
        record["videos"][name] = {"path": path, **({"response": response} if response else {})}
    with open(os.path.join(out, "counterfactual.json"), "w") as fh:
        json.dump(record, fh, indent=1, sort_keys=True)
    click.echo(json.dumps(record, sort_keys=True))


COMMANDS = [synth_command, counterfactual_command]
