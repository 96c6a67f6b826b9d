"""Appearance embedders for Deep SORT: one L2-normalised vector per box.

``hist`` needs no weights: a joint HSV histogram (16 hue x 4 saturation x 4
value bins) of the central part of the box (the border is mostly
background), square-rooted before L2 normalisation so that the cosine
similarity of two embeddings is the Bhattacharyya coefficient of the
histograms: 1 - cosine is then a proper histogram dissimilarity in [0, 1], on
the same scale as Deep SORT's max_cosine_distance 0.2.

``cnn`` is a torchvision ResNet (resnet18 by default) whose classifier is
dropped: the globally average-pooled last feature map (512-d for resnet18)
of each crop resized to ``crop_size``.  Weights come from a local state dict
(``weights``), loaded with ``torch.load(weights_only=True)``; nothing is
downloaded.  An ImageNet classifier is a weak re-identification feature but
keeps the dependency honest; a re-id checkpoint of the same architecture drops
in through the same path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import execution_knob

EMBEDDERS = ("hist", "cnn")


@dataclass(frozen=True)
class EmbedderParams:
    kind: str = "hist"
    hist_bins: tuple[int, int, int] = (16, 4, 4)  # hue, saturation, value
    crop_margin: float = 0.1  # fraction of w/h trimmed from each side before the histogram
    cnn_arch: str = "resnet18"
    weights: str | None = None  # cnn: local state dict path
    crop_size: tuple[int, int] = (128, 128)  # cnn input (H, W)
    batch_size: int = execution_knob(64, "batch")  # cnn crops per forward pass


def _clip_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 4) xyxy float -> (N, 4) int pixel bounds inside the image, at least 1 px wide."""
    b = np.round(np.asarray(boxes, dtype=float).reshape(-1, 4)).astype(int)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, width)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, height)
    b[:, 0] = np.minimum(b[:, 0], width - 1)
    b[:, 1] = np.minimum(b[:, 1], height - 1)
    b[:, 2] = np.maximum(b[:, 2], b[:, 0] + 1)
    b[:, 3] = np.maximum(b[:, 3], b[:, 1] + 1)
    return b


class HistEmbedder:
    def __init__(self, params: EmbedderParams = EmbedderParams()) -> None:
        self.params = params
        self.dim = int(np.prod(params.hist_bins))

    def __call__(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """image (H, W, 3) uint8 RGB, boxes (N, 4) xyxy px -> (N, D) float32."""
        import cv2
        height, width = image.shape[:2]
        boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
        m = self.params.crop_margin
        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        inner = boxes + np.stack([m * w, m * h, -m * w, -m * h], axis=1)
        out = np.zeros((len(boxes), self.dim), dtype=np.float32)
        if not len(boxes):
            return out
        hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)  # H in 0..179
        hb, sb, vb = self.params.hist_bins
        for i, (x1, y1, x2, y2) in enumerate(_clip_boxes(inner, width, height)):
            crop = hsv[y1:y2, x1:x2].reshape(-1, 3)
            hist = cv2.calcHist([crop.reshape(-1, 1, 3)], [0, 1, 2], None, [hb, sb, vb], [0, 180, 0, 256, 0, 256])
            v = np.sqrt(hist.reshape(-1) / max(len(crop), 1))
            out[i] = v / max(float(np.linalg.norm(v)), 1e-12)
        return out


class CnnEmbedder:
    _MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
    _STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

    def __init__(self, params: EmbedderParams, device: str = "cpu") -> None:
        import torch
        import torchvision

        from stages.perception.detection import load_state_dict

        if params.weights is None:
            raise ValueError(
                "embedder 'cnn' needs params.embedder_weights: a local state dict of "
                f"torchvision {params.cnn_arch} (nothing is downloaded); or use embedder 'hist'"
            )
        builder = getattr(torchvision.models, params.cnn_arch, None)
        if builder is None:
            raise ValueError(f"embedder 'cnn': unknown torchvision architecture {params.cnn_arch!r}")
        model = builder(weights=None)
        load_state_dict(model, params.weights, what=f"embedder {params.cnn_arch}")
        self.dim = int(model.fc.in_features)
        model.fc = torch.nn.Identity()  # keep the global-average-pooled feature
        self.model = model.eval().to(device)
        self.device = device
        self.params = params
        self._torch = torch

    def __call__(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """image (H, W, 3) uint8 RGB, boxes (N, 4) xyxy px -> (N, D) float32."""
        import cv2
        torch = self._torch
        height, width = image.shape[:2]
        ch, cw = self.params.crop_size
        boxes = _clip_boxes(boxes, width, height)
        if not len(boxes):
            return np.zeros((0, self.dim), dtype=np.float32)
        crops = np.stack([cv2.resize(image[y1:y2, x1:x2], (cw, ch)) for x1, y1, x2, y2 in boxes])  # (N, ch, cw, 3)
        crops = (crops.astype(np.float32) / 255.0 - self._MEAN) / self._STD
        feats = []
        with torch.inference_mode():
            for s in range(0, len(crops), self.params.batch_size):
                x = torch.from_numpy(crops[s : s + self.params.batch_size]).permute(0, 3, 1, 2).to(self.device)
                feats.append(torch.nn.functional.normalize(self.model(x), dim=1).float().cpu().numpy())
        return np.concatenate(feats).astype(np.float32)  # (N, D)


def build_embedder(params: EmbedderParams, device: str = "cpu"):
    if params.kind == "hist":
        return HistEmbedder(params)
    if params.kind == "cnn":
        return CnnEmbedder(params, device)
    raise ValueError(f"unknown embedder {params.kind!r}; expected one of {EMBEDDERS}")
