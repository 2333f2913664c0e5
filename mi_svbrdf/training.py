"""What the two time-budgeted network trainings (the prior, the learned initializer) share: the
learning-rate schedule, a linear warm-up times a cosine over the wall-clock budget."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class LRSchedule:
    """Learning-rate fields of a training config (each training's config extends this)."""

    lr: float = 2e-3
    """Peak Adam learning rate."""
    lr_min_frac: float = 0.03
    """Final learning rate as a fraction of ``lr`` (cosine over the time budget)."""
    warmup_steps: int = 100
    """Linear warm-up steps."""

    def lr_at(self, step: int, frac: float) -> float:
        """The learning rate of step ``step`` (0-based) at the fraction ``frac`` of the budget."""
        cosine = 0.5 * (1 + math.cos(math.pi * frac))
        lr = self.lr * (self.lr_min_frac + (1 - self.lr_min_frac) * cosine)
        return lr * min(1.0, (step + 1) / self.warmup_steps)
