"""Closed-loop evaluation: success rates with Wilson intervals, JSON summaries, the blind check,
and the method-comparison suite (:mod:`ac2vla_rl.eval.suite`)."""

from ac2vla_rl.eval.blind import BlindPolicy
from ac2vla_rl.eval.episode_log import EpisodeLog
from ac2vla_rl.eval.success import (
    episode_log_path,
    evaluate_success,
    make_eval_env,
    wilson_interval,
)
from ac2vla_rl.eval.suite import Setting, SuiteOptions, run_suite
from ac2vla_rl.eval.timing import PairedTimedPolicy, TimedPolicy

__all__ = [
    "BlindPolicy",
    "EpisodeLog",
    "PairedTimedPolicy",
    "Setting",
    "SuiteOptions",
    "TimedPolicy",
    "episode_log_path",
    "evaluate_success",
    "make_eval_env",
    "run_suite",
    "wilson_interval",
]
