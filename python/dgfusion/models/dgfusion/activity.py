"""How busy DGFusion's instance modules are: how often the EIP / C-HIP / L-HIP of a sample are
non-empty, and their mean sizes (from ``model.last_matches`` after each forward).

With gamma above what the proposal heads score, every pair set stays empty and PGIE /
IGPE do nothing; training logs (``"instances"`` in ``log.jsonl`` step records) and
``dgfusion evaluate`` (``instance_activity`` in ``metrics.json``) report these figures
so that a run shows whether the dual-guided modules worked.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

PAIR_KINDS = ("eip", "c_hip", "l_hip")
# Counter layout: samples, lidar instances, camera instances, then (non-empty samples, pairs) per kind.
_SIZE = 3 + 2 * len(PAIR_KINDS)


@dataclass
class InstanceActivity:
    """Summed counts over the samples seen; :meth:`summary` turns them into rates and means."""

    counts: torch.Tensor = field(default_factory=lambda: torch.zeros(_SIZE, dtype=torch.float64))

    def update(self, matches) -> None:
        """Adds the ``SampleMatches`` of one forward (a list, one per sample)."""
        for m in matches or ():
            row = [1.0, float(len(m.lidar_centres)), float(len(m.camera_centres))]
            for kind in PAIR_KINDS:
                n = float(len(getattr(m, kind)))
                row += [float(n > 0), n]
            self.counts += torch.tensor(row, dtype=torch.float64)

    def add(self, other: "InstanceActivity") -> None:
        self.counts += other.counts

    @property
    def samples(self) -> int:
        return int(self.counts[0])

    def summary(self) -> dict[str, float]:
        """``samples``, ``lidar_instances`` / ``camera_instances`` (mean per sample) and per pair kind
        ``<kind>_nonempty`` (fraction of samples with at least one pair) and ``<kind>_mean``
        (mean pairs per sample); empty when no sample was seen."""
        n = self.samples
        if n == 0:
            return {}
        c = self.counts.tolist()
        out = {"samples": n, "lidar_instances": c[1] / n, "camera_instances": c[2] / n}
        for i, kind in enumerate(PAIR_KINDS):
            out[f"{kind}_nonempty"] = c[3 + 2 * i] / n
            out[f"{kind}_mean"] = c[4 + 2 * i] / n
        return out

    def format(self) -> str:
        """One line, e.g. ``EIP non-empty in 40% of 10 samples (mean 1.2), C-HIP ...``."""
        s = self.summary()
        if not s:
            return "instance modules: no sample seen"
        parts = [f"{kind.upper().replace('_', '-')} non-empty in {100 * s[f'{kind}_nonempty']:.0f}% (mean {s[f'{kind}_mean']:.2f})"
                 for kind in PAIR_KINDS]
        return (f"instance modules over {s['samples']} samples: " + ", ".join(parts)
                + f"; instances per sample: LiDAR {s['lidar_instances']:.2f}, camera {s['camera_instances']:.2f}")


def has_instance_modules(model) -> bool:
    """The model records instance pairs (DGFusion with its Instance Match Modules on)."""
    return hasattr(model, "last_matches") and getattr(getattr(model, "dg", None), "use_instance_match", False)
