"""Wall time per stage of a routed step: :class:`StageTimer` (for the per-stage cost tables).

:class:`~ac2vla_rl.models.routed.RoutedVLA` calls ``timer.lap(stage)`` at the end of each stage
of :meth:`~ac2vla_rl.models.routed.RoutedVLA.step` when its ``timer`` attribute is set (None,
the default, costs one attribute test per stage). On CUDA pass ``sync=torch.cuda.synchronize``
so that each lap waits for the stage's kernels.

Examples:
    >>> from ac2vla_rl.models.stage_timer import StageTimer
    >>> timer = StageTimer()
    >>> timer.start(); timer.lap("a"); timer.lap("b"); timer.start(); timer.lap("a")
    >>> sorted(timer.totals), timer.counts["a"], timer.steps
    (['a', 'b'], 2, 2)
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable

__all__ = ["ROUTED_STAGES", "StageTimer"]

#: the stages of a routed step, in order (``RoutedVLA.step`` and ``RoutedVLA.backbone_z``)
ROUTED_STAGES = (
    "vision",  # vision tokens, instruction tokens (lines 1-3)
    "hash+lookup",  # the cache key and C.Get (lines 7-9)
    "router",  # the cache cue and the router's gates (lines 4-5)
    "masks",  # request/hit, TopKMask, BinGate, the sub-batch of misses
    "compaction",  # Compact, RoPEAlign, the sequence, cell bias, RoPE angles
    "gated blocks",  # the layer-gated backbone on the misses, final norm
    "scatter",  # z, masks and FLOPs back into the batch, hits
    "head",  # the DiT head's DDIM loop (hit_chunk "stored": misses only; a hit's stored chunk)
    "write_back",  # the cache write-back of z and its chunk (lines 17-18)
    "output",  # the step's record
)


class StageTimer:
    """Accumulates wall time per stage: :meth:`start` at the start of a step, :meth:`lap` at
    the end of each stage (the time since the previous lap or start goes to that stage).

    Args:
        sync: called before each reading (``torch.cuda.synchronize`` on CUDA); None on CPU.

    Attributes:
        totals: seconds per stage; counts: laps per stage; steps: :meth:`start` calls.
    """

    def __init__(self, sync: Callable[[], None] | None = None):
        self.sync = sync
        self.totals: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)
        self.steps = 0
        self._t = 0.0

    def _now(self) -> float:
        if self.sync is not None:
            self.sync()
        return time.perf_counter()

    def start(self) -> None:
        """A step begins."""
        self.steps += 1
        self._t = self._now()

    def lap(self, stage: str) -> None:
        """``stage`` ends now."""
        now = self._now()
        self.totals[stage] += now - self._t
        self.counts[stage] += 1
        self._t = now

    def mean_ms(self) -> dict[str, float]:
        """Milliseconds per step for each stage (total over :attr:`steps`)."""
        n = max(self.steps, 1)
        return {k: 1e3 * v / n for k, v in self.totals.items()}

    def reset(self) -> None:
        """Forget what was timed."""
        self.totals.clear()
        self.counts.clear()
        self.steps = 0
