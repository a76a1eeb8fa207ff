"""The losses of action-guided self-distillation (paper Sec. 3.4), one named function each.

``L = L_distill + L_reg + L_temp`` (eq. loss_total):

- ``L_distill`` (eq. loss_distill) = ``lambda_eps ||eps_stu - eps_tea||^2``
  (:func:`action_distill_loss`, both noise predictions on the same noisy chunk ``x_t`` and
  timestep ``t``) ``+ lambda_z D(z_stu, z_tea)`` (:func:`feature_distill_loss`);
- ``L_reg``: the token keep-ratio budget (:func:`token_budget_loss`), the executed-layer budget
  (:func:`layer_budget_loss`) and the supervision of the reuse gate (:func:`reuse_gate_loss`,
  labels from :func:`reuse_labels`);
- ``L_temp``: gate changes between consecutive steps (:func:`temporal_loss`);
- an addition to the paper, for a router with the token budget gate: its supervision
  (:func:`budget_gate_loss`, labels from :func:`budget_labels`), weighted ``lambda_full``.

:func:`total_loss` weighs them with one :class:`LossWeights`. Every term is a mean over samples
of a per-sample value, so a batch split across processes (DDP) averages to the same loss.

Examples:
    >>> import torch
    >>> from ac2vla_rl.distill.losses import LossWeights, total_loss
    >>> terms = {"eps": torch.tensor(0.5), "z": torch.tensor(0.1)}
    >>> round(total_loss(terms, LossWeights(lambda_eps=1.0, lambda_z=2.0)).item(), 6)
    0.7
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

__all__ = [
    "LossWeights",
    "action_distill_loss",
    "budget_gate_loss",
    "budget_labels",
    "feature_distill_loss",
    "flops_target_loss",
    "gripper_change_weights",
    "layer_budget_loss",
    "reuse_gate_loss",
    "reuse_labels",
    "temporal_loss",
    "token_budget_loss",
    "total_loss",
]


@dataclass
class LossWeights:
    """The weights of :func:`total_loss` (``L = L_distill + L_reg + L_temp``)."""

    #: lambda_eps: action distillation ||eps_stu - eps_tea||^2
    lambda_eps: float = field(default=1.0, metadata={"help": "weight of the action distillation"})
    #: lambda_z: feature distillation D(z_stu, z_tea)
    lambda_z: float = field(default=1.0, metadata={"help": "weight of the feature distillation"})
    #: token keep-ratio budget
    lambda_tokens: float = field(default=1.0, metadata={"help": "weight of the token budget"})
    #: executed-layer budget
    lambda_layers: float = field(default=1.0, metadata={"help": "weight of the layer budget"})
    #: reuse-gate supervision (binary cross-entropy)
    lambda_reuse: float = field(
        default=0.1, metadata={"help": "weight of the reuse-gate supervision"}
    )
    #: temporal smoothing of the gates
    lambda_temp: float = field(default=0.1, metadata={"help": "weight of the temporal smoothing"})
    #: supervision of the token budget gate (binary cross-entropy; a router with that head)
    lambda_full: float = field(
        default=0.1, metadata={"help": "weight of the token budget gate's supervision"}
    )
    #: the mean FLOPs share held to DistillOptions.flops_target (flops_target_loss)
    lambda_flops: float = field(
        default=10.0,
        metadata={"help": "weight of the FLOPs target (with --flops-target)"},
    )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _weighted_mean(values: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    if weights is None:
        return values.mean()
    w = weights.detach().to(values.dtype).reshape(values.shape)
    return (w * values).mean() / w.mean().clamp_min(1e-12)


def action_distill_loss(
    eps_student: torch.Tensor,
    eps_teacher: torch.Tensor,
    sample_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. loss_distill, first term: ``||eps_stu - eps_tea||^2``, the squared error of the two
    noise predictions on the same noisy chunk and timestep, averaged over the chunk's entries
    and the samples (``[B, H+1, A]`` each); with ``sample_weights`` ``[B]`` a weighted mean
    over the samples (:func:`gripper_change_weights`)."""
    err = (eps_student - eps_teacher.detach()).pow(2)
    if sample_weights is None:
        return err.mean()
    return _weighted_mean(err.flatten(1).mean(-1), sample_weights)


def feature_distill_loss(
    z_student: torch.Tensor, z_teacher: torch.Tensor, sample_weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. loss_distill, second term: ``D(z_stu, z_tea)``, the relative squared error
    ``||z_stu - z_tea||^2 / ||z_tea||^2`` per sample, averaged.

    Why this distance: the head reads ``z`` through a linear projection, so both direction and
    scale of ``z`` move the actions (a cosine distance would ignore the scale); dividing by the
    teacher's squared norm makes the term unitless, so its weight does not depend on the
    backbone's width or on the final LayerNorm's gains. ``sample_weights`` ``[B]``: a
    weighted mean over the samples.
    """
    return _weighted_mean(_relative_sq_error(z_student, z_teacher), sample_weights)


def _relative_sq_error(z: torch.Tensor, z_teacher: torch.Tensor) -> torch.Tensor:
    """``||z - z_tea||^2 / ||z_tea||^2`` per sample ``[B]`` (the teacher's side detached)."""
    z_teacher = z_teacher.detach()
    return (z - z_teacher).pow(2).sum(-1) / z_teacher.pow(2).sum(-1).clamp_min(1e-12)


def gripper_change_weights(
    chunks: torch.Tensor, prev_action: torch.Tensor, gain: float, horizon: int = 4
) -> torch.Tensor:
    """Per-frame weights ``[B]`` of the distillation terms: ``1 + gain`` on the frames where the
    teacher's chunk ``[B, H+1, A]`` turns the gripper (the sign of its last action entry in the
    first ``horizon`` steps differs from the previous action's ``[B, A]``), 1 elsewhere. These
    frames (grasp and release) are few and decide the episode.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.distill.losses import gripper_change_weights
        >>> chunks = torch.tensor([[[0.0, 0.0, 1.0]] * 5, [[0.0, 0.0, -1.0]] * 5])
        >>> gripper_change_weights(chunks, torch.tensor([[0.0, 0.0, -1.0]] * 2), 3.0).tolist()
        [4.0, 1.0]
    """
    if gain < 0:
        raise ValueError(f"gripper weight gain must be >= 0, got {gain}")
    grip = torch.sign(chunks[:, :horizon, -1])
    before = torch.sign(prev_action[:, -1:]).to(grip.dtype)
    turns = (grip != before).any(-1)
    return 1.0 + gain * turns.to(chunks.dtype)


def token_budget_loss(token_scores: torch.Tensor, keep_ratio: float) -> torch.Tensor:
    """``L_reg``'s token budget: ``(mean_i p_i - rho)^2`` per sample (``token_scores``
    ``[B, N_v]``, ``rho`` the keep ratio), averaged: the soft scores keep the share of tokens
    that inference keeps."""
    return (token_scores.mean(-1) - keep_ratio).pow(2).mean()


def layer_budget_loss(layer_probs: torch.Tensor, run_fraction: float) -> torch.Tensor:
    """``L_reg``'s layer budget: ``(mean_l p_l - r)^2`` per sample (``layer_probs`` ``[B, L]``,
    ``r`` the share of layers to execute), averaged."""
    return (layer_probs.mean(-1) - run_fraction).pow(2).mean()


def flops_target_loss(share: torch.Tensor, target: float) -> torch.Tensor:
    """The FLOPs budget on the mean (an addition to the paper's per-step budgets):
    ``(mean_b share_b - target)^2`` of the steps' expected FLOPs shares ``[B]``
    (:meth:`~ac2vla_rl.models.routed.RoutedVLA.expected_flops_share`), so that the router may
    spend more on one step and less on another as long as the mean holds the target."""
    return (share.float().mean() - float(target)).pow(2)


def reuse_labels(
    chunk_cached: torch.Tensor, chunk_fresh: torch.Tensor, tolerance: float
) -> torch.Tensor:
    """Reuse is *good* (1.0) where the teacher's action chunk from the cached ``z`` differs from
    its chunk from the fresh ``z`` of the same observation by less than ``tolerance`` (mean
    absolute difference over the chunk, same DDIM noise); ``[B, H+1, A]`` each -> ``[B, 1]``."""
    err = (chunk_cached - chunk_fresh).abs().mean(dim=(-2, -1))
    return (err < tolerance).to(chunk_fresh.dtype)[:, None]


def reuse_gate_loss(p_cache: torch.Tensor, good: torch.Tensor) -> torch.Tensor:
    """``L_reg``'s reuse-gate supervision: binary cross-entropy of ``p_cache`` ``[B, 1]`` against
    the good-reuse labels ``[B, 1]`` (:func:`reuse_labels`)."""
    return F.binary_cross_entropy(p_cache.clamp(1e-6, 1 - 1e-6), good.detach().to(p_cache.dtype))


def budget_labels(
    z_pruned: torch.Tensor, z_teacher: torch.Tensor, tolerance: float
) -> torch.Tensor:
    """The token budget gate's labels (an addition to the paper's ``L_reg``): 1.0 where the
    feature of the pruned step, ``z_pruned`` ``[B, d]`` (the hard top-k student), is farther
    from the dense teacher's ``z`` on the same frame than ``tolerance`` in relative squared
    error (:func:`feature_distill_loss`'s distance), so that step should keep every token;
    ``[B, 1]``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.distill.losses import budget_labels
        >>> z = torch.ones(2, 4)
        >>> budget_labels(z + torch.tensor([[0.1], [0.5]]), z, 0.02).tolist()
        [[0.0], [1.0]]
    """
    err = _relative_sq_error(z_pruned.detach(), z_teacher)
    return (err > tolerance).to(z_teacher.dtype)[:, None]


def budget_gate_loss(p_full: torch.Tensor, needs_full: torch.Tensor) -> torch.Tensor:
    """The token budget gate's supervision: binary cross-entropy of ``p_full`` ``[B, 1]``
    against :func:`budget_labels` ``[B, 1]``."""
    return F.binary_cross_entropy(
        p_full.clamp(1e-6, 1 - 1e-6), needs_full.detach().to(p_full.dtype)
    )


def temporal_loss(
    gates: dict[str, torch.Tensor | None], previous: dict[str, torch.Tensor | None]
) -> torch.Tensor:
    """``L_temp``: the squared change of each gate between consecutive steps of an episode
    (``gates`` at ``t``, ``previous`` at ``t - 1``; per gate the mean over its entries, summed
    over the gates that exist, averaged over samples)."""
    total = None
    for name, now in gates.items():
        before = previous.get(name)
        if now is None or before is None:
            continue
        term = (now - before).pow(2).flatten(1).mean(-1).mean()
        total = term if total is None else total + term
    if total is None:
        raise ValueError("temporal_loss needs at least one gate present at both steps")
    return total


def total_loss(terms: dict[str, torch.Tensor], weights: LossWeights) -> torch.Tensor:
    """Eq. loss_total: ``sum_k lambda_k L_k`` over the terms present (``"eps"``, ``"z"``,
    ``"tokens"``, ``"layers"``, ``"reuse"``, ``"temp"``, ``"full"``; weights
    ``LossWeights.lambda_<name>``)."""
    w = {k.removeprefix("lambda_"): v for k, v in weights.to_dict().items()}
    unknown = sorted(set(terms) - set(w))
    if unknown:
        raise ValueError(f"unknown loss terms {unknown}; accepted: {sorted(w)}")
    return sum(w[name] * value for name, value in terms.items())
