"""`segmentation` stage: per-sampled-frame label maps in the canonical label space.

Streams the clip's sampled frames through one backend
(stages/perception/segmentation.py) a window chunk (20 frames) at a time and
writes schemas/segmentation.py's LABEL_MAP with the same chunking, so memory
stays bounded by one chunk whatever the clip length.  The `sim` backend never
reads pixels (it re-renders SynthHDD ground truth for the sampled source
frames); `hf` reads RGB_PERCEPTION.  The frame-streaming helpers here
(:func:`frame_blocks`, :func:`load_truth`, :func:`output_size_for`) are shared
with the `depth` stage, which lists this module in its fingerprinted code.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Stage, StageContext, content_path, execution_knob
from schemas import frames as FR
from schemas import segmentation as SG
from schemas.labelspace import LABELS
from stages.perception import segmentation as seg


@dataclass(frozen=True)
class SegmentationParams:
    output_size: tuple[int, int] | None = None  # [W, H]; None = the frames' perception size
    # sim backend
    boundary_px: float = 1.0  # boundary wobble (px at output size); 0 = exact ground truth
    class_flip_prob: float = 0.02  # per connected region; 0 = no class noise
    seed: int = 0
    # hf backend
    model_dir: str | None = content_path(kind="dir")  # local directory with config.json + weights + preprocessor
    batch_size: int = execution_knob(4, "batch")


def load_truth(ctx: StageContext):
    """SynthHDD ground truth of the clip's session (the `sim` backends' data source)."""
    gt_dir = ctx.clip.meta.ground_truth_dir if ctx.clip.meta else None
    if not gt_dir:
        raise ValueError(
            f"clip {ctx.clip.clip_id} (source {ctx.clip.source!r}): backend `sim` of stage {ctx.stage!r} "
            f"needs SynthHDD ground truth (clip meta 'ground_truth_dir'); pick another backend for real video")
    from stages.synth.truth import SessionTruth  # synth is only needed by sim backends

    return SessionTruth.load(gt_dir)


def frame_blocks(frames_reader, need_rgb: bool):
    """Yield (start, stop, rgb or None, source_frames, sampled_idx) per window chunk."""
    index = frames_reader.table(FR.INDEX_TABLE).to_pandas().sort_values(FR.COL_SAMPLED_IDX)
    source_frames = index[FR.COL_SOURCE_FRAME].to_numpy(np.int64)
    sampled = index[FR.COL_SAMPLED_IDX].to_numpy(np.int64)
    rgb = frames_reader.array(FR.RGB_PERCEPTION) if need_rgb else None
    n = len(index)
    if rgb is not None and rgb.shape[0] != n:
        raise ValueError(f"frames artifact {frames_reader.clip_id}: {FR.RGB_PERCEPTION} has {rgb.shape[0]} "
                         f"frames but {FR.INDEX_TABLE} lists {n}")
    for start in range(0, n, FR.WINDOW_CHUNK):
        stop = min(n, start + FR.WINDOW_CHUNK)
        block = np.asarray(rgb[start:stop]) if rgb is not None else None  # (n, Hp, Wp, 3) uint8
        yield start, stop, block, source_frames[start:stop], sampled[start:stop]


def output_size_for(ctx: StageContext, output_size) -> tuple[tuple[int, int], tuple[int, int]]:
    attrs = ctx.inputs["frames"].attrs()
    perception = tuple(int(x) for x in attrs[FR.ATTR_PERCEPTION_SIZE])
    size = tuple(int(x) for x in output_size) if output_size else perception
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"stage {ctx.stage}: output_size must be [W, H] > 0, got {output_size!r}")
    return size, perception


def make_backend(ctx: StageContext, size: tuple[int, int]):
    p: SegmentationParams = ctx.params
    if ctx.backend in (None, "sim"):
        noise = seg.SimNoise(boundary_px=p.boundary_px, class_flip_prob=p.class_flip_prob, seed=p.seed)
        return seg.SimSegmentation(load_truth(ctx), size, ctx.clip.clip_id, noise)
    if ctx.backend == "hf":
        return seg.HFSegmentation(p.model_dir, size, device=ctx.device, batch_size=p.batch_size)
    raise ValueError(f"stage segmentation: unknown backend {ctx.backend!r}; expected one of {STAGE.backends}")


def run(ctx: StageContext) -> dict:
    size, perception = output_size_for(ctx, ctx.params.output_size)
    backend = make_backend(ctx, size)
    frames = ctx.inputs["frames"]
    n = frames.table(FR.INDEX_TABLE).num_rows
    w, h = size
    out = ctx.out.create_array(SG.LABEL_MAP, shape=(n, h, w), dtype="uint8",
                               chunks=(max(1, min(n, FR.WINDOW_CHUNK)), h, w))
    counts = np.zeros(256, dtype=np.int64)
    for start, stop, rgb, src, idx in frame_blocks(frames, backend.needs_rgb):
        maps = backend.predict(rgb, src, idx)  # (n, H, W) uint8
        out[start:stop] = maps
        counts += np.bincount(maps.ravel(), minlength=256)
    attrs = {SG.ATTR_SIZE: [w, h], SG.ATTR_PERCEPTION_SIZE: list(perception), SG.ATTR_LABELS: list(LABELS),
             SG.ATTR_BACKEND: ctx.backend or "sim"}
    if isinstance(backend, seg.HFSegmentation):
        attrs[SG.ATTR_UNKNOWN_CLASSES] = backend.unknown_classes
        attrs[SG.ATTR_MODEL] = backend.model_name
        if backend.unknown_classes:
            ctx.log.warning("segmentation model classes mapped to background: %s", backend.unknown_classes)
    ctx.out.set_attrs(**attrs)
    total = max(1, int(counts.sum()))
    return {
        "frames": n,
        "size": [w, h],
        "label_fractions": {LABELS[i]: round(int(c) / total, 5) for i, c in enumerate(counts[: len(LABELS)]) if c},
        "unknown_classes": attrs.get(SG.ATTR_UNKNOWN_CLASSES, []),
    }


STAGE = Stage(
    name="segmentation",
    run=run,
    version="1",
    inputs=("frames",),
    params=SegmentationParams,
    backends=("sim", "hf"),
    schema_version=SG.SCHEMA_VERSION,
    gpu=True,
    description="per-frame semantic label maps in the canonical label space",
)
