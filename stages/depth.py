"""`depth` stage: per-sampled-frame depth maps, metric or relative.

Streams the clip's sampled frames through one backend
(stages/perception/depth.py) a window chunk (20 frames) at a time and writes
schemas/depth.py's DEPTH (float16: 3 significant digits are plenty for graph
distances and halve the cache).  The artifact's ``kind`` attr says whether the
values are metric depth or relative inverse depth; downstream stages choose
their thresholds from it.

The camera (for `ground-plane` and the `hf` fit) is the clip's calibration
file when the source has one, else the HDD default (``default_*`` params; see
stages/perception/camera.py).  Inputs are only ``frames``: the ground-plane
prior needs no detections, and objects are placed by `unproject`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Stage, StageContext, content_path, execution_knob
from schemas import depth as DP
from schemas import frames as FR
from stages.perception import camera as cam
from stages.perception import depth as dep
from stages.segmentation import frame_blocks, load_truth, output_size_for


@dataclass(frozen=True)
class DepthParams:
    output_size: tuple[int, int] | None = None  # [W, H]; None = the frames' perception size
    far_m: float = cam.FAR_DEPTH_M  # metric depth of sky / beyond range
    # camera for clips without a calibration file (HDD)
    default_hfov_deg: float = 80.0
    default_camera_height_m: float = 1.5
    default_pitch_rad: float = 0.0
    # sim backend
    relative: bool = False  # degrade ground truth to relative inverse depth (unknown scale/shift)
    relative_scale_range: tuple[float, float] = (50.0, 200.0)
    relative_shift_range: tuple[float, float] = (0.0, 1.0)
    noise_rel: float = 0.0  # multiplicative log-normal depth noise (sigma)
    seed: int = 0
    # hf backend
    model_dir: str | None = content_path(kind="dir")
    batch_size: int = execution_knob(4, "batch")
    calibrate: bool = True  # fit relative output to the ground plane -> metric
    fit_bottom_fraction: float = 0.4
    fit_center_fraction: float = 0.5
    fit_max_depth_m: float = 40.0


def clip_camera(ctx: StageContext, params) -> cam.Camera:
    """The clip's camera at source size (calibration file, else the default camera params)."""
    attrs = ctx.inputs["frames"].attrs()
    source_size = tuple(int(x) for x in attrs[FR.ATTR_SOURCE_SIZE])
    default = cam.DefaultCamera(hfov_deg=params.default_hfov_deg,
                                camera_height_m=params.default_camera_height_m,
                                pitch_rad=params.default_pitch_rad)
    try:
        return cam.camera_for_clip(ctx.clip.meta.calibration if ctx.clip.meta else None, source_size, default)
    except cam.CameraError as exc:
        raise cam.CameraError(f"clip {ctx.clip.clip_id}: {exc}") from None


def make_backend(ctx: StageContext, camera: cam.Camera):
    p: DepthParams = ctx.params
    if ctx.backend in (None, "sim"):
        deg = dep.RelativeDegradation(scale_range=tuple(p.relative_scale_range),
                                      shift_range=tuple(p.relative_shift_range), seed=p.seed)
        return dep.SimDepth(load_truth(ctx), camera.size, ctx.clip.clip_id, relative=p.relative,
                            noise_rel=p.noise_rel, far_m=p.far_m, degradation=deg)
    if ctx.backend == "ground-plane":
        return dep.GroundPlaneDepth(camera, far_m=p.far_m)
    if ctx.backend == "hf":
        region = dep.FitRegion(bottom_fraction=p.fit_bottom_fraction, center_fraction=p.fit_center_fraction,
                               max_depth_m=p.fit_max_depth_m)
        return dep.HFDepth(p.model_dir, camera, device=ctx.device, batch_size=p.batch_size,
                           calibrate=p.calibrate, far_m=p.far_m, region=region, clip_id=ctx.clip.clip_id)
    raise ValueError(f"stage depth: unknown backend {ctx.backend!r}; expected one of {STAGE.backends}")


def run(ctx: StageContext) -> dict:
    p: DepthParams = ctx.params
    size, perception = output_size_for(ctx, p.output_size)
    camera = clip_camera(ctx, p).scaled(size)
    backend = make_backend(ctx, camera)
    frames = ctx.inputs["frames"]
    n = frames.table(FR.INDEX_TABLE).num_rows
    w, h = size
    out = ctx.out.create_array(DP.DEPTH, shape=(n, h, w), dtype="float16",
                               chunks=(max(1, min(n, FR.WINDOW_CHUNK)), h, w))
    lo, hi, total = np.inf, -np.inf, 0.0
    for start, stop, rgb, src, idx in frame_blocks(frames, backend.needs_rgb):
        maps = backend.predict(rgb, src, idx)  # (n, H, W) float32
        if not np.isfinite(maps).all():
            raise ValueError(f"clip {ctx.clip.clip_id}: depth backend {ctx.backend} returned non-finite "
                             f"values for frames {start}..{stop - 1}")
        out[start:stop] = maps.astype(np.float16)
        lo, hi = min(lo, float(maps.min())), max(hi, float(maps.max()))
        total += float(np.median(maps, axis=(1, 2)).sum())
    attrs = {
        DP.ATTR_KIND: backend.kind,
        DP.ATTR_QUANTITY: backend.quantity,
        DP.ATTR_SIZE: [w, h],
        DP.ATTR_PERCEPTION_SIZE: list(perception),
        DP.ATTR_BACKEND: ctx.backend or "sim",
        DP.ATTR_FAR_M: p.far_m,
        DP.ATTR_CAMERA: camera.to_dict(),
    }
    summary = {"frames": n, "kind": backend.kind, "quantity": backend.quantity,
               "min": lo if n else None, "max": hi if n else None,
               "mean_frame_median": total / n if n else None}
    if isinstance(backend, dep.HFDepth):
        attrs[DP.ATTR_FIT] = backend.fit_summary()
        summary["fit"] = attrs[DP.ATTR_FIT]
    ctx.out.set_attrs(**attrs)
    return summary


STAGE = Stage(
    name="depth",
    run=run,
    version="1",
    inputs=("frames",),
    params=DepthParams,
    backends=("sim", "ground-plane", "hf"),
    schema_version=DP.SCHEMA_VERSION,
    gpu=True,
    description="per-frame depth maps (attr kind: metric or relative inverse depth)",
)
