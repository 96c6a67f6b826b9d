"""Test helper: write small videos whose pixels encode their frame number.

Each frame shows its frame number as BITS binary blocks (white = 1) along the
top row, so a decoded, resized frame can be read back and the test knows
exactly which source frame the pipeline picked.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

BITS = 14
BLOCK = 16  # px per bit block at the written size


def frame_image(n: int, width: int = 320, height: int = 180) -> np.ndarray:
    """(H, W, 3) uint8 image encoding n."""
    img = np.full((height, width, 3), 60, np.uint8)
    for b in range(BITS):
        if (n >> b) & 1:
            img[0:BLOCK, b * BLOCK:(b + 1) * BLOCK] = 255
        else:
            img[0:BLOCK, b * BLOCK:(b + 1) * BLOCK] = 0
    img[BLOCK * 2:, :, 1] = (n * 7) % 256  # some changing content below
    return img


def read_number(img: np.ndarray, src_width: int = 320, src_height: int = 180) -> int:
    """Frame number from an (H, W, 3) image that may be resized (any size)."""
    h, w = img.shape[:2]
    sx, sy = w / src_width, h / src_height
    y = int((BLOCK / 2) * sy)
    n = 0
    for b in range(BITS):
        x = int((b * BLOCK + BLOCK / 2) * sx)
        if img[y, x].mean() > 128:
            n |= 1 << b
    return n


def write_video(path, n_frames: int, fps=30, width: int = 320, height: int = 180,
                pts_ms=None, codec: str = "libx264", faststart: bool = False, gop: int = 30,
                preset: str = "ultrafast") -> None:
    """Write n_frames numbered frames. pts_ms (list of ints) makes a VFR file.

    preset "ultrafast" has no B-frames; "medium" reorders frames (B-frames).
    """
    import av

    options = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=options) as out:
        rate = Fraction(fps).limit_denominator(1001) if not isinstance(fps, Fraction) else fps
        stream = out.add_stream(codec, rate=rate)
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.options = {"g": str(gop), "preset": preset} if codec == "libx264" else {}
        if pts_ms is not None:
            stream.codec_context.time_base = Fraction(1, 1000)
        for i in range(n_frames):
            frame = av.VideoFrame.from_ndarray(frame_image(i, width, height), format="rgb24")
            if pts_ms is not None:
                frame.pts = int(pts_ms[i])
                frame.time_base = Fraction(1, 1000)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
