"""Action-guided self-distillation of the router from the dense teacher (paper Sec. 3.4).

- :mod:`~ac2vla_rl.distill.losses`: the losses, one named function each;
- :mod:`~ac2vla_rl.distill.student`: the student's differentiable relaxations of the gates;
- :mod:`~ac2vla_rl.distill.gather`: DAgger-style on-policy gathering with TorchRL collectors and
  the replay buffer of consecutive frames;
- :mod:`~ac2vla_rl.distill.trainer`: the resumable loop (:func:`distill`);
- :mod:`~ac2vla_rl.distill.report`: dense against routed in closed loop, ``metrics.json``,
  the summary, the loss plot and the Rerun recording.
"""

from ac2vla_rl.distill.losses import LossWeights
from ac2vla_rl.distill.trainer import DistillOptions, DistillResult, distill

__all__ = ["DistillOptions", "DistillResult", "LossWeights", "distill"]
