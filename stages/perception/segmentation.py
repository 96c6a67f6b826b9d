"""Semantic segmentation backends: `sim` (SynthHDD ground truth + noise) and `hf`.

One interface (:class:`SegmentationBackend`): ``predict(rgb, source_frames,
sampled_idx) -> (N, Hs, Ws) uint8`` label maps in the canonical label space
(schemas/labelspace.py) at the backend's output size.  The stage module
(stages/segmentation.py) only streams frames through it.

`sim` re-renders SynthHDD's semantic ground truth for each sampled frame and
degrades it like a real segmenter would:

- boundary noise: every pixel is displaced by a smooth random field of at most
  ``boundary_px`` pixels (a low-resolution uniform field upsampled bilinearly),
  so class boundaries wobble while region interiors stay intact;
- class noise: each connected region of a class is relabelled, with
  probability ``class_flip_prob``, to the class a segmenter typically confuses
  it with (:data:`CONFUSION`, e.g. lane marking -> road).

The noise of frame ``i`` is seeded by (seed, crc32(clip id), i), so it does not
depend on batching or worker and is reproducible.

`hf` loads a `transformers` semantic-segmentation model (SegFormer, UperNet,
Mask2Former ...) from a local directory (``local_files_only=True``: nothing is
fetched), runs it in batches, upsamples its prediction with the image
processor's own ``post_process_semantic_segmentation`` and maps the model's
``id2label`` names through stages/perception/label_maps.py.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from schemas.labelspace import LABEL_INDEX
from stages.perception.label_maps import build_lut

# the class a segmenter most often confuses a region with
CONFUSION = {
    "sidewalk": "road",
    "crosswalk": "road",
    "lane marking": "road",
    "lane separator": "road",
    "service lane": "road",
    "traffic island": "sidewalk",
    "traffic light": "background",
    "traffic sign": "background",
    "car": "truck",
    "truck": "car",
    "bus": "truck",
    "train": "bus",
    "person": "background",
    "bicycle": "person",
    "motorcycle": "bicycle",
    "road": "sidewalk",
}
_CONFUSION_LUT = np.arange(256, dtype=np.uint8)
for _src, _dst in CONFUSION.items():
    _CONFUSION_LUT[LABEL_INDEX[_src]] = LABEL_INDEX[_dst]


def stable_seed(*parts: object) -> int:
    """A 32-bit seed from strings/ints that is stable across processes (never hash())."""
    return zlib.crc32("|".join(str(p) for p in parts).encode("utf-8"))


class SegmentationBackend(Protocol):
    needs_rgb: bool  # False: the backend never reads pixels (sim)
    size: tuple[int, int]  # (W, H) of the label maps it returns

    def predict(self, rgb: np.ndarray | None, source_frames: np.ndarray,
                sampled_idx: np.ndarray) -> np.ndarray: ...  # (N, Hs, Ws) uint8


@dataclass(frozen=True)
class SimNoise:
    boundary_px: float = 1.0  # max displacement of class boundaries (px at output size)
    class_flip_prob: float = 0.02  # per connected region
    seed: int = 0


def boundary_noise(labels: np.ndarray, max_px: float, rng: np.random.Generator) -> np.ndarray:
    """Wobble class boundaries: sample labels (H, W) at positions displaced by <= max_px."""
    import cv2
    if max_px <= 0:
        return labels
    h, w = labels.shape
    gh, gw = max(2, h // 8), max(2, w // 8)  # one displacement knot every ~8 px: smooth warps
    field = rng.uniform(-max_px, max_px, size=(2, gh, gw)).astype(np.float32)
    dx = cv2.resize(field[0], (w, h), interpolation=cv2.INTER_LINEAR)
    dy = cv2.resize(field[1], (w, h), interpolation=cv2.INTER_LINEAR)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(labels, xs + dx, ys + dy, interpolation=cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_REPLICATE)


def class_noise(labels: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Relabel whole connected regions (H, W) to their confusable class with probability prob."""
    import cv2
    if prob <= 0:
        return labels
    out = labels.copy()
    for cls in np.unique(labels):
        if _CONFUSION_LUT[cls] == cls:
            continue
        n, comp = cv2.connectedComponents((labels == cls).astype(np.uint8), connectivity=8)
        flip = np.flatnonzero(rng.random(n - 1) < prob) + 1  # component ids 1..n-1
        if flip.size:
            out[np.isin(comp, flip)] = _CONFUSION_LUT[cls]
    return out


class SimSegmentation:
    """SynthHDD semantic ground truth at ``size`` with boundary and class noise."""

    needs_rgb = False

    def __init__(self, truth, size: tuple[int, int], clip_id: str, noise: SimNoise = SimNoise()):
        self.truth = truth  # stages.synth.truth.SessionTruth
        self.size = (int(size[0]), int(size[1]))
        self.clip_id = clip_id
        self.noise = noise

    def predict(self, rgb, source_frames, sampled_idx) -> np.ndarray:
        w, h = self.size
        out = np.empty((len(source_frames), h, w), dtype=np.uint8)  # (N, H, W)
        for n, (src, idx) in enumerate(zip(source_frames, sampled_idx)):
            labels = np.asarray(self.truth.render(int(src), size=(w, h))["semantic"], dtype=np.uint8)
            if labels.shape != (h, w):
                raise ValueError(f"clip {self.clip_id}: ground truth render of frame {src} has shape "
                                 f"{labels.shape}, expected {(h, w)}")
            rng = np.random.default_rng([self.noise.seed, stable_seed(self.clip_id), int(idx)])
            labels = boundary_noise(labels, self.noise.boundary_px, rng)
            labels = class_noise(labels, self.noise.class_flip_prob, rng)
            out[n] = labels
        return out


class HFSegmentation:
    """A `transformers` semantic segmentation model from a local directory."""

    needs_rgb = True

    def __init__(self, model_dir: str, size: tuple[int, int], device: str = "cpu", batch_size: int = 4):
        import torch  # noqa: F401  (fail early with a clear ImportError)
        try:
            import transformers
        except ImportError as exc:  # pragma: no cover - transformers is an optional extra
            raise ImportError("the `hf` segmentation backend needs `transformers` "
                              "(pip install droid-pipeline[hf])") from exc
        if not model_dir:
            raise ValueError("segmentation backend `hf` needs params.model_dir (a local model directory)")
        self.size = (int(size[0]), int(size[1]))
        self.device = device
        self.batch_size = max(1, int(batch_size))
        self.processor = transformers.AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
        self.model = _load_segmentation_model(transformers, model_dir).to(device).eval()
        self.lut, self.unknown_classes = build_lut(self.model.config.id2label)
        self.model_name = type(self.model).__name__

    def predict(self, rgb, source_frames, sampled_idx) -> np.ndarray:
        import torch

        w, h = self.size
        out = np.empty((len(rgb), h, w), dtype=np.uint8)
        for s in range(0, len(rgb), self.batch_size):
            images = [np.ascontiguousarray(x) for x in rgb[s:s + self.batch_size]]  # (H, W, 3) uint8 each
            inputs = self.processor(images=images, return_tensors="pt").to(self.device)
            with torch.inference_mode():
                outputs = self.model(**inputs)
            ids = _semantic_ids(self.processor, outputs, len(images), (h, w))  # (n, h, w) int64
            ids = np.clip(ids, 0, len(self.lut) - 1)
            out[s:s + len(images)] = self.lut[ids]
        return out


def _load_segmentation_model(transformers, model_dir: str):
    """Semantic models first; universal (Mask2Former/OneFormer) models as fallback."""
    errors = []
    for auto in ("AutoModelForSemanticSegmentation", "AutoModelForUniversalSegmentation"):
        cls = getattr(transformers, auto, None)
        if cls is None:
            continue
        try:
            return cls.from_pretrained(model_dir, local_files_only=True)
        except ValueError as exc:  # config class not registered for this auto class
            errors.append(f"{auto}: {exc}")
    raise ValueError(f"{model_dir}: not a semantic segmentation model ({'; '.join(errors)})")


def _semantic_ids(processor, outputs, n: int, hw: tuple[int, int]) -> np.ndarray:
    """(n, H, W) class ids at output size from a model's outputs."""
    import torch

    post = getattr(processor, "post_process_semantic_segmentation", None)
    if post is not None:
        maps = post(outputs, target_sizes=[hw] * n)
        return np.stack([m.detach().cpu().numpy().astype(np.int64) for m in maps])
    logits = outputs.logits  # (n, C, h, w)
    logits = torch.nn.functional.interpolate(logits, size=hw, mode="bilinear", align_corners=False)
    return logits.argmax(dim=1).cpu().numpy().astype(np.int64)
