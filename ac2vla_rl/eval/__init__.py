"""Closed-loop evaluation: success rates with Wilson intervals, JSON summaries."""

from ac2vla_rl.eval.success import evaluate_success, make_eval_env, wilson_interval

__all__ = ["evaluate_success", "make_eval_env", "wilson_interval"]
