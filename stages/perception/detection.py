"""Thing detection backends behind one interface: ``detect(images, source_frames)``.

Both return, per frame, a :class:`FrameDetections` in perception pixels,
sorted by descending score, at most ``top_k`` rows, scores >= threshold.

``sim`` (SynthHDD): ground-truth boxes of the frame, scaled from source to
perception px, passed through a seeded detector model:
  - a true object is detected with probability
      p = p_max * clip((visible - min_visible) / (1 - min_visible), 0, 1)
            / (1 + (depth / range_half_m)^2),
    zero below ``min_height_px``: misses grow with occlusion and distance;
  - misses persist over time (``miss_correlation_s``): object i is detected at
    time t when Phi(z_i(t)) < p, where z_i is a stationary Gaussian process of
    unit variance with correlation exp(-|dt| / miss_correlation_s), one per
    (clip, instance), built from 64 random Fourier features (frequencies drawn
    from the Cauchy spectrum of that kernel, so z_i is approximately Gaussian
    and Phi(z_i) approximately uniform).  The per-frame hit rate is still p;
    only the timing of the misses changes: a missed object tends to stay
    missed for a while, as behind an occluder, instead of flickering
    independently per frame, which would flatter tracking at a higher rate.
    ``miss_correlation_s = 0`` gives the independent per-frame misses of
    before (each frame's own uniform draw);
  - the detected box is jittered: center by N(0, s*w), N(0, s*h) and log size
    by N(0, s) with s = jitter + jitter_per_m * depth;
  - false positives arrive as Poisson(fp_rate) per frame with random boxes;
  - raw scores are Beta(tp_beta) for true and Beta(fp_beta) for false
    detections and are reported *calibrated*: the posterior
      P(true | raw, frame) = L_tp f_tp(raw) / (L_tp f_tp(raw) + L_fp f_fp(raw)),
    with L_tp = sum of p over the frame's objects and L_fp = fp_rate (the
    expected counts of each kind), so among detections reported with score s
    a fraction s is true.
  Randomness is ``numpy.random.default_rng([seed, crc32(clip_id), source_frame])``:
  reproducible across runs and processes, independent of batching.

``torchvision``: Mask R-CNN (``maskrcnn_resnet50_fpn`` or ``_v2``, or a
ResNet-FPN of another depth via ``backbone``) built with ``weights=None`` and a
state dict loaded from a local file (``weights``) or, if that is unset, from
the torch hub cache when the official COCO file is already there.  It is
downloaded only with ``allow_download``.  COCO labels are mapped by name to
labelspace.THING_CLASSES; other classes are dropped.  The mask branch is
switched off after loading: the masks are not used (segmentation is its own
stage) and cost a third of the time.
"""
from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas import synth as SY
from schemas.labelspace import THING_CLASSES, THING_INDEX

DETECTION_BACKENDS = ("sim", "torchvision")


@dataclass(frozen=True)
class FrameDetections:
    """Detections of one frame, perception px, sorted by descending score."""

    boxes: np.ndarray  # (N, 4) float32 xyxy
    scores: np.ndarray  # (N,) float32 in [0, 1]
    class_ids: np.ndarray  # (N,) int64 index into THING_CLASSES
    instance_ids: np.ndarray  # (N,) int64 ground-truth instance (sim) or -1

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty() -> "FrameDetections":
        return FrameDetections(
            np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64)
        )


def select(boxes, scores, class_ids, instance_ids, score_threshold: float, top_k: int) -> FrameDetections:
    """Threshold, sort by score (stable) and keep the top_k."""
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    keep = np.flatnonzero(scores >= score_threshold)
    keep = keep[np.argsort(-scores[keep], kind="stable")][:top_k]
    return FrameDetections(
        np.asarray(boxes, dtype=np.float32).reshape(-1, 4)[keep],
        scores[keep],
        np.asarray(class_ids, dtype=np.int64).reshape(-1)[keep],
        np.asarray(instance_ids, dtype=np.int64).reshape(-1)[keep],
    )


# --------------------------------------------------------------------- sim ---


@dataclass(frozen=True)
class SimDetectorParams:
    seed: int = 0
    p_max: float = 0.97  # detection probability of a near, fully visible object
    min_visible: float = 0.15  # visible fraction at or below which nothing is detected
    range_half_m: float = 60.0  # distance at which the detection probability halves
    min_height_px: float = 6.0  # perception px; smaller boxes are never detected
    jitter: float = 0.03  # relative box noise std at 0 m
    jitter_per_m: float = 0.001  # added per metre of depth (0.07 at 40 m)
    fp_rate: float = 0.3  # false positives per frame (Poisson mean)
    miss_correlation_s: float = 1.0  # correlation time of an object's misses; 0 = independent per frame
    fp_classes: tuple[str, ...] = ("car", "person", "truck")
    tp_beta: tuple[float, float] = (6.0, 1.5)  # raw score distribution of true detections
    fp_beta: tuple[float, float] = (1.5, 4.0)  # ... and of false ones


# Typical box aspect w/h of a false positive by class (a car seen from behind, a standing person).
_FP_ASPECT = {"car": 1.4, "person": 0.4, "bicycle": 0.7, "motorcycle": 0.7, "bus": 1.1, "train": 1.5, "truck": 1.2}


_MISS_FEATURES = 64  # random Fourier features per instance's miss process


def _beta_pdf(x: np.ndarray, a: float, b: float) -> np.ndarray:
    from scipy.stats import beta

    return beta.pdf(np.clip(x, 1e-6, 1 - 1e-6), a, b)


def clip_seed(clip_id: str) -> int:
    """Stable 32-bit seed of a clip id (crc32; Python's hash() is salted per process)."""
    return zlib.crc32(clip_id.encode("utf-8"))


class SimDetector:
    """Noisy detector over ground truth; ``truth.boxes(source_frame)`` gives source-px boxes."""

    def __init__(
        self,
        truth: Any,
        clip_id: str,
        source_size: tuple[int, int],
        perception_size: tuple[int, int],
        params: SimDetectorParams = SimDetectorParams(),
        score_threshold: float = 0.5,
        top_k: int = 50,
        source_fps: float = 30.0,
    ) -> None:
        self.truth = truth
        self.clip_id = clip_id
        self.source_fps = float(source_fps)
        self._miss_processes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.scale = np.array(
            [perception_size[0] / source_size[0], perception_size[1] / source_size[1]] * 2, dtype=float
        )  # (4,) source px -> perception px
        self.size = perception_size
        self.params = params
        self.score_threshold = score_threshold
        self.top_k = top_k
        for name in params.fp_classes:
            if name not in THING_INDEX:
                raise ValueError(f"sim detector: fp_classes has {name!r}, not a Thing class {THING_CLASSES}")

    def detect(self, images: np.ndarray | None, source_frames) -> list[FrameDetections]:
        """images are unused (the truth is the input); one result per source frame."""
        return [self.detect_frame(int(f)) for f in source_frames]

    def detect_frame(self, source_frame: int) -> FrameDetections:
        p = self.params
        rng = np.random.default_rng([p.seed, clip_seed(self.clip_id), source_frame])
        gt = self.truth.boxes(source_frame)
        width, height = self.size
        n = len(gt)
        boxes = gt[list(SY.BOX)].to_numpy(float).reshape(-1, 4) * self.scale  # (n, 4) perception px
        depth = np.maximum(gt[SY.COL_DEPTH_M].to_numpy(float), 0.0) if n else np.zeros(0)
        vis = gt[SY.COL_VISIBLE_FRACTION].to_numpy(float) if n else np.zeros(0)
        classes = [str(c) for c in gt[SY.COL_CLASS]] if n else []
        known = np.array([c in THING_INDEX for c in classes], dtype=bool)
        p_det = self.detection_probability(vis, depth, boxes[:, 3] - boxes[:, 1]) * known  # (n,)
        draw = rng.random(n)  # drawn in every mode so the rest of the frame's noise is mode-independent
        if p.miss_correlation_s > 0 and n:
            draw = self._miss_uniforms(gt[SY.COL_INSTANCE_ID].to_numpy(np.int64), source_frame / self.source_fps)
        hit = draw < p_det

        # jitter the detected boxes: noise relative to box size, growing with depth
        s = p.jitter + p.jitter_per_m * depth
        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        cx = (boxes[:, 0] + boxes[:, 2]) / 2 + rng.normal(0, 1, n) * s * w
        cy = (boxes[:, 1] + boxes[:, 3]) / 2 + rng.normal(0, 1, n) * s * h
        w = w * np.exp(rng.normal(0, 1, n) * s)
        h = h * np.exp(rng.normal(0, 1, n) * s)
        tp_boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)[hit]
        tp_raw = rng.beta(*p.tp_beta, size=n)[hit]
        tp_cls = np.array([THING_INDEX[c] if c in THING_INDEX else -1 for c in classes], dtype=np.int64)[hit]
        tp_inst = gt[SY.COL_INSTANCE_ID].to_numpy(np.int64)[hit] if n else np.zeros(0, np.int64)

        n_fp = rng.poisson(p.fp_rate)
        fp_h = np.exp(rng.uniform(np.log(15.0), np.log(max(0.4 * height, 16.0)), n_fp))
        fp_cls_names = [p.fp_classes[i] for i in rng.integers(0, len(p.fp_classes), n_fp)]
        fp_w = fp_h * np.array([_FP_ASPECT[c] for c in fp_cls_names]) * np.exp(rng.normal(0, 0.2, n_fp))
        fp_cx = rng.uniform(0, width, n_fp)
        fp_cy = rng.uniform(0.3 * height, 0.9 * height, n_fp)  # clutter sits around the horizon and below
        fp_boxes = np.stack([fp_cx - fp_w / 2, fp_cy - fp_h / 2, fp_cx + fp_w / 2, fp_cy + fp_h / 2], axis=1)
        fp_raw = rng.beta(*p.fp_beta, size=n_fp)

        raw = np.r_[tp_raw, fp_raw]
        lam_tp, lam_fp = float(p_det.sum()), p.fp_rate
        f_tp = lam_tp * _beta_pdf(raw, *p.tp_beta)
        f_fp = lam_fp * _beta_pdf(raw, *p.fp_beta)
        scores = f_tp / np.maximum(f_tp + f_fp, 1e-300)

        all_boxes = np.r_[tp_boxes.reshape(-1, 4), fp_boxes.reshape(-1, 4)]
        all_boxes[:, [0, 2]] = np.clip(all_boxes[:, [0, 2]], 0, width)
        all_boxes[:, [1, 3]] = np.clip(all_boxes[:, [1, 3]], 0, height)
        cls = np.r_[tp_cls, np.array([THING_INDEX[c] for c in fp_cls_names], dtype=np.int64)]
        inst = np.r_[tp_inst, np.full(n_fp, -1, np.int64)]
        ok = (all_boxes[:, 2] - all_boxes[:, 0] >= 1) & (all_boxes[:, 3] - all_boxes[:, 1] >= 1)
        return select(all_boxes[ok], scores[ok], cls[ok], inst[ok], self.score_threshold, self.top_k)

    def _miss_uniforms(self, instance_ids: np.ndarray, t_s: float) -> np.ndarray:
        """(n,) Phi(z_i(t)) in (0, 1) of each instance's miss process at time t_s (see module doc)."""
        from scipy.special import ndtr

        z = np.empty(len(instance_ids))
        for j, iid in enumerate(instance_ids):
            omega, phase = self._miss_process(int(iid))
            z[j] = np.sqrt(2.0 / len(omega)) * np.cos(omega * t_s + phase).sum()
        return ndtr(z)

    def _miss_process(self, instance_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Frequencies (rad/s) and phases of one instance's random Fourier features, seeded per instance."""
        cached = self._miss_processes.get(instance_id)
        if cached is None:
            rng = np.random.default_rng([self.params.seed, clip_seed(self.clip_id), 1, instance_id & 0xFFFFFFFF])
            # exp(-|dt|/tau) has a Cauchy spectral density of scale 1/tau
            omega = rng.standard_cauchy(_MISS_FEATURES) / self.params.miss_correlation_s
            cached = (omega, rng.uniform(0, 2 * np.pi, _MISS_FEATURES))
            self._miss_processes[instance_id] = cached
        return cached

    def detection_probability(self, visible: np.ndarray, depth: np.ndarray, height_px: np.ndarray) -> np.ndarray:
        p = self.params
        vis_term = np.clip((visible - p.min_visible) / (1.0 - p.min_visible), 0.0, 1.0)
        dist_term = 1.0 / (1.0 + (depth / p.range_half_m) ** 2)
        return p.p_max * vis_term * dist_term * (height_px >= p.min_height_px)


# ------------------------------------------------------------- torchvision ---


@dataclass(frozen=True)
class TorchvisionDetectorParams:
    arch: str = "maskrcnn_resnet50_fpn"  # or maskrcnn_resnet50_fpn_v2
    backbone: str | None = None  # None: the arch's resnet50; resnet18/34/101 builds a ResNet-FPN Mask R-CNN
    weights: str | None = None  # local state dict; None: torch hub cache (official COCO file) if present
    allow_download: bool = False
    min_size: int = 800  # torchvision's resize (shorter side); boxes come back in input px
    max_size: int = 1333
    batch_size: int = 4


ARCHS = ("maskrcnn_resnet50_fpn", "maskrcnn_resnet50_fpn_v2")
COCO_NUM_CLASSES = 91  # torchvision's COCO label space (with N/A slots)


class WeightsError(ValueError):
    """Weights file missing, unreadable or not matching the architecture."""


def load_state_dict(model, path: str, what: str) -> None:
    """Load a local state dict into ``model`` strictly, with a helpful error."""
    import torch

    path = os.path.expanduser(str(path))
    if not os.path.isfile(path):
        raise WeightsError(f"{what}: weights file {path!r} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same message
        raise WeightsError(f"{what}: cannot read weights {path!r} as a tensor state dict: {exc}") from exc
    for key in ("state_dict", "model"):  # common checkpoint wrappers
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise WeightsError(f"{what}: {path!r} holds a {type(state).__name__}, expected a state dict")
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise WeightsError(
            f"{what}: weights {path!r} do not match the architecture: "
            f"{len(result.missing_keys)} missing keys (e.g. {result.missing_keys[:3]}), "
            f"{len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]})"
        )


def coco_to_thing() -> np.ndarray:
    """(91,) int64: torchvision COCO label id -> THING_CLASSES index, -1 if not a Thing."""
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    names = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]  # index = label id
    table = np.full(len(names), -1, dtype=np.int64)
    for label, name in enumerate(names):
        if name in THING_INDEX:
            table[label] = THING_INDEX[name]
    return table


# torchvision's official COCO files (the basename of each weights enum's url; a test checks
# them against torchvision), so the hub cache path is known without importing torch
OFFICIAL_FILES = {"maskrcnn_resnet50_fpn": "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth",
                  "maskrcnn_resnet50_fpn_v2": "maskrcnn_resnet50_fpn_v2_coco-73cbd019.pth"}


def hub_weights_path(arch: str) -> str:
    """Where torch.hub keeps the official COCO file of ``arch`` (torch.hub.get_dir()'s rule:
    $TORCH_HOME/hub, else $XDG_CACHE_HOME/torch/hub, else ~/.cache/torch/hub)."""
    home = os.environ.get("TORCH_HOME") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "torch")
    return os.path.join(home, "hub", "checkpoints", OFFICIAL_FILES.get(arch, f"{arch}.pth"))


def _official_weights(arch: str):
    from torchvision.models import detection

    return {
        "maskrcnn_resnet50_fpn": detection.MaskRCNN_ResNet50_FPN_Weights.COCO_V1,
        "maskrcnn_resnet50_fpn_v2": detection.MaskRCNN_ResNet50_FPN_V2_Weights.COCO_V1,
    }[arch]


def build_maskrcnn(params: TorchvisionDetectorParams, score_threshold: float = 0.05, detections_per_img: int = 100):
    """An uninitialised Mask R-CNN of the requested architecture (no download)."""
    from torchvision.models import detection
    from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

    if params.arch not in ARCHS:
        raise ValueError(f"torchvision detector: unknown arch {params.arch!r}; expected one of {ARCHS}")
    kw = dict(
        num_classes=COCO_NUM_CLASSES,
        min_size=params.min_size,
        max_size=params.max_size,
        box_score_thresh=score_threshold,
        box_detections_per_img=detections_per_img,
    )
    if params.backbone in (None, "resnet50"):
        return getattr(detection, params.arch)(weights=None, weights_backbone=None, **kw)
    if params.arch != "maskrcnn_resnet50_fpn":
        raise ValueError(f"torchvision detector: backbone {params.backbone!r} needs arch maskrcnn_resnet50_fpn")
    backbone = resnet_fpn_backbone(backbone_name=params.backbone, weights=None, trainable_layers=0)
    return detection.MaskRCNN(backbone, **kw)


def resolve_weights(params: TorchvisionDetectorParams) -> str | None:
    """Local weights path to load, or None when allowed to download. Raises if none is usable."""
    if params.weights is not None:
        return params.weights
    if params.backbone in (None, "resnet50"):
        import torch

        url = _official_weights(params.arch).url
        cached = os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(url))
        if os.path.isfile(cached):
            return cached
        if params.allow_download:
            return None
        raise WeightsError(
            f"torchvision detector {params.arch}: no weights. Set params.weights to a local state dict, "
            f"place the COCO file at {cached}, or set allow_download: true"
        )
    raise WeightsError(f"torchvision detector with backbone {params.backbone!r}: set params.weights (a local file)")


class TorchvisionDetector:
    def __init__(
        self,
        params: TorchvisionDetectorParams = TorchvisionDetectorParams(),
        device: str = "cpu",
        score_threshold: float = 0.5,
        top_k: int = 50,
    ) -> None:
        import torch

        if device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("torchvision detector: device 'cuda' requested but torch sees no CUDA device")
        model = build_maskrcnn(params, score_threshold=score_threshold)
        path = resolve_weights(params)
        if path is None:
            state = torch.hub.load_state_dict_from_url(
                _official_weights(params.arch).url, progress=False, check_hash=True, weights_only=True
            )
            model.load_state_dict(state)
        else:
            load_state_dict(model, path, what=f"torchvision detector {params.arch}")
        # Masks are unused downstream: without the mask branch RoIHeads returns boxes only.
        model.roi_heads.mask_roi_pool = model.roi_heads.mask_head = model.roi_heads.mask_predictor = None
        self.model = model.eval().to(device)
        self.device = device
        self.params = params
        self.score_threshold = score_threshold
        self.top_k = top_k
        self.label_map = coco_to_thing()
        self._torch = torch

    def detect(self, images: np.ndarray, source_frames=None) -> list[FrameDetections]:
        """images (B, H, W, 3) uint8 RGB perception frames -> B results in the same px."""
        torch = self._torch
        out: list[FrameDetections] = []
        bs = max(1, self.params.batch_size)
        with torch.inference_mode():
            for s in range(0, len(images), bs):
                batch = torch.from_numpy(np.ascontiguousarray(images[s : s + bs])).to(self.device)
                batch = batch.permute(0, 3, 1, 2).float().div_(255.0)  # (b, 3, H, W) in [0, 1]
                for res in self.model(list(batch)):
                    labels = res["labels"].cpu().numpy()
                    cls = self.label_map[np.clip(labels, 0, len(self.label_map) - 1)]
                    keep = cls >= 0
                    out.append(
                        select(
                            res["boxes"].cpu().numpy()[keep],
                            res["scores"].cpu().numpy()[keep],
                            cls[keep],
                            np.full(int(keep.sum()), -1),
                            self.score_threshold,
                            self.top_k,
                        )
                    )
        return out
