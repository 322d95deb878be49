"""The NYU-Depth v2 40-class vocabulary used by ScanNet.

ScanNet's ``*_vh_clean_2.labels.ply`` stores one nyu40 id per vertex (0 = unannotated).
Ids and order follow ScanNet's ``labelids_all.txt``; the names are written as natural text
(``floor mat``, ``other furniture``) because they are embedded by a text encoder.
Benchmark subsets (ScanNet20, Matterport21) are label sets (:mod:`.label_sets`,
``prepare --label-set``).
"""

from __future__ import annotations

import numpy as np

# nyu40 id -> natural-text name (ScanNet labelids_all.txt, ids 1..40)
NYU40_NAMES: dict[int, str] = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table",
    8: "door", 9: "window", 10: "bookshelf", 11: "picture", 12: "counter", 13: "blinds",
    14: "desk", 15: "shelves", 16: "curtain", 17: "dresser", 18: "pillow", 19: "mirror",
    20: "floor mat", 21: "clothes", 22: "ceiling", 23: "books", 24: "refrigerator",
    25: "television", 26: "paper", 27: "towel", 28: "shower curtain", 29: "box",
    30: "whiteboard", 31: "person", 32: "night stand", 33: "toilet", 34: "sink", 35: "lamp",
    36: "bathtub", 37: "bag", 38: "other structure", 39: "other furniture", 40: "other prop",
}

MAX_ID = 40


def label_set(present_ids: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Label names for the nyu40 ids that occur, and a lookup table nyu40 id -> label index.

    ``present_ids`` are the nyu40 ids found in a mesh (0 = unannotated is ignored). Returns
    ``(names, lut)`` with ``lut`` of length ``MAX_ID + 1``: ``lut[nyu40_id]`` is the index
    into ``names`` or -1. Names keep the id order.
    """
    present = {int(i) for i in np.unique(present_ids)}
    ids = [i for i in sorted(NYU40_NAMES) if i in present]
    lut = np.full(MAX_ID + 1, -1, np.int32)
    lut[ids] = np.arange(len(ids), dtype=np.int32)
    return [NYU40_NAMES[i] for i in ids], lut
