"""Table 5.5's gated matching: each object and box used once, misses and phantoms counted."""

from __future__ import annotations

import numpy as np

from paper_figs.table5_5 import GATE, match


def test_gated_matching_counts_misses_and_phantoms():
    truth = np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]])
    boxes = np.array(
        [
            [0.05, 0, 0],  # object 0
            [0.10, 0, 0],  # also nearest object 0, but it is taken: a phantom
            [2.0, GATE + 0.01, 0],  # outside the gate of object 1: a phantom, object 1 missed
            [3.9, 0, 0],  # object 2
        ]
    )
    box, phantoms = match(truth, boxes)
    assert box.tolist() == [0, -1, 3]
    assert phantoms.tolist() == [1, 2]
    # the closest pair is taken first, whatever the order of the objects
    box, phantoms = match(truth[::-1], boxes)
    assert box.tolist() == [3, -1, 0] and phantoms.tolist() == [1, 2]
    # no boxes: every object missed
    box, phantoms = match(truth, np.zeros((0, 3)))
    assert box.tolist() == [-1, -1, -1] and len(phantoms) == 0
