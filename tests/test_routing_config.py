"""``RoutingConfig``: the tokens kept are a float share (``keep_ratio``) or a number of tokens
(``keep_count``), never an int ``keep_ratio``; a named axis the method does not have is refused.
"""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from ac2vla_rl.cli import parse_options
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models.cache import CacheState
from ac2vla_rl.models.compaction import keep_count, topk_mask
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import AXES, METHODS, RoutingConfig

INT_MESSAGE = (
    r"keep_ratio=1 is an int: keep_ratio is the share of the vision tokens kept, a float in "
    r"\(0, 1\] \(keep_ratio=1.0 keeps all\); for a number of tokens use keep_count=1"
)


# -- keep_ratio: a float share ------------------------------------------------------------------
def test_keep_ratio_1_is_refused_as_ambiguous():
    """``keep_ratio=1`` (an int: one token?) against ``1.0`` (every token): refused, with the
    message naming the float share and ``keep_count``."""
    with pytest.raises(ValueError, match=INT_MESSAGE):
        RoutingConfig(keep_ratio=1)
    with pytest.raises(ValueError, match=r"keep_ratio=0 is an int: .* use keep_count=0"):
        RoutingConfig(keep_ratio=0)


def test_an_int_count_above_1_still_counts_and_is_deprecated():
    with pytest.warns(FutureWarning, match=r"keep_ratio=25 is an int: .* use keep_count=25"):
        cfg = RoutingConfig(keep_ratio=25)
    assert cfg.keep == 25


@pytest.mark.parametrize("share", [1e-3, 0.2, 0.4, 0.5, 1.0])
def test_a_float_share_keeps_its_meaning(share):
    cfg = RoutingConfig(keep_ratio=share)
    assert cfg.keep == share and isinstance(cfg.keep, float)
    assert keep_count(100, cfg.keep) == keep_count(100, share)
    assert keep_count(100, RoutingConfig(keep_ratio=1.0).keep) == 100  # 1.0: every token


@pytest.mark.parametrize("bad", [1.5, 0.0, -0.2])
def test_a_share_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match=r"keep_ratio must be a ratio in \(0, 1\]"):
        RoutingConfig(keep_ratio=bad)


def test_a_keep_ratio_that_is_not_a_number_is_refused():
    with pytest.raises(TypeError, match=r"float share in \(0, 1\] \(a number of tokens: keep"):
        RoutingConfig(keep_ratio="0.4")


def test_the_keep_ratio_flag_parses_a_float():
    assert parse_options(RoutingConfig, ["--keep-ratio", "1"]).keep == 1.0  # all, not one
    assert parse_options(RoutingConfig, ["--keep-count", "25"]).keep == 25
    assert parse_options(RoutingConfig, ["--keep-count", "none"]).keep == 0.4


# -- keep_count: a number of tokens -------------------------------------------------------------
@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "7"])
def test_keep_count_must_be_an_int_of_at_least_one(bad):
    with pytest.raises(ValueError, match=r"keep_count must be an int number of tokens >= 1"):
        RoutingConfig(keep_count=bad)


def test_keep_is_the_count_when_set_else_the_share():
    assert RoutingConfig().keep == 0.4
    assert RoutingConfig(keep_count=7).keep == 7
    assert RoutingConfig(keep_ratio=0.3, keep_count=7).keep == 7  # the count replaces the share
    assert RoutingConfig(keep_count=7).replace(keep_count=None).keep == 0.4


def test_keep_count_keeps_that_many_tokens_through_compaction(tiny_config):
    n = tiny_config.n_vision
    for count in (1, 7, 25, n, n + 5):
        keep = RoutingConfig(mode="tokens", keep_count=count).keep
        assert keep_count(n, keep) == min(count, n)
        mask = topk_mask(torch.randn(3, n), keep)
        assert mask.sum(-1).tolist() == [min(count, n)] * 3


def _kept(routing: RoutingConfig, cfg) -> list[int]:
    """The vision tokens one routed step keeps per sample (the routed.py docstring's step)."""
    torch.manual_seed(0)
    routed = RoutedVLA(DenseVLA(cfg), routing=routing).eval()
    s = cfg.image_size
    with torch.no_grad():
        out = routed.step(
            torch.randint(0, 256, (2, 3, s, s), dtype=torch.uint8),
            torch.zeros(2, cfg.proprio_dim),
            torch.tensor([[0], [1]]),
            prev_action=torch.zeros(2, cfg.action_dim),
            delta_norm=torch.zeros(2, 1),
            step_count=torch.zeros(2, 1),
            cache=CacheState.empty(2, slots=4, dim=cfg.d_model),
        )
    return out.token_mask.sum(-1).tolist()


def test_a_routed_step_keeps_the_share(tiny_config):
    kept = _kept(RoutingConfig(mode="tokens", keep_ratio=0.3), tiny_config)
    assert kept == [keep_count(tiny_config.n_vision, 0.3)] * 2


def test_a_routed_step_keeps_exactly_keep_count_tokens(tiny_config):
    assert _kept(RoutingConfig(mode="tokens", keep_count=7), tiny_config) == [7, 7]


# -- serialisation: unchanged for a config without keep_count -----------------------------------
FIELDS = [f.name for f in dataclasses.fields(RoutingConfig)]


@pytest.mark.parametrize(
    "options",
    [{}, {"keep_ratio": 0.3, "tau_cache": 0.5, "method": "visual-only"}, {"mode": "tokens"}],
)
def test_to_dict_omits_an_unset_keep_count_and_the_default_reuse(options):
    cfg = RoutingConfig(**options)
    data = cfg.to_dict()
    new = ("keep_count", "reuse")  # fields added after routers were saved, at their defaults
    assert list(data) == [name for name in FIELDS if name not in new]
    assert data == {k: v for k, v in dataclasses.asdict(cfg).items() if k not in new}
    assert RoutingConfig.from_dict(data) == cfg


def test_a_set_keep_count_round_trips():
    cfg = RoutingConfig(mode="tokens", keep_count=25)
    assert cfg.to_dict()["keep_count"] == 25
    assert RoutingConfig.from_dict(cfg.to_dict()) == cfg
    assert RoutingConfig().replace(keep_count=25).keep == 25


# -- axes: only the method's ------------------------------------------------------------------
UNSUPPORTED = [(m, a) for m, has in METHODS.items() for a in AXES if a not in has]


@pytest.mark.parametrize(("method", "axis"), UNSUPPORTED)
def test_an_axis_the_method_does_not_have_is_refused(method, axis):
    has = ", ".join(METHODS[method])
    for mode in {axis, "+".join(a for a in AXES if a == axis or a in METHODS[method])}:
        with pytest.raises(ValueError) as err:
            RoutingConfig(method=method, mode=mode)
        message = str(err.value)
        assert f"method {method!r} has no {axis} axis (mode={mode!r})" in message
        assert f"its axes: {has}" in message


def test_every_missing_axis_is_named():
    with pytest.raises(ValueError, match=r"'static-layer-drop' has no cache or tokens axis"):
        RoutingConfig(method="static-layer-drop", mode="cache+tokens")


def _modes(method: str) -> list[tuple[str, frozenset[str]]]:
    """Every mode ``method`` accepts and the axes it turns on."""
    has = METHODS[method]
    out = [("dense", frozenset()), ("routed", frozenset(has))]
    for n in range(1, len(has) + 1):
        for combo in itertools.combinations(has, n):
            out.append(("+".join(combo), frozenset(combo)))
            out.append(("+".join(reversed(combo)), frozenset(combo)))
    return out


@pytest.mark.parametrize(
    ("method", "mode", "axes"), [(m, mode, axes) for m in METHODS for mode, axes in _modes(m)]
)
def test_every_mode_a_method_has_is_accepted(method, mode, axes):
    assert RoutingConfig(method=method, mode=mode).axes == axes
