"""Record closed-loop episodes of a policy into Rerun, and replay stored rollouts.

What ``python -m ac2vla_rl.viz`` runs (see :mod:`ac2vla_rl.viz.__main__`):

- :func:`make_policy`: the shipped dense teacher (``mode="dense"``) or the routed policy in one of
  its modes (``"routed"``, ``"cache"``, ``"tokens"``, ``"layers"``), loaded from checkpoints;
- :func:`make_record_env`: the evaluation env (:func:`ac2vla_rl.eval.make_eval_env`) plus the
  :class:`~ac2vla_rl.transforms.CognitionCacheTransform` state a routed policy reads;
- :func:`record`: episodes of one or more modes into one recording (one entity-path prefix and
  viewer tab per mode when there are several; episode ``i`` of every mode starts at the same
  ``step``, with the same seed);
- :func:`save_rollout` / :func:`load_rollout` / :func:`replay`: a rollout stored as a memory-mapped
  TensorDict folder (``td.memmap(folder)``; a folder of such folders holds one per method) or a
  ``torch.save``'d TensorDict file (``.pt``), both read without unpickling anything
  (:mod:`ac2vla_rl.safe_load`), logged again with :func:`~ac2vla_rl.viz.log_rollout`.

Examples:
    >>> import os, tempfile, torch
    >>> from ac2vla_rl.models import VLAConfig
    >>> from ac2vla_rl.policy import DenseVLAPolicy
    >>> from ac2vla_rl.viz.record import record
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2,
    ...                 image_size=32)
    >>> policy = DenseVLAPolicy(config=cfg, seed=0)
    >>> out = os.path.join(tempfile.mkdtemp(), "run.rrd")
    >>> res = record("Lift", {"dense": policy}, episodes=1, out=out, max_steps=3)
    >>> res["dense"]["lengths"], os.path.exists(out)
    ([3], True)
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

import ac2vla_rl
from ac2vla_rl.eval.success import make_eval_env
from ac2vla_rl.models.routing import AXES, RoutingConfig, parse_axes
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.safe_load import load_tensordict_file, load_tensordict_folder
from ac2vla_rl.viz.rerun import RerunLogger, close_recording, log_rollout, open_recording

__all__ = [
    "MODES",
    "load_rollout",
    "make_policy",
    "default_replay_out",
    "make_record_env",
    "record",
    "record_episode",
    "replay",
    "save_rollout",
]

#: the accepted ``mode`` values: the dense teacher, and the routed policy's modes (the axes
#: may also be joined by ``"+"``, e.g. ``"tokens+layers"``; :func:`~ac2vla_rl.models.routed.parse_axes`)
MODES = ("dense", "routed", *AXES)


def _check_mode(mode: str) -> None:
    try:
        parse_axes(mode)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"unknown mode {mode!r}; accepted modes: {', '.join(MODES)} (the axes may be "
            "joined by '+', e.g. 'tokens+layers')"
        ) from err


def _prefixes(methods: list[str]) -> list[str | None]:
    """Entity-path prefixes of a recording's methods: none for one method, else the method
    names as path segments (``"tokens+layers"`` -> ``"tokens_layers"``)."""
    return [m.replace("+", "_") for m in methods] if len(methods) > 1 else [None]


def make_policy(
    mode: str = "dense",
    teacher: str | os.PathLike = ac2vla_rl.DEFAULT_TEACHER,
    router: str | os.PathLike | None = "default",
    *,
    routing: RoutingConfig | None = None,
    seed: int | None = 0,
    device: torch.device | str | None = None,
    **overrides: Any,
) -> TensorDictModuleBase:
    """The policy a recording runs: the dense teacher, or the routed policy in ``mode``.

    ``"dense"`` loads :class:`~ac2vla_rl.policy.DenseVLAPolicy` from ``teacher``; the other modes
    load :class:`~ac2vla_rl.policy.RoutedVLAPolicy` from ``teacher`` and the ``router``
    checkpoint (``"default"``: the shipped router for the shipped teacher; None: untrained), with ``routing`` (the router checkpoint's routing options when None) and then
    the :class:`~ac2vla_rl.models.routing.RoutingConfig` fields in ``overrides``
    (``keep_ratio=``, ``tau_cache=``, ...).

    Raises:
        ValueError: unknown ``mode``, or a ``router`` with ``mode="dense"``.

    Examples:
        >>> from ac2vla_rl.viz.record import make_policy
        >>> type(make_policy("dense")).__name__  # the shipped teacher
        'DenseVLAPolicy'
    """
    _check_mode(mode)
    if mode == "dense":
        if router not in (None, "default"):
            raise ValueError(
                f"a router checkpoint ({str(router)!r}) needs a routed mode "
                f"({', '.join(MODES[1:])}), not 'dense'"
            )
        return DenseVLAPolicy.from_checkpoint(teacher, seed=seed, device=device)
    return RoutedVLAPolicy.from_checkpoint(
        teacher, router, routing, mode=mode, seed=seed, device=device, **overrides
    )


def make_record_env(
    task: str | int, policy: Any, *, max_steps: int | None = None, **env_kwargs: Any
) -> EnvBase:
    """:func:`~ac2vla_rl.eval.make_eval_env` at the policy's image size, plus the policy's
    :class:`~ac2vla_rl.transforms.CognitionCacheTransform` when it reuses cognition features
    (``needs_cache``), as :func:`~ac2vla_rl.eval.evaluate_success` builds it.

    Examples:
        >>> from ac2vla_rl.models import VLAConfig
        >>> from ac2vla_rl.policy import DenseVLAPolicy
        >>> from ac2vla_rl.viz.record import make_record_env
        >>> policy = DenseVLAPolicy(config=VLAConfig(d_model=32, n_heads=2, n_layers=2,
        ...                                          head_width=32, head_heads=2))
        >>> env = make_record_env("Lift", policy, max_steps=2)
        >>> env.reset()["step_count"].shape, "cache" in env.reset().keys()
        (torch.Size([1]), False)
        >>> env.close()
    """
    config = getattr(policy, "config", None)
    image_size = getattr(config, "image_size", 84)
    env = make_eval_env(task, image_size=image_size, max_steps=max_steps, **env_kwargs)
    if getattr(policy, "needs_cache", False):
        env.append_transform(policy.cache_transform())
    return env


@torch.no_grad()
def record_episode(
    env: EnvBase,
    policy: Any,
    logger: RerunLogger | None,
    *,
    seed: int,
    start_step: int | None = None,
    keep: bool = False,
) -> dict[str, Any]:
    """Run one closed-loop episode (env and policy noise seeded ``seed``) up to the env's
    horizon, logging each step.

    Returns:
        ``{"success": bool, "length": int, "wall_s": float, "rollout": TensorDict [T] or None}``
        (the rollout, as ``env.rollout`` stacks it, when ``keep``).
    """
    env.set_seed(seed)
    if hasattr(policy, "reset_noise"):
        policy.reset_noise(seed)
    horizon = env.base_env.horizon
    task = getattr(env.base_env, "task", None)
    if logger is not None:
        logger.new_episode(getattr(task, "name", None), seed=seed, start_step=start_step)
    steps = []
    success = False
    length = 0
    start = time.perf_counter()
    td = env.reset()
    for _ in range(horizon):
        td = env.step(policy(td))
        length += 1
        if logger is not None:
            logger.log_step(td, event=_perturbation_text(env, td))
        if keep:
            steps.append(td)
        success = success or bool(td["next", "success"].any())
        if bool(td["next", "done"].any()):
            break
        td = step_mdp(td)
    if logger is not None and logger.in_episode:
        logger.end_episode(success)
    return {
        "success": success,
        "length": length,
        "wall_s": time.perf_counter() - start,
        "rollout": torch.stack(steps) if keep else None,
    }


def _perturbation_text(env: EnvBase, td: TensorDictBase) -> str | None:
    """The event text of a perturbed step (what the env's ``last_perturbation`` says), or None."""
    flag = td.get(("next", "perturbed"), None)
    if flag is None or not bool(flag.any()):
        return None
    event = getattr(env.base_env, "last_perturbation", None)
    if event is None or event.displacement is None:
        return None
    dx, dy, dz = (100.0 * float(v) for v in event.displacement)
    what = {"hinge": "door pushed back toward closed", "frame": "door moved"}.get(
        event.kind, "object displaced"
    )
    return (
        f"{what} at episode step {event.step}: {100.0 * event.distance:.1f} cm "
        f"(dx {dx:+.1f}, dy {dy:+.1f}, dz {dz:+.1f} cm)"
    )


def record(
    task: str | int,
    policies: Mapping[str, Any],
    *,
    episodes: int = 2,
    seed: int = 10_000,
    out: str | os.PathLike | None = "run.rrd",
    spawn: bool = False,
    max_steps: int | None = None,
    save_rollouts: str | os.PathLike | None = None,
    perturb: Any = None,
) -> dict[str, dict[str, Any]]:
    """Record ``episodes`` closed-loop episodes of each policy (by method name) into one recording.

    Episode ``i`` runs with seed ``seed + i`` for every method and starts at the same ``step``,
    so the methods line up in the viewer. With one method the entity paths are as documented in
    :mod:`ac2vla_rl.viz.rerun`; with several, each is prefixed by its method name.

    Args:
        task: registered task name or id.
        policies: method name -> policy (e.g. ``{"dense": ..., "routed": ...}``).

    Keyword Args:
        episodes: episodes per method.
        seed: base seed.
        out: the ``.rrd`` file to write (ignored when ``spawn``).
        spawn: open a viewer instead of writing a file.
        max_steps: episode step limit (the task's horizon when None).
        save_rollouts: also store each method's episodes (concatenated in time) as a memmapped
            TensorDict in ``save_rollouts/<method>`` (replay with :func:`replay`).
        perturb: the perturbed suite's object displacement (``None``/``"none"``: the standard
            suite; ``"default"``, ``"steps=A-B,cm=LO-HI"``, ...; see
            :func:`ac2vla_rl.envs.perturbation.resolve_perturbation`). The step at which the
            object moved is logged as an event (``events/perturbed``).

    Returns:
        method -> ``{"successes": [bool], "lengths": [int], "wall_s": float}``.
    """
    if not policies:
        raise ValueError("record needs at least one policy (method name -> policy)")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    from ac2vla_rl.envs.perturbation import resolve_perturbation

    perturbation = resolve_perturbation(task, perturb)  # raises on a bad perturb, early
    env_kwargs = {} if perturbation is None else {"perturb": perturbation}
    methods = list(policies)
    prefixes = _prefixes(methods)
    rec = open_recording(None if spawn else out, spawn=spawn, methods=prefixes)
    try:
        envs = {
            m: make_record_env(task, p, max_steps=max_steps, **env_kwargs)
            for m, p in policies.items()
        }
        loggers = {
            m: RerunLogger(rec, method=prefix) for m, prefix in zip(methods, prefixes, strict=True)
        }
        kept: dict[str, list[TensorDictBase]] = {m: [] for m in methods}
        results = {m: {"successes": [], "lengths": [], "wall_s": 0.0} for m in methods}
        for i in range(episodes):
            start_step = max(lg.step for lg in loggers.values())
            for m in methods:
                res = record_episode(
                    envs[m],
                    policies[m],
                    loggers[m],
                    seed=seed + i,
                    start_step=start_step,
                    keep=save_rollouts is not None,
                )
                results[m]["successes"].append(res["success"])
                results[m]["lengths"].append(res["length"])
                results[m]["wall_s"] += res["wall_s"]
                if res["rollout"] is not None:
                    kept[m].append(res["rollout"])
        for lg in loggers.values():
            lg.close()
        for env in envs.values():
            env.close()
        if save_rollouts is not None:
            for m in methods:
                save_rollout(torch.cat(kept[m]), Path(save_rollouts) / m)
    finally:
        close_recording(rec)
    return results


def save_rollout(rollout: TensorDictBase, folder: str | os.PathLike) -> Path:
    """Store a rollout as a memory-mapped TensorDict folder (``rollout.memmap(folder)``).

    Examples:
        >>> import os, tempfile, torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.viz.record import load_rollout, save_rollout
        >>> folder = save_rollout(TensorDict({"action": torch.zeros(3, 7)}, [3]),
        ...                       os.path.join(tempfile.mkdtemp(), "dense"))
        >>> load_rollout(folder)["rollout"]["action"].shape
        torch.Size([3, 7])
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise FileExistsError(f"{str(folder)!r} exists and is not empty; choose a new folder")
    rollout.memmap(folder)
    return folder


def load_rollout(path: str | os.PathLike) -> dict[str, TensorDictBase]:
    """Read stored rollouts: method name -> rollout TensorDict.

    Accepted: a memmapped TensorDict folder (``td.memmap(folder)``; method ``"rollout"``), a
    folder of such folders (one per method, named after it; what :func:`record` writes with
    ``save_rollouts``), or a ``torch.save``'d TensorDict file (``.pt``/``.pth``, read with ``weights_only=True``).
    Nothing is unpickled (:mod:`ac2vla_rl.safe_load`).

    Raises:
        FileNotFoundError: nothing at ``path``.
        ValueError: neither a memmapped TensorDict folder, a folder of them, nor a TensorDict
            file; or it holds pickled data or objects other than tensors and TensorDicts.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no rollout at {str(path)!r}")
    if path.is_dir():
        if (path / "meta.json").exists():
            return {"rollout": load_tensordict_folder(path, what="stored rollout")}
        subs = sorted(p for p in path.iterdir() if (p / "meta.json").exists())
        if subs:
            return {p.name: load_tensordict_folder(p, what="stored rollout") for p in subs}
        raise ValueError(
            f"{str(path)!r} is neither a memmapped TensorDict folder (td.memmap(folder), with a "
            "meta.json) nor a folder of them (one per method)"
        )
    if path.suffix not in (".pt", ".pth"):
        raise ValueError(
            f"{str(path)!r}: accepted rollout files are memmapped TensorDict folders or "
            "torch.save'd TensorDicts ending in .pt or .pth"
        )
    return {"rollout": load_tensordict_file(path, what="rollout file")}


def default_replay_out(path: str | os.PathLike) -> Path:
    """Where :func:`replay` writes by default: ``rollout.pt`` -> ``rollout.rrd``, a folder
    ``rollouts`` -> ``rollouts.rrd`` beside it."""
    path = Path(path)
    return path.with_suffix(".rrd") if path.is_file() else path.parent / f"{path.name}.rrd"


def replay(
    path: str | os.PathLike,
    *,
    out: str | os.PathLike | None = None,
    spawn: bool = False,
) -> dict[str, int]:
    """Log stored rollouts (see :func:`load_rollout`) into a recording: ``out`` or a viewer.

    Several methods (a folder of rollouts) go into one recording, one entity-path prefix and
    viewer tab each. Returns method -> number of logged steps.
    """
    rollouts = load_rollout(path)
    if out is None and not spawn:
        out = default_replay_out(path)
    prefixes = _prefixes(list(rollouts))
    rec = open_recording(None if spawn else out, spawn=spawn, methods=prefixes)
    try:
        return {
            m: log_rollout(td, rec, method=prefix).step
            for (m, td), prefix in zip(rollouts.items(), prefixes, strict=True)
        }
    finally:
        close_recording(rec)
