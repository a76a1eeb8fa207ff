"""The blind check: run a policy with its camera images zeroed.

Token pruning and cache reuse only mean something if the policy depends on what it sees
(docs/design.md, "Validity"). Evaluating a policy through :class:`BlindPolicy` must make its success
collapse; if it does not, the task's placement is too narrow for the result to mean anything.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ac2vla_rl.eval.wrapper import PolicyWrapper

__all__ = ["BlindPolicy"]


class BlindPolicy(PolicyWrapper):
    """Wraps a TensorDict policy so that it sees all-zero images.

    Keys: reads what the wrapped policy reads (``pixels`` and ``pixels_wrist`` replaced by
    zeros of the same shape and dtype, the caller's tensordict untouched); writes the wrapped
    policy's ``out_keys`` into the caller's tensordict.

    Args:
        policy: a TensorDict policy with ``in_keys``/``out_keys`` (e.g. ``DenseVLAPolicy``).
        image_keys: the image entries to zero.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from ac2vla_rl.eval import BlindPolicy
        >>> mean = TensorDictModule(lambda x: x.float().mean().reshape(1), ["pixels"], ["action"])
        >>> td = TensorDict({"pixels": torch.full((3, 4, 4), 255, dtype=torch.uint8)})
        >>> BlindPolicy(mean)(td)["action"], td["pixels"].max().item()
        (tensor([0.]), 255)
    """

    def __init__(
        self, policy: TensorDictModuleBase, image_keys: Sequence[str] = ("pixels", "pixels_wrist")
    ) -> None:
        super().__init__(policy)
        self.image_keys = tuple(image_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        blind = tensordict.copy()  # shallow: replacing entries leaves the caller's alone
        for key in self.image_keys:
            if key in blind.keys():
                blind.set(key, torch.zeros_like(blind.get(key)))
        out = self.policy(blind)
        for key in self.out_keys:
            tensordict.set(key, out.get(key))
        return tensordict
