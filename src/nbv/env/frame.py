"""The env's ``rgb_array`` frame for people: the scene, the classifier's view as an inset and its
probabilities as bars (numpy only: no fonts, no plotting library in the env's step path)."""

from __future__ import annotations

import numpy as np

#: bar colours: the predicted class, the true class (green; both: green), the others
PREDICTED, TRUE, OTHER = (40, 40, 40), (30, 150, 60), (170, 170, 170)


def compose_frame(
    scene: np.ndarray, view: np.ndarray, probabilities: np.ndarray, true_class: int
) -> np.ndarray:
    """``scene`` (S, S, 3) with ``view`` (the classifier's image) resized to a third of the side in
    the top-left corner, framed, and one bar per class along the bottom (height = probability)."""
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
    strip = max(8, size // 6)
    bar_w = max(1, (size - 4) // max(n, 1))
    frame[size - strip - 2 :] = 255
    predicted = int(np.argmax(probs)) if n else -1
    for k, p in enumerate(probs):
        top = size - 1 - int(round(p * (strip - 1)))
        left = 2 + k * bar_w
        colour = TRUE if k == true_class else PREDICTED if k == predicted else OTHER
        frame[top : size - 1, left : left + max(1, bar_w - 1)] = colour
    return frame
