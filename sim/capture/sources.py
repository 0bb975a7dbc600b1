"""Where frames come from: uploaded bytes, or a camera device / stream via cv2.VideoCapture."""

from __future__ import annotations

import time

import numpy as np

from sim.capture.errors import CaptureError

# Decoding refuses absurd sizes before allocating them (a small file can claim a huge image).
MAX_PIXELS = 40_000_000


def decode_image(data: bytes, field: str = "image") -> np.ndarray:
    """Encoded bytes (PNG, JPEG, BMP, TIFF, ...) -> (H, W, 3) BGR uint8 or (H, W) gray."""
    import cv2

    if not isinstance(data, bytes | bytearray | memoryview) or len(data) == 0:
        raise CaptureError(f"{field}: empty upload, expected an image file", field)
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        image = None
    if image is None:
        raise CaptureError(
            f"{field}: not a decodable image ({len(data)} bytes; expected PNG, JPEG, BMP or TIFF)",
            field,
        )
    if image.size > MAX_PIXELS * 4:
        raise CaptureError(f"{field}: image too large ({image.shape[1]}x{image.shape[0]})", field)
    if image.dtype == np.uint16:
        # 16-bit PNGs from machine-vision cameras: keep the top byte.
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise CaptureError(f"{field}: unsupported pixel type {image.dtype}", field)
    return image


def read_frames(source: int | str, n_frames: int = 5, timeout_s: float = 5.0) -> list[np.ndarray]:
    """Grab up to `n_frames` images from a device index or a stream / file URL.

    Raises CaptureError when the source cannot be opened or yields no frame within timeout_s.
    """
    import cv2

    if n_frames < 1:
        raise CaptureError("n_frames: must be >= 1", "n_frames")
    cap = cv2.VideoCapture(source)
    try:
        if not cap.isOpened():
            raise CaptureError(f"source: cannot open video source {source!r}", "source")
        frames: list[np.ndarray] = []
        deadline = time.monotonic() + timeout_s
        while len(frames) < n_frames and time.monotonic() < deadline:
            ok, image = cap.read()
            if not ok:
                break
            frames.append(image)
        if not frames:
            raise CaptureError(f"source: no frame from {source!r} within {timeout_s} s", "source")
        return frames
    finally:
        cap.release()
