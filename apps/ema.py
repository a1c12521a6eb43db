"""An exponential moving average of the weights a run trains (`vldrive train --ema DECAY`).

Why: the mean of several forks of one part-trained run drives better than its members
(bench/results/candidates/c46_fork_soup.md: racetrack 7 of 9 laps against 3–5), but each fork
costs a second half of training. An average along the run's own path costs one fp32 copy of
the trained weights and one ``lerp`` a step.

Semantics, kept exact so that a run with the average and one without train the same weights:

* only the model's trainable floating-point parameters are averaged (not the training-only
  heads, not frozen parameters, not buffers: BatchNorm's running statistics are the live
  model's when the average is swapped in);
* the shadow starts as a copy of the weights when the average starts (step 0, or the step a
  resumed / forked run had reached without one), and update ``n`` (0-based) uses the decay
  ``min(decay, (1 + n) / (10 + n))``: the early updates follow the weights closely, so a short
  average is not dominated by the weights it started from;
* nothing here draws a random number or touches the optimizer: the trained weights are
  bit-for-bit those of the same run without it (``tests/test_train.py`` checks it).
"""
from __future__ import annotations

from contextlib import contextmanager

import torch

__all__ = ["WeightAverage"]


class WeightAverage:
    def __init__(self, named_params: list[tuple[str, torch.nn.Parameter]], decay: float,
                 shadow: dict[str, torch.Tensor] | None = None, updates: int = 0):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema: the decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.updates = int(updates)
        self._params = [(n, p) for n, p in named_params
                        if p.requires_grad and p.is_floating_point()]
        if shadow is None:
            shadow = {n: p.detach().float().clone() for n, p in self._params}
        missing = [n for n, _ in self._params if n not in shadow]
        if missing:
            raise ValueError(f"ema: the saved average lacks {len(missing)} trained "
                             f"parameter(s), e.g. {missing[0]!r}")
        self.shadow = {n: shadow[n] for n, _ in self._params}

    def rate(self) -> float:
        """The decay the next update uses."""
        n = self.updates
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self) -> None:
        d = self.rate()
        for n, p in self._params:
            # s ← d·s + (1 − d)·p
            self.shadow[n].lerp_(p.detach().float(), 1.0 - d)
        self.updates += 1

    @contextmanager
    def swapped_in(self):
        """The averaged weights in the model's parameters for the block (validation, export);
        the trained ones back afterwards, exactly."""
        saved = {n: p.detach().clone() for n, p in self._params}
        try:
            with torch.no_grad():
                for n, p in self._params:
                    p.copy_(self.shadow[n].to(p.dtype))
            yield
        finally:
            with torch.no_grad():
                for n, p in self._params:
                    p.copy_(saved[n])

    # --- trainer checkpoint (safetensors tensors + JSON fields, no pickle) -----------------
    def state_tensors(self, prefix: str = "ema/") -> dict[str, torch.Tensor]:
        return {prefix + n: s.contiguous() for n, s in self.shadow.items()}

    def state_meta(self) -> dict:
        return {"decay": self.decay, "updates": self.updates}

    @classmethod
    def from_state(cls, named_params, decay: float, tensors: dict[str, torch.Tensor],
                   meta: dict | None, prefix: str = "ema/") -> "WeightAverage":
        """The saved average when the checkpoint holds one (its update count kept, this
        run's decay), else a fresh one from the weights as they are now."""
        shadow = {k[len(prefix):]: v.clone() for k, v in tensors.items() if k.startswith(prefix)}
        if not shadow or not meta:
            return cls(named_params, decay)
        return cls(named_params, decay, shadow=shadow, updates=int(meta["updates"]))
