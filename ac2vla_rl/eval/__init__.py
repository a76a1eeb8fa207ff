"""Closed-loop evaluation: success rates with Wilson intervals, JSON summaries, the blind check."""

from ac2vla_rl.eval.blind import BlindPolicy
from ac2vla_rl.eval.success import evaluate_success, make_eval_env, wilson_interval
from ac2vla_rl.eval.timing import TimedPolicy

__all__ = ["BlindPolicy", "TimedPolicy", "evaluate_success", "make_eval_env", "wilson_interval"]
