"""Which training samples an epoch sees: the paper's small-scale subsets and CBGS.

Subsets (of the *training* records, chosen deterministically, no seed):

- ``"full"``: every record.
- ``"mini"``: the records whose scene is in the official nuScenes ``mini_train`` scene
  list (:data:`dgfusion.data.nuscenes_splits.MINI_TRAIN`, 8 scenes, ~1.3 % of the training set;
  the paper's "mini"). A ``ValueError`` when none of those scenes is present.
- ``"10%"`` / ``"25%"``: the records sorted by ``(scene_name, timestamp, token)``, then
  every k-th one starting with the first (k = 10 / 4), so each scene keeps keyframes
  spread evenly over its length (ceil(n / k) records). The paper follows GraphAlign++
  without stating the rule; uniform temporal subsampling keeps every scene and class
  mix while thinning near-duplicate consecutive frames.

CBGS (class-balanced grouping and sampling, Zhu et al. 2019; mmdetection3d's
``CBGSDataset``): for each class c, ``S_c`` = indices of records holding at least one
box of class c (boxes with label -1, and with ``use_valid_flag`` boxes without points,
do not count); with ``f_c = |S_c| / sum_c' |S_c'|`` and the target fraction ``1/C``
(C = classes present), ``floor(|S_c| * (1/C) / f_c)`` (``sum |S_c'| / C`` up to float rounding,
so one fewer where that is a whole number, as in mmdetection3d) indices are drawn from ``S_c``
with replacement; the concatenation (class order, draws in draw order) is the epoch's
index list. Drawn once from ``numpy.random.default_rng(seed)``, so the same infos and
seed give the same list; classes with no sample are left out of ``C``.
"""

from __future__ import annotations

import numpy as np

from dgfusion.conventions import NUM_CLASSES
from dgfusion.data.nuscenes_splits import MINI_TRAIN

SUBSET_STRIDE = {"10%": 10, "25%": 4}


def subset_indices(infos: list[dict], subset: str) -> np.ndarray:
    """Indices (into ``infos``, ascending) of the records in ``subset`` (rules in the module docstring)."""
    n = len(infos)
    if subset == "full":
        return np.arange(n)
    if subset == "mini":
        keep = np.array([info["scene_name"] in set(MINI_TRAIN) for info in infos], dtype=bool)
        if not keep.any():
            raise ValueError("subset 'mini': none of the records is from a nuScenes mini_train scene")
        return np.flatnonzero(keep)
    if subset in SUBSET_STRIDE:
        order = sorted(range(n), key=lambda i: (infos[i]["scene_name"], float(infos[i]["timestamp"]), infos[i]["token"]))
        return np.sort(np.asarray(order[:: SUBSET_STRIDE[subset]], dtype=np.int64))
    raise ValueError(f"subset: expected one of 'full', 'mini', '10%', '25%', got {subset!r}")


def sample_classes(info: dict, use_valid_flag: bool = True) -> set[int]:
    """Labels (0-9) present in a record, counting only boxes that training keeps."""
    labels = np.asarray(info["gt_labels"], dtype=np.int64)
    keep = labels >= 0
    if use_valid_flag:
        keep &= np.asarray(info["valid_flag"], dtype=bool)
    return {int(c) for c in np.unique(labels[keep])}


def cbgs_indices(infos: list[dict], seed: int = 0, use_valid_flag: bool = True) -> np.ndarray:
    """CBGS resampled indices into ``infos`` (see the module docstring); int64."""
    per_class: list[list[int]] = [[] for _ in range(NUM_CLASSES)]
    for i, info in enumerate(infos):
        for c in sample_classes(info, use_valid_flag):
            per_class[c].append(i)
    total = sum(len(s) for s in per_class)
    present = [s for s in per_class if s]
    if not present:
        raise ValueError("cbgs: no record holds a box of the 10 classes")
    rng = np.random.default_rng(seed)
    target = 1.0 / len(present)
    drawn = [rng.choice(np.asarray(s), int(len(s) * (target / (len(s) / total)))) for s in present]  # mmdet3d's arithmetic
    return np.concatenate(drawn).astype(np.int64)
