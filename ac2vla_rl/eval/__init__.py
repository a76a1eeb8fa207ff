"""Closed-loop evaluation: success rates with Wilson intervals, JSON summaries, the blind check."""

from ac2vla_rl.eval.blind import BlindPolicy
from ac2vla_rl.eval.success import evaluate_success, make_eval_env, wilson_interval

__all__ = ["BlindPolicy", "evaluate_success", "make_eval_env", "wilson_interval"]
