"""The env's ``rgb_array`` frame for people: the scene, the classifier's view as an inset, its
probabilities as bars with each class's number and name, and a caption with the step, the
reward and the decision; a refused step is marked (a red border and the word), so that it is
not a frame identical to the one before. Text with Pillow's built-in font (no font files)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: bar colours: the predicted class, the true class (green; both: green), the others
PREDICTED, TRUE, OTHER = (40, 40, 40), (30, 150, 60), (170, 170, 170)
REFUSED = (200, 30, 30)


def _short(name: str) -> str:
    """``Object_05`` -> ``O5``, ``Distractor_12`` -> ``D12``: fits under a bar."""
    head, _, number = name.rpartition("_")
    return f"{head[:1]}{int(number)}" if number.isdigit() and head else name[:3]


def compose_frame(
    scene: np.ndarray,
    view: np.ndarray,
    probabilities: np.ndarray,
    true_class: int,
    class_names: Sequence[str] | None = None,
    caption: str = "",
    refused: bool = False,
) -> np.ndarray:
    """``scene`` (S, S, 3) with ``view`` (the classifier's image) resized to a third of the side in
    the top-left corner, framed, one bar per class along the bottom (height = probability) with
    the class's short name under it and its probability in % above it, ``caption`` at the top
    right, and with ``refused`` a red border and "REFUSED"."""
    from PIL import Image, ImageDraw

    frame = np.array(scene, dtype=np.uint8, copy=True)
    size = frame.shape[0]
    side = max(1, size // 3)
    rows = np.arange(side) * view.shape[0] // side  # nearest-neighbour resize to the inset
    cols = np.arange(side) * view.shape[1] // side
    inset = view[rows][:, cols]
    h, w = inset.shape[:2]
    frame[: h + 4, : w + 4] = 0
    frame[2 : h + 2, 2 : w + 2] = inset
    probs = np.clip(np.asarray(probabilities, dtype=np.float64), 0.0, 1.0)
    n = len(probs)
    text = size >= 160  # the built-in font is ~11 px: no text on small frames
    label_h = 12 if text else 0
    strip = max(8, size // 6)
    bar_w = max(1, (size - 4) // max(n, 1))
    bottom = size - 1 - label_h
    frame[bottom - strip - 14 :] = 255
    predicted = int(np.argmax(probs)) if n else -1
    for k, p in enumerate(probs):
        top = bottom - int(round(p * (strip - 1)))
        left = 2 + k * bar_w
        colour = TRUE if k == true_class else PREDICTED if k == predicted else OTHER
        frame[top:bottom, left : left + max(1, bar_w - 1)] = colour
    if refused:
        frame[:4], frame[-4:], frame[:, :4], frame[:, -4:] = REFUSED, REFUSED, REFUSED, REFUSED
    if not text:
        return frame
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    for k, p in enumerate(probs):
        left = 2 + k * bar_w
        top = bottom - int(round(p * (strip - 1)))
        if class_names is not None and k < len(class_names):
            draw.text((left, bottom + 1), _short(class_names[k]), fill=(0, 0, 0))
        draw.text((left, top - 12), f"{100 * p:.0f}", fill=(0, 0, 0))
    lines = [line for line in caption.splitlines() if line]
    if refused:
        lines.insert(0, "REFUSED: the arm cannot reach it; view unchanged")
    for i, line in enumerate(lines):
        x, y = w + 10, 4 + 13 * i
        box = draw.textbbox((x, y), line)
        draw.rectangle(box, fill=(255, 255, 255))
        draw.text((x, y), line, fill=REFUSED if refused and i == 0 else (0, 0, 0))
    return np.asarray(image, dtype=np.uint8).copy()
