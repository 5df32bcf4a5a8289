"""PNG writing (Pillow, which matplotlib already depends on)."""

from __future__ import annotations

from io import BytesIO
from pathlib import Path

import numpy as np

from nbv.io import atomic_write_bytes


def save_png(path: Path | str, image: np.ndarray) -> None:
    """Write a uint8 (H, W, 3) image as PNG, atomically."""
    from PIL import Image

    buf = BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
