"""Recipe: re-save a router with some routing options changed, nothing else.

The router's weights, config, teacher binding, hash calibration and distillation metadata stay
as they are (checked after saving); only the saved routing options given as flags after ``--``
(the evaluation command's flag names) change, and the metadata records it under ``reshipped``.

What it produced: the shipped router's saved ``hit_chunk="stored"`` (chosen on the selection
seeds 40000-40019 after distillation), re-saved in place over ``checkpoints/router.pt``, now
``ac2vla_rl/checkpoints/router.pt`` (the script that ran then is listed in
``experiments/README.md``)::

    python experiments/reship_router.py --router runs/router_v3/router.pt \\
        --out ac2vla_rl/checkpoints/router.pt -- --hit-chunk stored

``experiments/distill_router.py`` ends with the same step. Re-saving a shipped file changes its
digest, and the tables' store keys its rows on the digests: every stored row that uses the
file would run again.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import ac2vla_rl
from ac2vla_rl.cli import options_given, parse_options, run_cli
from ac2vla_rl.models.router import RouterConfig
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import RoutedVLAPolicy


@dataclass
class ReshipOptions:
    """Options of ``experiments/reship_router.py`` (flags after ``--``: the new options)."""

    router: str = field(
        default=str(ac2vla_rl.DEFAULT_ROUTER), metadata={"help": "router checkpoint to re-save"}
    )
    out: str = field(default="", metadata={"help": "where to save it (required)"})
    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "its dense teacher"}
    )
    method: str = field(
        default="", metadata={"help": "refuse a router whose routing method is not this"}
    )
    note: str = field(
        default="after distillation (weights unchanged)",
        metadata={"help": "what the metadata's reshipped entry says besides the change"},
    )


def routing_flags(flags: list[str]) -> dict[str, Any]:
    """The routing options that ``flags`` (``--hit-chunk stored`` ...) set, with their values."""
    given = options_given(RoutingConfig, flags)
    parsed = parse_options(RoutingConfig, flags)
    return {name: getattr(parsed, name) for name in sorted(given)}


def reship(
    teacher: str | Path,
    router: str | Path,
    out: str | Path,
    overrides: dict[str, Any],
    note: str,
    method: str = "",
) -> dict[str, Any]:
    """Save ``router`` (for ``teacher``) to ``out`` with the routing ``overrides`` (the
    metadata's ``reshipped`` entry: the changes, then ``note``); check that nothing else
    changed. Returns the routing options that changed."""
    if not overrides:
        raise ValueError("name the routing options to change after --, e.g. -- --hit-chunk stored")
    before = torch.load(router, weights_only=True)
    policy = RoutedVLAPolicy.from_checkpoint(teacher, router, **overrides)
    if method and policy.routing.method != method:
        raise ValueError(f"{router} routes with method {policy.routing.method!r}, not {method!r}")
    changes = ", ".join(f"routing.{k} set to {v!r}" for k, v in overrides.items())
    meta = {k: v for k, v in before["metadata"].items() if k != "hash"}
    meta["reshipped"] = f"{changes} {note}"
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    policy.save_router(out, metadata=meta)
    after = torch.load(out, weights_only=True)
    # a config saved before a field was added reads back with that field's default
    config = RouterConfig.from_dict
    assert config(after["config"]) == config(before["config"]), "the router config changed"
    assert after["teacher"] == before["teacher"], "the teacher binding changed"
    assert set(after["state_dict"]) == set(before["state_dict"])
    for k, v in before["state_dict"].items():
        assert torch.equal(after["state_dict"][k], v), k
    for k in ("mean", "std"):
        assert torch.equal(after["metadata"]["hash"][k], before["metadata"]["hash"][k])
    for k, v in overrides.items():
        assert after["routing"][k] == v, (k, after["routing"][k])
    old, new = before["routing"], after["routing"]
    others = {k for k in old if k not in overrides and new.get(k) != old[k]}
    assert not others, f"routing options changed that were not asked for: {sorted(others)}"
    return {k: new[k] for k in new if k in overrides and new[k] != old.get(k)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    i = argv.index("--") if "--" in argv else len(argv)
    opts = parse_options(ReshipOptions, argv[:i], description=__doc__.splitlines()[0])
    if not opts.out:
        raise ValueError("--out is required (re-saving a shipped file in place changes its digest)")
    note = f"{opts.note}: experiments/reship_router.py"
    overrides = routing_flags(argv[i + 1 :])
    changed = reship(opts.teacher, opts.router, opts.out, overrides, note, opts.method)
    print("saved", opts.out, "routing changes", changed, flush=True)
    return changed


if __name__ == "__main__":
    run_cli(main)
