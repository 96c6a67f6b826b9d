"""Depth backends: `sim` (SynthHDD ground truth), `ground-plane` and `hf`.

One interface (:class:`DepthBackend`): ``predict(rgb, source_frames,
sampled_idx) -> (N, Hd, Wd) float32`` plus ``kind`` / ``quantity`` that say
what the numbers are (schemas/depth.py):

- metric depth: camera z in metres, sky / beyond range clamped to ``far_m``;
- relative inverse depth (MiDaS-like): larger = nearer, unknown scale and shift.

`sim` re-renders SynthHDD's metric z-depth.  With ``relative=True`` it is
degraded to what a relative monocular model returns: ``inv = s / z + t`` with
a per-clip scale ``s`` and shift ``t`` drawn from seeded ranges (unknown to
consumers), plus optional multiplicative noise.

`ground-plane` needs no pixels: every row below the horizon gets the depth of
a flat road seen from the calibrated camera height and pitch
(stages/perception/camera.py), rows above get ``far_m``.  It is exact for road
pixels only; objects standing on the road are placed right by reading the
depth at their box bottom (the `unproject` stage's ``position="bottom"``,
chosen automatically for this backend).

`hf` loads a `transformers` depth model (DPT, Depth Anything ...) from a local
directory (``local_files_only=True``).  A model whose config says it is metric
(``depth_estimation_type == "metric"``) is used as is.  A relative model's
output ``pred`` is turned into metric depth per frame by fitting
``1 / z = a * pred + b`` against the ground-plane prior on a road region
(:func:`fit_inverse_depth`): the bottom band of the image below the horizon,
central columns, ground depth at most ``fit_max_depth_m``.  The fit is robust
(least squares, then refits on the inliers within 2.5 robust sigmas, so cars
in the region do not pull it).  Frames where it fails (too few pixels, a <= 0)
reuse the clip median of the successful fits; with ``calibrate=False`` the raw
relative output is stored instead.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from schemas import synth as SY
from schemas.depth import KIND_METRIC, KIND_RELATIVE, QUANTITY_DEPTH, QUANTITY_INVERSE_DEPTH
from stages.perception.camera import FAR_DEPTH_M, Camera


class DepthFitError(ValueError):
    """The relative-to-metric fit failed on every frame of a clip."""


class DepthBackend(Protocol):
    needs_rgb: bool
    size: tuple[int, int]  # (W, H) of the maps it returns
    kind: str  # schemas.depth.KIND_*
    quantity: str  # schemas.depth.QUANTITY_*

    def predict(self, rgb: np.ndarray | None, source_frames: np.ndarray,
                sampled_idx: np.ndarray) -> np.ndarray: ...  # (N, H, W) float32


def _stable_seed(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


@dataclass(frozen=True)
class RelativeDegradation:
    """How `sim` turns metric depth into MiDaS-like relative inverse depth."""

    scale_range: tuple[float, float] = (50.0, 200.0)  # s in inv = s / z + t (units of 1/m * s)
    shift_range: tuple[float, float] = (0.0, 1.0)  # t: a far-field offset, small next to s / 3 m
    seed: int = 0


class SimDepth:
    """SynthHDD metric z-depth at ``size``, optionally made relative."""

    needs_rgb = False

    def __init__(self, truth, size: tuple[int, int], clip_id: str, relative: bool = False,
                 noise_rel: float = 0.0, far_m: float = FAR_DEPTH_M,
                 degradation: RelativeDegradation = RelativeDegradation()):
        self.truth = truth  # stages.synth.truth.SessionTruth
        self.size = (int(size[0]), int(size[1]))
        self.clip_id = clip_id
        self.relative = bool(relative)
        self.noise_rel = float(noise_rel)
        self.far_m = float(far_m)
        self.degradation = degradation
        rng = np.random.default_rng([degradation.seed, _stable_seed(clip_id), 1])
        self.scale = float(rng.uniform(*degradation.scale_range))
        self.shift = float(rng.uniform(*degradation.shift_range))
        self.kind = KIND_RELATIVE if self.relative else KIND_METRIC
        self.quantity = QUANTITY_INVERSE_DEPTH if self.relative else QUANTITY_DEPTH

    def predict(self, rgb, source_frames, sampled_idx) -> np.ndarray:
        w, h = self.size
        out = np.empty((len(source_frames), h, w), dtype=np.float32)  # (N, H, W)
        for n, (src, idx) in enumerate(zip(source_frames, sampled_idx)):
            z = np.asarray(self.truth.render(int(src), size=(w, h))[SY.DEPTH], dtype=np.float32)
            if z.shape != (h, w):
                raise ValueError(f"clip {self.clip_id}: ground truth depth of frame {src} has shape "
                                 f"{z.shape}, expected {(h, w)}")
            z = np.clip(np.nan_to_num(z, nan=self.far_m, posinf=self.far_m), 1e-3, self.far_m)
            if self.noise_rel > 0:
                rng = np.random.default_rng([self.degradation.seed, _stable_seed(self.clip_id), 2, int(idx)])
                z = z * np.exp(rng.normal(0.0, self.noise_rel, size=z.shape)).astype(np.float32)
                z = np.clip(z, 1e-3, self.far_m)
            out[n] = (self.scale / z + self.shift) if self.relative else z
        return out


class GroundPlaneDepth:
    """Flat-ground metric depth from the camera alone (same map for every frame)."""

    needs_rgb = False
    kind = KIND_METRIC
    quantity = QUANTITY_DEPTH

    def __init__(self, camera: Camera, far_m: float = FAR_DEPTH_M):
        self.camera = camera  # at output size
        self.size = camera.size
        self.far_m = float(far_m)
        self._map = camera.ground_depth_map(far_m)  # (H, W) float32 m

    def predict(self, rgb, source_frames, sampled_idx) -> np.ndarray:
        return np.broadcast_to(self._map, (len(source_frames),) + self._map.shape).copy()


@dataclass(frozen=True)
class FitRegion:
    """Where the ground-plane prior is trusted for the relative-depth fit."""

    bottom_fraction: float = 0.4  # rows in the bottom 40 % of the image ...
    center_fraction: float = 0.5  # ... and the central 50 % of the columns (the ego lane)
    max_depth_m: float = 40.0  # and ground depth at most this (near the horizon depth is ill-posed)
    min_pixels: int = 50


def fit_mask(camera: Camera, region: FitRegion) -> np.ndarray:
    """(H, W) bool: pixels used to fit relative depth to the ground plane."""
    w, h = camera.size
    z = camera.ground_depth_map(np.inf)  # (H, W)
    rows = np.arange(h)[:, None] >= h * (1.0 - region.bottom_fraction)
    half = region.center_fraction / 2.0
    cols = np.abs((np.arange(w)[None, :] + 0.5) / w - 0.5) <= half
    return rows & cols & np.isfinite(z) & (z <= region.max_depth_m)


def fit_inverse_depth(pred: np.ndarray, target_depth: np.ndarray, iterations: int = 3,
                      min_pixels: int = 50) -> tuple[float, float] | None:
    """Robust least squares for ``1/target = a * pred + b``; None if it fails.

    ``pred`` and ``target_depth`` are 1-D over the fit pixels.  After a plain
    fit, pixels whose residual exceeds 2.5 robust sigmas (1.4826 * MAD) are
    dropped and the fit repeated.  A fit with ``a <= 0`` (nearer must mean
    larger inverse depth) is a failure.
    """
    x = np.asarray(pred, dtype=np.float64).ravel()
    y = 1.0 / np.asarray(target_depth, dtype=np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < min_pixels:
        return None
    a = b = np.nan
    for _ in range(iterations + 1):
        if ok.sum() < min_pixels:
            return None
        if np.std(x[ok]) <= 1e-8 * max(1.0, float(np.abs(x[ok]).mean())):
            return None  # a flat prediction says nothing about scale
        design = np.stack([x[ok], np.ones(int(ok.sum()))], axis=1)
        (a, b), *_ = np.linalg.lstsq(design, y[ok], rcond=None)
        r = y - (a * x + b)
        sigma = 1.4826 * np.median(np.abs(r[ok] - np.median(r[ok])))
        if sigma <= 1e-12:
            break
        ok = np.isfinite(x) & np.isfinite(y) & (np.abs(r) <= 2.5 * sigma)
    if not (np.isfinite(a) and np.isfinite(b)) or a <= 0:
        return None
    return float(a), float(b)


def inverse_to_depth(pred: np.ndarray, a: float, b: float, far_m: float) -> np.ndarray:
    """Metric depth 1 / (a pred + b), ``far_m`` where that is not positive or too far."""
    inv = a * pred.astype(np.float64) + b
    with np.errstate(divide="ignore"):
        z = np.where(inv > 1.0 / far_m, 1.0 / np.maximum(inv, 1e-12), far_m)
    return z.astype(np.float32)


class HFDepth:
    """A `transformers` depth model from a local directory; relative output fitted to metric."""

    needs_rgb = True

    def __init__(self, model_dir: str, camera: Camera, device: str = "cpu", batch_size: int = 4,
                 calibrate: bool = True, far_m: float = FAR_DEPTH_M, region: FitRegion = FitRegion(),
                 clip_id: str = "?"):
        import torch  # noqa: F401
        try:
            import transformers
        except ImportError as exc:  # pragma: no cover
            raise ImportError("the `hf` depth backend needs `transformers` (pip install droid-pipeline[hf])") from exc
        if not model_dir:
            raise ValueError("depth backend `hf` needs params.model_dir (a local model directory)")
        self.camera = camera  # at output size
        self.size = camera.size
        self.device = device
        self.batch_size = max(1, int(batch_size))
        self.far_m = float(far_m)
        self.clip_id = clip_id
        self.processor = transformers.AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
        self.model = transformers.AutoModelForDepthEstimation.from_pretrained(
            model_dir, local_files_only=True).to(device).eval()
        self.model_name = type(self.model).__name__
        self.model_is_metric = getattr(self.model.config, "depth_estimation_type", "relative") == "metric"
        self.calibrate = bool(calibrate) and not self.model_is_metric
        metric = self.model_is_metric or self.calibrate
        self.kind = KIND_METRIC if metric else KIND_RELATIVE
        self.quantity = QUANTITY_DEPTH if metric else QUANTITY_INVERSE_DEPTH
        self.region = region
        self._mask = fit_mask(camera, region)  # (H, W) bool
        self._target = camera.ground_depth_map(np.inf)[self._mask]  # (P,) m
        self.fits: list[tuple[float, float] | None] = []

    def raw(self, rgb: np.ndarray) -> np.ndarray:
        """(N, H, W) float32 model output resized to the output size."""
        import torch

        w, h = self.size
        out = np.empty((len(rgb), h, w), dtype=np.float32)
        for s in range(0, len(rgb), self.batch_size):
            images = [np.ascontiguousarray(x) for x in rgb[s:s + self.batch_size]]
            inputs = self.processor(images=images, return_tensors="pt").to(self.device)
            with torch.inference_mode():
                pred = self.model(**inputs).predicted_depth  # (n, h', w')
            if pred.ndim == 4:
                pred = pred[:, 0]
            pred = torch.nn.functional.interpolate(pred[:, None].float(), size=(h, w), mode="bilinear",
                                                   align_corners=False)[:, 0]
            out[s:s + len(images)] = pred.cpu().numpy()
        return out

    def predict(self, rgb, source_frames, sampled_idx) -> np.ndarray:
        pred = self.raw(rgb)
        if self.model_is_metric:
            return np.clip(pred, 1e-3, self.far_m)
        if not self.calibrate:
            return pred
        out = np.empty_like(pred)
        fits = [fit_inverse_depth(p[self._mask], self._target, min_pixels=self.region.min_pixels) for p in pred]
        self.fits.extend(fits)
        good = [f for f in self.fits if f is not None]
        if not good:
            raise DepthFitError(
                f"clip {self.clip_id}: could not fit the depth model's relative output to the ground plane "
                f"on any frame so far (road region of {int(self._mask.sum())} px, camera height "
                f"{self.camera.camera_height_m} m); check the camera calibration or use calibrate=false")
        fallback = tuple(np.median(np.asarray(good), axis=0))
        for n, (p, f) in enumerate(zip(pred, fits)):
            a, b = f if f is not None else fallback
            out[n] = inverse_to_depth(p, a, b, self.far_m)
        return out

    def fit_summary(self) -> dict:
        good = np.asarray([f for f in self.fits if f is not None])
        return {
            "frames": len(self.fits),
            "fitted": int(len(good)),
            "a_median": float(np.median(good[:, 0])) if len(good) else None,
            "b_median": float(np.median(good[:, 1])) if len(good) else None,
        }
