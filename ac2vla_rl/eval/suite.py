"""The paper's tables on our suite: every method in closed loop on the same seeded episodes.

What ``python train/tables.py`` runs (:func:`run_suite`), phase by phase; each phase stores its
results under ``out/`` as it goes, and a rerun of the same command skips what is stored:

1. ``tune`` (:func:`tune_baselines`): each baseline's own knob (FastV's keep ratio and layer, the
   visual cache's hash bits, the static drop's layers; :func:`tuning_grids`) on the *selection*
   seeds, beside ``dense`` and ``ac2`` there. :func:`choose_setting` keeps the best selection
   success among the candidates whose FLOPs share is within ``share_tolerance`` of ``ac2``'s;
   when none is that cheap, among those within ``share_tolerance`` of the cheapest candidate.
   Ties go to the lower FLOPs share.
2. ``main`` (:func:`main_settings`): ``dense``, ``ac2`` (the shipped router, all three axes),
   the ablations ``ac2-no-cache`` (tau_cache 1.0), ``ac2-no-layers`` and ``ac2-no-tokens``, the
   tuned baselines and ``visual-only`` (a router without action-context inputs, distilled with
   the same recipe: ``results/visual_only/run.sh``) on the *reported* seeds.
3. ``sweeps`` (:func:`sweep_settings`): one axis at a time with the other two off (the paper's
   Table 5): keep ratio, layers run, tau_cache.
4. ``grid`` (:func:`grid_settings`): the full method over a keep-ratio x layers-run grid, for the
   Pareto frontier.
5. ``latency`` (:func:`measure_latency`): per-step policy latency of every setting above in one
   process, after a warm-up round, with the settings interleaved (round-robin, the order rotated
   each round): mean and p90 per step; the speed-up is the ratio of mean step times to dense's.
6. ``figure`` (:func:`figure4`): the paper's Figure 4 for one ``ac2`` episode (layer gates and
   cache hits over time, camera frames at a few steps) as a PNG, and the Rerun recording of the
   same episode.
7. ``report`` (:func:`build_results`, :func:`results_markdown`, :func:`pareto_plot`):
   ``results.json``, ``table.md`` and ``pareto.png`` from whatever is stored.

Episodes run in blocks (``block`` seeds of one setting and task), by a pool of ``workers``
spawned processes that keep their policies loaded. A block's result is written atomically to
``out/episodes/<setting>/<task>_<first seed>_<n>.json`` with the setting's spec (teacher and
router file hashes, routing options), so a killed run loses at most the blocks in flight, and a
changed setting is run again rather than mixed up with the old one. Blocks are ordered block,
then task, then setting, so the methods and tasks advance together: the progress bar's running
success per method compares like with like, and a run cut off after its first k blocks already
holds a balanced table of ``k * block`` episodes per method and task (``--episodes`` of that
count with ``--phases report`` reports it from the stored blocks).

Examples:
    >>> from ac2vla_rl.eval.suite import choose_setting, main_settings, paired_difference
    >>> [s.name for s in main_settings({})][:5]
    ['dense', 'ac2', 'ac2-no-cache', 'ac2-no-layers', 'ac2-no-tokens']
    >>> cands = {"a": {"success": 0.5, "flops_share": 0.30},
    ...          "b": {"success": 0.7, "flops_share": 0.60},
    ...          "c": {"success": 0.6, "flops_share": 0.35}}
    >>> choose_setting(cands, ac2_share=0.25, share_tolerance=0.15)
    'c'
    >>> d = paired_difference([True, True, False, False], [True, False, False, True])
    >>> d["diff"], d["episodes"]
    (0.0, 4)
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import warnings
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch

from ac2vla_rl.eval.episode_log import file_digest
from ac2vla_rl.eval.success import _run_episodes, wilson_interval
from ac2vla_rl.eval.timing import TimedPolicy
from ac2vla_rl.keys import CACHE_HIT, LAYER_MASK, POLICY_MS, TOKEN_MASK
from ac2vla_rl.models.routing import RoutingConfig

__all__ = [
    "PHASES",
    "NotStored",
    "Setting",
    "SuiteOptions",
    "build_results",
    "choose_setting",
    "figure4",
    "grid_settings",
    "main_settings",
    "measure_latency",
    "paired_difference",
    "pareto_front",
    "pareto_plot",
    "readme_table",
    "results_markdown",
    "run_settings",
    "run_suite",
    "sweep_settings",
    "tune_baselines",
    "tuning_grids",
    "write_readme_table",
]

#: the phases of :func:`run_suite`, in order
PHASES = ("tune", "main", "sweeps", "grid", "latency", "figure", "report")
#: the baselines whose knob is tuned on the selection seeds
BASELINES = ("fastv-style", "visual-similarity-cache", "static-layer-drop")
#: per-step statistics pooled over steps (the keys ``_run_episodes`` sums per episode)
STEP_STATS = ("flops_per_step", "cache_hit_rate", "tokens_kept", "layers_run", "latency_ms")


# -- settings ----------------------------------------------------------------------------------
@dataclass
class Setting:
    """One row of a table: a named policy on the suite's teacher.

    Attributes:
        name: the row's name (also its folder under ``out/episodes``).
        dense: the dense teacher (:class:`~ac2vla_rl.policy.DenseVLAPolicy`); otherwise a
            :class:`~ac2vla_rl.policy.RoutedVLAPolicy`.
        router: the routed policy's router file, ``"default"`` (the shipped router for the
            shipped teacher) or ``"none"`` (no trained router: the baselines).
        routing: :class:`~ac2vla_rl.models.routing.RoutingConfig` fields set over the router's
            saved options (``{"tau_cache": 1.0}``, ...).
        ensemble: CogACT adaptive ensembling.
    """

    name: str
    dense: bool = False
    router: str = "default"
    routing: dict[str, Any] = field(default_factory=dict)
    ensemble: bool = False

    def __post_init__(self) -> None:
        bad = sorted(set(self.routing) - set(RoutingConfig.__dataclass_fields__))
        if bad:
            raise ValueError(
                f"setting {self.name!r}: unknown routing options {bad}; accepted: "
                f"{', '.join(RoutingConfig.__dataclass_fields__)}"
            )
        if self.dense and self.routing:
            raise ValueError(f"setting {self.name!r}: the dense teacher takes no routing options")

    def build(
        self, teacher: str | os.PathLike, *, device: str = "cpu", compile: bool = False
    ) -> Any:
        """The policy (seeded 0; each episode reseeds its noise); ``compile`` runs it through
        compiled graphs (``torch.compile``)."""
        from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

        kw = dict(ensemble=self.ensemble, device=device, seed=0, compile=compile)
        if self.dense:
            return DenseVLAPolicy.from_checkpoint(teacher, **kw)
        return RoutedVLAPolicy.from_checkpoint(teacher, self.router, **kw, **self.routing)

    def spec(self, teacher: str | os.PathLike) -> dict[str, Any]:
        """What the results depend on: the teacher's and router's file hashes, the options."""
        from ac2vla_rl.policy.routed import resolve_router

        router = None if self.dense else resolve_router(self.router, teacher)
        return {
            "name": self.name,
            "dense": self.dense,
            "teacher": file_digest(teacher),
            "router": file_digest(router),
            "routing": dict(sorted(self.routing.items())),
            "ensemble": self.ensemble,
        }


def _knob_name(method: str, knobs: Mapping[str, Any]) -> str:
    """``"fastv-style[keep_ratio=0.4,fastv_layer=2]"``."""
    parts = []
    for k, v in knobs.items():
        v = "-".join(str(i) for i in v) if isinstance(v, (list, tuple)) else v
        parts.append(f"{k}={v}")
    return f"{method}[{','.join(parts)}]"


def tuning_grids(n_layers: int = 6) -> dict[str, list[dict[str, Any]]]:
    """Each baseline's candidate knobs (the ``routing`` options of its setting), for a teacher
    of ``n_layers`` layers.

    - ``fastv-style``: keep ratio {0.2, 0.4} x full layers before ranking {1, 2};
    - ``visual-similarity-cache``: hash bits {4, 8, 16}; a hit is served like ``ac2``'s (the
      stored chunk, advanced; a feature serves at most 3 steps), so only the key differs;
    - ``static-layer-drop``: the layers skipped, {L-1}, {L-2}, {L-3, L-2} (of 0..L-1: {5}, {4},
      {3, 4} for the shipped six-layer teacher).
    """
    L = n_layers
    if L < 3:
        raise ValueError(f"the static-drop candidates need a teacher of >= 3 layers, got {L}")
    cache_serving = {"hit_chunk": "stored", "cache_max_age": 3}
    return {
        "fastv-style": [
            {"keep_ratio": k, "fastv_layer": layer} for k in (0.2, 0.4) for layer in (1, 2)
        ],
        "visual-similarity-cache": [{"similarity_bits": b, **cache_serving} for b in (4, 8, 16)],
        "static-layer-drop": [{"static_drop": d} for d in ([L - 1], [L - 2], [L - 3, L - 2])],
    }


def baseline_setting(method: str, knobs: Mapping[str, Any], name: str | None = None) -> Setting:
    """A baseline (no router) with its knobs."""
    return Setting(
        name or _knob_name(method, knobs), router="none", routing={"method": method, **knobs}
    )


def main_settings(
    tuned: Mapping[str, Mapping[str, Any]],
    *,
    router: str = "default",
    visual_only_router: str = "results/visual_only/router.pt",
    n_layers: int = 6,
) -> list[Setting]:
    """The rows of the main table: dense, ac2, its three ablations, the baselines (with the
    ``tuned`` knobs; a baseline missing from ``tuned`` gets its first grid candidate),
    visual-only and chunk-stride at :data:`MAIN_STRIDES`."""
    grids = tuning_grids(n_layers)
    rows = [
        Setting("dense", dense=True),
        Setting("ac2", router=router),
        Setting("ac2-no-cache", router=router, routing={"tau_cache": 1.0}),
        Setting("ac2-no-layers", router=router, routing={"mode": "cache+tokens"}),
        Setting("ac2-no-tokens", router=router, routing={"mode": "cache+layers"}),
    ]
    for method in BASELINES:
        rows.append(baseline_setting(method, tuned.get(method, grids[method][0]), name=method))
    rows.append(Setting("visual-only", router=visual_only_router))
    rows += [chunk_stride_setting(k) for k in MAIN_STRIDES]
    return rows


#: the chunk-stride rows of the main table (``chunk-stride-4``, ``chunk-stride-8``)
MAIN_STRIDES = (4, 8)


def chunk_stride_setting(stride: int, name: str | None = None) -> Setting:
    """The dense teacher re-planning every ``stride`` steps, its chunk executed open loop in
    between (``chunk-stride-K``; no router)."""
    routing = {"method": "chunk-stride", "stride": int(stride)}
    return Setting(name or f"chunk-stride-{int(stride)}", router="none", routing=routing)


def _router_missing(s: Setting) -> bool:
    """A routed setting naming a router file that is not there."""
    return not s.dense and s.router not in ("default", "none") and not Path(s.router).is_file()


#: the sweeps' values (the paper's Table 5)
SWEEPS: dict[str, tuple[float, ...]] = {
    "keep_ratio": (0.2, 0.3, 0.4, 0.6, 0.8),
    "layers_run": (3, 4, 5, 6),
    "tau_cache": (0.0, 0.05, 0.1, 0.2, 0.3, 0.4),
    "stride": (1, 2, 4, 8, 12),
}
#: the sweeps that run on the perturbed suite too
PERTURBED_SWEEPS = ("stride",)
#: the suites: the standard tasks, and the same with a seeded mid-episode disturbance
SUITES = ("standard", "perturbed")


def sweep_settings(
    n_layers: int, *, router: str = "default", sweeps: Mapping[str, Sequence[float]] = SWEEPS
) -> dict[str, list[tuple[float, Setting]]]:
    """Axis -> ``(value, setting)``: the ``ac2`` router with one axis on and the other two off
    (``mode`` ``"tokens"``, ``"layers"`` or ``"cache"``). Layers run ``n`` means
    ``num_layers_skipped = n_layers - n`` on every step. The ``stride`` axis is chunk-stride
    (no router) re-planning every ``K`` steps."""
    out: dict[str, list[tuple[float, Setting]]] = {}
    for axis, values in sweeps.items():
        rows = []
        for v in values:
            if axis == "keep_ratio":
                routing = {"mode": "tokens", "keep_ratio": float(v)}
            elif axis == "layers_run":
                if not 1 <= int(v) <= n_layers:
                    raise ValueError(f"layers_run {v} is outside 1..{n_layers}")
                routing = {"mode": "layers", "num_layers_skipped": n_layers - int(v)}
            elif axis == "tau_cache":
                routing = {"mode": "cache", "tau_cache": float(v)}
            elif axis == "stride":
                rows.append((v, chunk_stride_setting(int(v), name=f"sweep-stride={int(v)}")))
                continue
            else:
                raise ValueError(
                    f"unknown sweep axis {axis!r}; accepted: keep_ratio, layers_run, tau_cache, "
                    "stride"
                )
            rows.append((v, Setting(f"sweep-{axis}={v}", router=router, routing=routing)))
        out[axis] = rows
    return out


def grid_settings(
    n_layers: int,
    keeps: Sequence[float] = (0.2, 0.3, 0.4, 0.6, 0.8),
    layers: Sequence[int] = (3, 4, 5, 6),
    *,
    router: str = "default",
) -> list[tuple[float, int, Setting]]:
    """``(keep ratio, layers run, setting)``: the full ``ac2`` method (all three axes) at each
    keep ratio and a forced layer count, for the Pareto frontier."""
    rows = []
    for k in keeps:
        for n in layers:
            if not 1 <= int(n) <= n_layers:
                raise ValueError(f"layers run {n} is outside 1..{n_layers}")
            routing = {"keep_ratio": float(k), "num_layers_skipped": n_layers - int(n)}
            rows.append(
                (float(k), int(n), Setting(f"grid-k{k}-l{n}", router=router, routing=routing))
            )
    return rows


# -- running episodes --------------------------------------------------------------------------
_WORKER_POLICIES: dict[str, Any] = {}


def _worker_block(
    setting: Setting,
    teacher: str,
    task: str,
    indices: list[int],
    seed: int,
    env_options: dict[str, Any],
    threads: int,
) -> list[tuple[bool, int, dict[str, float]]]:
    """One block of episodes in a worker, its policies kept loaded (a few at a time)."""
    torch.set_num_threads(threads)
    key = json.dumps(asdict(setting), sort_keys=True)
    if key not in _WORKER_POLICIES:
        if len(_WORKER_POLICIES) >= 16:
            _WORKER_POLICIES.pop(next(iter(_WORKER_POLICIES)))
        _WORKER_POLICIES[key] = setting.build(teacher)
    policy = _WORKER_POLICIES[key]
    env_options = dict(env_options, image_size=policy.config.image_size)
    return _run_episodes(policy, task, indices, seed, env_options)


def perturbation_spec(task: str, perturb: Any) -> dict[str, Any] | None:
    """The disturbance ``perturb`` gives ``task``, as a plain dict (a stored block's spec holds
    it, so a block run under other default windows or distances runs again)."""
    from ac2vla_rl.envs.perturbation import resolve_perturbation

    p = resolve_perturbation(task, perturb)
    return (
        None
        if p is None
        else {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(p).items()}
    )


def _atomic_json(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=," else "_" for c in name)


class _Progress:
    """One bar over a phase's episodes, its postfix the running success of each setting."""

    def __init__(self, label: str | None, total: int, names: Sequence[str]):
        self.bar = None
        self.done = {n: [0, 0] for n in names}
        if label:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=label)

    def add(self, name: str, successes: Sequence[bool]) -> None:
        self.done[name][0] += sum(bool(s) for s in successes)
        self.done[name][1] += len(successes)
        if self.bar is not None:
            self.bar.update(len(successes))
            self.bar.set_postfix_str(
                " ".join(f"{n} {k}/{m}" for n, (k, m) in self.done.items() if m), refresh=True
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_settings(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    episodes: int,
    seed: int,
    *,
    teacher: str | os.PathLike,
    out: str | os.PathLike,
    block: int = 10,
    workers: int = 1,
    max_steps: int | None = None,
    progress: str | None = None,
    stored_only: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Every setting on episodes ``seed .. seed + episodes - 1`` of every task (module docstring:
    blocks, resuming, order). With ``stored_only``, nothing runs: :class:`NotStored` is raised
    when a block is not stored. ``env_kwargs`` go to every env (``{"perturb": "default"}``: the
    perturbed suite) and into every block's spec.

    Returns:
        setting name -> task -> ``{"seeds", "success": [bool], "lengths": [int], "stats":
        [{stat: sum over the episode's steps}]}``, episodes in seed order.
    """
    if episodes < 1 or block < 1 or workers < 1:
        raise ValueError(
            f"episodes, block and workers must be >= 1, got {episodes}, {block}, {workers}"
        )
    names = [s.name for s in settings]
    if len(set(names)) != len(names):
        raise ValueError(f"setting names must be unique, got {names}")
    teacher = str(teacher)
    specs = {s.name: s.spec(teacher) for s in settings}
    env_options = {"pixels": True, "max_steps": max_steps, **(env_kwargs or {})}
    blocks = [list(range(b, min(b + block, episodes))) for b in range(0, episodes, block)]
    units: dict[tuple[str, str, int], dict[str, Any]] = {}
    todo = []
    for b in blocks:
        for task in tasks:
            for s in settings:
                path = (
                    Path(out) / "episodes" / _slug(s.name) / f"{task}_{seed + b[0]}_{len(b)}.json"
                )
                spec = {
                    **specs[s.name],
                    "task": task,
                    "seeds": [seed + i for i in b],
                    **env_options,
                }
                if "perturb" in env_options:  # what the spec names for this task, resolved
                    spec["perturb"] = perturbation_spec(task, env_options["perturb"])
                old = _read_json(path)
                if old is not None and old.get("spec") == spec:
                    units[(s.name, task, b[0])] = old
                else:
                    todo.append((s, task, b, path, spec))
    if stored_only and todo:
        raise NotStored(f"{len(todo)} blocks of episodes are not stored under {out}")
    bar = _Progress(progress, sum(len(u[2]) for u in todo), names)

    def finish(s, task, b, path, spec, res):
        unit = {
            "spec": spec,
            "success": [r[0] for r in res],
            "lengths": [r[1] for r in res],
            "stats": [r[2] for r in res],
        }
        _atomic_json(unit, path)
        units[(s.name, task, b[0])] = unit
        bar.add(s.name, unit["success"])

    try:
        if workers == 1:
            for s, task, b, path, spec in todo:
                finish(
                    s, task, b, path, spec, _worker_block(s, teacher, task, b, seed, env_options, 1)
                )
        elif todo:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                pending, queue = {}, list(todo)
                while queue or pending:
                    while queue and len(pending) < 2 * workers:  # keep the order: submit lazily
                        u = queue.pop(0)
                        args = (u[0], teacher, u[1], u[2], seed, env_options, 1)
                        pending[pool.submit(_worker_block, *args)] = u
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        finish(*pending.pop(fut), fut.result())
    finally:
        bar.close()
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for s in settings:
        results[s.name] = {}
        for task in tasks:
            parts = [units[(s.name, task, b[0])] for b in blocks]
            results[s.name][task] = {
                "seeds": [seed + i for b in blocks for i in b],
                "success": [x for p in parts for x in p["success"]],
                "lengths": [x for p in parts for x in p["lengths"]],
                "stats": [x for p in parts for x in p["stats"]],
            }
    return results


# -- summaries ---------------------------------------------------------------------------------
def paired_difference(a: Sequence[bool], b: Sequence[bool], z: float = 1.959964) -> dict[str, Any]:
    """``a`` minus ``b`` on the same episodes: the mean of the per-episode differences and its
    normal-approximation 95% interval (from the differences' standard deviation)."""
    if len(a) != len(b):
        raise ValueError(f"paired episodes differ in number: {len(a)} and {len(b)}")
    d = [float(x) - float(y) for x, y in zip(a, b, strict=True)]
    n = len(d)
    mean = sum(d) / n if n else 0.0
    sd = statistics.stdev(d) if n > 1 else 0.0
    half = z * sd / math.sqrt(n) if n else 0.0
    return {"diff": mean, "ci95": [mean - half, mean + half], "episodes": n}


def _summarise(runs: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Success (Wilson interval) and the per-step means of the stats over all steps."""
    success = [x for r in runs for x in r["success"]]
    lengths = [x for r in runs for x in r["lengths"]]
    stats = [x for r in runs for x in r["stats"]]
    k, n = sum(success), len(success)
    out: dict[str, Any] = {
        "successes": k,
        "episodes": n,
        "success": k / n if n else float("nan"),
        "success_ci": list(wilson_interval(k, n)),
        "mean_length": sum(lengths) / n if n else float("nan"),
    }
    steps = sum(lengths)
    for name in STEP_STATS:
        key = "flops" if name == "flops_per_step" else name
        if name == "latency_ms":
            key = "closed_loop_latency_ms"  # in the workers, not interleaved: for reference
        have = [(st[name], ln) for st, ln in zip(stats, lengths, strict=True) if name in st]
        if have:
            out[key] = sum(v for v, _ in have) / max(sum(ln for _, ln in have), 1)
        elif name in ("cache_hit_rate",):
            out[key] = 0.0
    out["steps"] = steps
    if any("perturbed_steps" in st for st in stats):  # episodes whose object was displaced
        out["perturbed_episodes"] = sum(st.get("perturbed_steps", 0.0) > 0 for st in stats)
    return out


def _method_summary(
    runs: Mapping[str, Mapping[str, Any]],
    dense: Mapping[str, Mapping[str, Any]] | None,
    ref: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Pooled and per-task summary of one setting's runs (task -> run), with the FLOPs share
    and the paired difference against ``dense`` (and against ``ref``, e.g. ``ac2``)."""

    def one(rs: list, ds: list | None, fs: list | None) -> dict[str, Any]:
        out = _summarise(rs)
        out["episode_success"] = [x for r in rs for x in r["success"]]
        if ds is not None:
            d = _summarise(ds)
            out["flops_share"] = out["flops"] / d["flops"] if "flops" in out else float("nan")
            out["paired_vs_dense"] = paired_difference(
                out["episode_success"], [x for r in ds for x in r["success"]]
            )
        if fs is not None:
            out["paired_vs_ac2"] = paired_difference(
                out["episode_success"], [x for r in fs for x in r["success"]]
            )
        return out

    tasks = list(runs)
    pooled = one(
        [runs[t] for t in tasks],
        None if dense is None else [dense[t] for t in tasks],
        None if ref is None else [ref[t] for t in tasks],
    )
    pooled["per_task"] = {
        t: one(
            [runs[t]],
            None if dense is None else [dense[t]],
            None if ref is None else [ref[t]],
        )
        for t in tasks
    }
    return pooled


def choose_setting(
    candidates: Mapping[str, Mapping[str, float]], ac2_share: float, share_tolerance: float = 0.15
) -> str:
    """The tuned knob (module docstring): the best ``success`` among the candidates whose
    ``flops_share`` is at most ``ac2_share + share_tolerance``; when there is none, among those
    within ``share_tolerance`` of the cheapest candidate; ties go to the lower FLOPs share."""
    if not candidates:
        raise ValueError("choose_setting needs at least one candidate")
    eligible = {
        n: c for n, c in candidates.items() if c["flops_share"] <= ac2_share + share_tolerance
    }
    if not eligible:
        cheapest = min(c["flops_share"] for c in candidates.values())
        eligible = {
            n: c for n, c in candidates.items() if c["flops_share"] <= cheapest + share_tolerance
        }
    return max(eligible, key=lambda n: (eligible[n]["success"], -eligible[n]["flops_share"]))


# -- options -----------------------------------------------------------------------------------
@dataclass
class SuiteOptions:
    """Options of :func:`run_suite` (and of ``train/tables.py``, one flag each)."""

    teacher: str = field(default="", metadata={"help": "dense teacher (empty: the shipped one)"})
    router: str = field(
        default="default", metadata={"help": "ac2 router file (default: the shipped router)"}
    )
    visual_only_router: str = field(
        default="results/visual_only/router.pt",
        metadata={"help": "the visual-only router (results/visual_only/run.sh distils it)"},
    )
    out: str = field(default="runs/tables", metadata={"help": "output folder (resumable)"})
    tasks: list[str] = field(
        default_factory=lambda: ["Lift", "Stack", "PickPlaceCan", "Door"],
        metadata={"help": "tasks"},
    )
    episodes: int = field(default=50, metadata={"help": "main table: episodes per task"})
    seed: int = field(default=10_000, metadata={"help": "reported seeds start here"})
    selection_seed: int = field(
        default=40_000, metadata={"help": "selection seeds (baseline tuning) start here"}
    )
    tune_episodes: int = field(default=10, metadata={"help": "tuning: episodes per task"})
    share_tolerance: float = field(
        default=0.15,
        metadata={"help": "tuning: FLOPs share allowed above ac2's (or the cheapest candidate's)"},
    )
    sweep_episodes: int = field(default=20, metadata={"help": "sweeps: episodes per task"})
    grid_episodes: int = field(default=10, metadata={"help": "Pareto grid: episodes per task"})
    sweep_keeps: list[float] = field(
        default_factory=lambda: list(SWEEPS["keep_ratio"]),
        metadata={"help": "keep-ratio sweep (tokens only)"},
    )
    sweep_layers: list[int] = field(
        default_factory=lambda: list(SWEEPS["layers_run"]),
        metadata={"help": "layers-run sweep (layers only)"},
    )
    sweep_taus: list[float] = field(
        default_factory=lambda: list(SWEEPS["tau_cache"]),
        metadata={"help": "tau_cache sweep (cache only)"},
    )
    sweep_strides: list[int] = field(
        default_factory=lambda: list(SWEEPS["stride"]),
        metadata={"help": "chunk-stride sweep: re-plan every K steps (both suites)"},
    )
    suites: list[str] = field(
        default_factory=lambda: list(SUITES),
        metadata={
            "help": "suites: standard, perturbed (the object displaced once mid-episode; the "
            "main table and the stride sweep)"
        },
    )
    perturbed_episodes: int | None = field(
        default=None,
        metadata={"help": "perturbed suite's main table: episodes per task (none: --episodes)"},
    )
    methods: list[str] = field(
        default_factory=list,
        metadata={
            "help": "rows of the main table to run and report, e.g. dense ac2 chunk-stride-8 "
            "(none: every row)"
        },
    )
    perturb: str = field(
        default="default",
        metadata={
            "help": "the perturbed suite's disturbance: default (each task's), or "
            "steps=A-B,cm=LO-HI"
        },
    )
    grid_keeps: list[float] = field(
        default_factory=lambda: [0.2, 0.3, 0.4, 0.6, 0.8], metadata={"help": "grid keep ratios"}
    )
    grid_layers: list[int] = field(
        default_factory=lambda: [3, 4, 5, 6], metadata={"help": "grid layer counts"}
    )
    block: int = field(default=10, metadata={"help": "episodes per stored block"})
    workers: int = field(default=2, metadata={"help": "episode worker processes (1 thread each)"})
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: the task's horizon)"}
    )
    latency_rounds: int = field(
        default=3, metadata={"help": "latency: interleaved rounds per task (the first: warm-up)"}
    )
    latency_steps: int = field(default=50, metadata={"help": "latency: steps per episode"})
    latency_threads: int = field(default=1, metadata={"help": "latency: torch threads"})
    latency_compile: bool = field(
        default=False,
        metadata={"help": "latency: run the policies compiled (torch.compile); success is eager"},
    )
    figure_task: str = field(default="PickPlaceCan", metadata={"help": "Figure 4's task"})
    phases: list[str] = field(
        default_factory=lambda: list(PHASES), metadata={"help": f"phases to run: {PHASES}"}
    )
    progress: bool = field(default=True, metadata={"help": "progress bars"})
    readme: str = field(
        default="",
        metadata={
            "help": "also write the headline table into this README, between its "
            "'<!-- tables:begin -->' and '<!-- tables:end -->' markers (empty: no README)"
        },
    )

    def __post_init__(self) -> None:
        bad = [p for p in self.phases if p not in PHASES]
        if bad:
            raise ValueError(f"unknown phases {bad}; accepted: {', '.join(PHASES)}")
        for name in (
            "episodes",
            "tune_episodes",
            "sweep_episodes",
            "grid_episodes",
            "block",
            "workers",
            "latency_steps",
            "latency_threads",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.latency_rounds < 2:
            raise ValueError(
                f"latency_rounds must be >= 2 (the first is a warm-up), got {self.latency_rounds}"
            )
        if self.share_tolerance < 0:
            raise ValueError(f"share_tolerance must be >= 0, got {self.share_tolerance}")
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        bad = [x for x in self.suites if x not in SUITES]
        if bad or not self.suites:
            raise ValueError(f"unknown suites {bad}; accepted: {', '.join(SUITES)} (at least one)")
        from ac2vla_rl.envs.perturbation import resolve_perturbation

        if resolve_perturbation("Lift", self.perturb) is None:
            raise ValueError(
                f"perturb must describe a disturbance for the perturbed suite, got {self.perturb!r}"
            )
        from ac2vla_rl.envs import task_names

        known = task_names()
        bad = [t for t in [*self.tasks, self.figure_task] if t not in known]
        if bad:
            raise ValueError(f"unknown tasks {bad}; accepted: {', '.join(known)}")

    @property
    def teacher_path(self) -> str:
        import ac2vla_rl

        return self.teacher or str(ac2vla_rl.DEFAULT_TEACHER)


# -- phases ------------------------------------------------------------------------------------
def tune_baselines(opts: SuiteOptions) -> dict[str, Any]:
    """Phase ``tune``: every candidate of :func:`tuning_grids`, ``dense`` and ``ac2`` on the
    selection seeds; the chosen knobs (:func:`choose_setting`) are written to
    ``out/tuning.json`` and returned with every candidate's summary."""
    grids = tuning_grids(_n_layers(opts.teacher_path))
    cands = {m: [baseline_setting(m, k) for k in grid] for m, grid in grids.items()}
    settings = [Setting("dense", dense=True), Setting("ac2", router=opts.router)]
    settings += [s for ss in cands.values() for s in ss]
    runs = run_settings(
        settings,
        opts.tasks,
        opts.tune_episodes,
        opts.selection_seed,
        teacher=opts.teacher_path,
        out=Path(opts.out) / "tune",
        block=opts.block,
        workers=opts.workers,
        max_steps=opts.max_steps,
        progress="tune (selection seeds)" if opts.progress else None,
    )
    summary = {n: _method_summary(r, runs["dense"]) for n, r in runs.items()}
    ac2_share = summary["ac2"]["flops_share"]
    chosen = {}
    for m, ss in cands.items():
        table = {s.name: summary[s.name] for s in ss}
        best = choose_setting(table, ac2_share, opts.share_tolerance)
        chosen[m] = next(s.routing for s in ss if s.name == best)
    result = {
        "rule": (
            f"best success on the selection seeds ({opts.selection_seed}..."
            f"{opts.selection_seed + opts.tune_episodes - 1}, {opts.tune_episodes} per task) among "
            f"the candidates whose FLOPs share is at most ac2's + {opts.share_tolerance:g} "
            f"(else within {opts.share_tolerance:g} of the cheapest candidate); ties: lower share"
        ),
        "ac2_flops_share": ac2_share,
        "chosen": {m: {k: v for k, v in r.items() if k != "method"} for m, r in chosen.items()},
        "candidates": {
            n: {k: s[k] for k in ("success", "successes", "episodes", "flops_share")}
            for n, s in summary.items()
        },
    }
    _atomic_json(result, Path(opts.out) / "tuning.json")
    return result


def _n_layers(teacher: str) -> int:
    from ac2vla_rl.models.checkpoint import load_checkpoint

    return int(load_checkpoint(teacher, "teacher")["config"]["n_layers"])


def all_settings(opts: SuiteOptions, tuned: Mapping[str, Mapping[str, Any]]) -> dict[str, list]:
    """The settings of each table phase: ``{"main": [...], "sweeps": {axis: [(v, s)]}, "grid":
    [(k, n, s)]}``."""
    n_layers = _n_layers(opts.teacher_path)
    return {
        "main": main_settings(
            tuned, router=opts.router, visual_only_router=opts.visual_only_router
        ),
        "sweeps": sweep_settings(
            n_layers,
            router=opts.router,
            sweeps={
                "keep_ratio": opts.sweep_keeps,
                "layers_run": opts.sweep_layers,
                "tau_cache": opts.sweep_taus,
                "stride": opts.sweep_strides,
            },
        ),
        "grid": grid_settings(n_layers, opts.grid_keeps, opts.grid_layers, router=opts.router),
    }


def measure_latency(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    *,
    teacher: str | os.PathLike,
    rounds: int = 3,
    steps: int = 50,
    seed: int = 10_000,
    threads: int = 1,
    compile: bool = False,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    stored_only: bool = False,
) -> dict[str, dict[str, Any]]:
    """Per-step policy latency of each setting in closed loop, in this process: for each task,
    ``rounds`` rounds of one ``steps``-step episode per setting (seed ``seed + round``), the
    settings interleaved and their order rotated each round; round 0 is a warm-up and is not
    counted (with ``compile``, the policies run compiled and the warm-up round builds their
    graphs). With ``out``, each task's result is stored as ``out/latency/<task>.json`` and
    reused when its spec matches (with ``stored_only``, :class:`NotStored` is raised instead of
    measuring).

    Returns:
        setting name -> ``{"mean_ms", "p90_ms", "steps", "per_task": {task: {"mean_ms",
        "p90_ms", "steps"}}}``.
    """
    from ac2vla_rl.viz.record import make_record_env, record_episode

    torch.set_num_threads(threads)
    teacher = str(teacher)
    per_task: dict[str, dict[str, list[float]]] = {}
    for task in tasks:
        spec = {
            "settings": [s.spec(teacher) for s in settings],
            "rounds": rounds,
            "steps": steps,
            "seed": seed,
            "threads": threads,
            "compile": compile,
        }
        path = None if out is None else Path(out) / "latency" / f"{task}.json"
        old = None if path is None else _read_json(path)
        if old is not None and old.get("spec") == spec:
            per_task[task] = old["ms"]
            continue
        if stored_only:
            raise NotStored(f"the latency of {task} is not stored under {out}")
        policies = {s.name: TimedPolicy(s.build(teacher, compile=compile)) for s in settings}
        # one env per kind of cache state (an episode starts with a reset, which empties it)
        shared: dict[tuple, Any] = {}
        envs = {}
        for n, p in policies.items():
            kind = (p.needs_cache, getattr(getattr(p.policy, "model", None), "cache_slots", None))
            if kind not in shared:
                shared[kind] = make_record_env(task, p, max_steps=steps)
            envs[n] = shared[kind]
        ms: dict[str, list[float]] = {n: [] for n in policies}
        names = list(policies)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=rounds * len(names), desc=f"latency {task}")
        try:
            for r in range(rounds):
                shift = r % len(names)
                for name in names[shift:] + names[:shift]:
                    res = record_episode(envs[name], policies[name], None, seed=seed + r, keep=True)
                    if r > 0:
                        ms[name] += res["rollout"][POLICY_MS].reshape(-1).tolist()
                    if bar is not None:
                        bar.update(1)
        finally:
            if bar is not None:
                bar.close()
            for env in shared.values():
                env.close()
        per_task[task] = ms
        if path is not None:
            _atomic_json({"spec": spec, "ms": ms, "machine": machine_info()}, path)

    def stats(values: list[float]) -> dict[str, Any]:
        v = sorted(values)
        p90 = v[min(len(v) - 1, math.ceil(0.9 * len(v)) - 1)] if v else float("nan")
        return {"mean_ms": sum(v) / len(v) if v else float("nan"), "p90_ms": p90, "steps": len(v)}

    return {
        s.name: {
            **stats([x for t in tasks for x in per_task[t][s.name]]),
            "per_task": {t: stats(per_task[t][s.name]) for t in tasks},
        }
        for s in settings
    }


def figure4(
    setting: Setting,
    task: str,
    seed: int,
    *,
    teacher: str | os.PathLike,
    png: str | os.PathLike,
    rrd: str | os.PathLike | None = None,
    frames: int = 5,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """The paper's Figure 4 for one episode of ``setting``: camera frames at ``frames`` evenly
    spaced steps, the layer gates (layers run per step; none on a cache hit) and the cache hits
    over time, and the vision tokens kept, as a PNG; the same episode as a Rerun recording
    (``rrd``; ``rerun <rrd>`` opens it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ac2vla_rl.viz.record import make_record_env, record_episode
    from ac2vla_rl.viz.rerun import RerunLogger, close_recording, open_recording

    policy = setting.build(teacher)
    env = make_record_env(task, policy, max_steps=max_steps)
    rec = logger = None
    if rrd is not None:
        rec = open_recording(rrd)
        logger = RerunLogger(rec)
    try:
        res = record_episode(env, policy, logger, seed=seed, keep=True)
        if logger is not None:
            logger.close()
    finally:
        env.close()
        if rec is not None:
            close_recording(rec)
    td = res["rollout"]
    T = td.shape[0]
    layer = td[LAYER_MASK].reshape(T, -1).float() if LAYER_MASK in td.keys(True) else None
    hits = td[CACHE_HIT].reshape(T).float() if CACHE_HIT in td.keys(True) else torch.zeros(T)
    tokens = td[TOKEN_MASK].reshape(T, -1).float().sum(-1) if TOKEN_MASK in td.keys(True) else None
    at = sorted({round(i * (T - 1) / max(frames - 1, 1)) for i in range(frames)})
    fig = plt.figure(figsize=(2.2 * len(at), 6.2), dpi=110)
    grid = fig.add_gridspec(3, len(at), height_ratios=[1.2, 1.0, 0.6])
    for j, t in enumerate(at):
        ax = fig.add_subplot(grid[0, j])
        ax.imshow(td["pixels"][t].permute(1, 2, 0).cpu().numpy())
        ax.set_title(f"step {t}" + (" (hit)" if hits[t] > 0 else ""), fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    if layer is not None:
        ax.imshow(
            layer.T.numpy(),
            aspect="auto",
            cmap="Greens",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            origin="lower",
        )
    ax.set_ylabel("layer run")
    ax.set_xlim(-0.5, T - 0.5)
    for t in at:
        ax.axvline(t, color="k", lw=0.5, ls=":")
    ax2 = fig.add_subplot(grid[2, :], sharex=ax)
    ax2.bar(range(T), hits.numpy(), width=1.0, color="tab:orange", label="cache hit")
    if tokens is not None:
        ax3 = ax2.twinx()
        ax3.plot(range(T), tokens.numpy(), color="tab:blue", lw=0.8, label="tokens kept")
        ax3.set_ylabel("tokens kept", fontsize=8)
    ax2.set_yticks([])
    ax2.set_ylabel("cache hit")
    ax2.set_xlabel("control step")
    outcome = "success" if res["success"] else "failure"
    fig.suptitle(
        f"{setting.name} on {task}, seed {seed} ({outcome}, {T} steps): layer gates, cache hits, "
        f"{100 * float(hits.mean()):.0f}% hits",
        fontsize=9,
    )
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, png)
    return {
        "success": res["success"],
        "length": T,
        "hit_rate": float(hits.mean()),
        "png": str(png),
        "rrd": None if rrd is None else str(rrd),
    }


# -- report ------------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """The machine the figures came from."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def pareto_front(points: Sequence[tuple[float, float]], higher_x_better: bool = True) -> list[int]:
    """Indices of the points ``(x, success)`` that no other point beats on both (higher success,
    and higher ``x`` when ``higher_x_better``, else lower), sorted by ``x``."""
    sign = 1.0 if higher_x_better else -1.0
    front = []
    for i, (x, y) in enumerate(points):
        dominated = any(
            (sign * x2 >= sign * x and y2 >= y) and (sign * x2 > sign * x or y2 > y)
            for j, (x2, y2) in enumerate(points)
            if j != i
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


def _stride_curve(rows: Sequence[Mapping[str, Any]], key: str) -> list[tuple[float, float, str]]:
    """(x, success, label) of the chunk-stride sweep's rows that have ``key``."""
    return [(r[key], r["success"], f"K{r['value']:g}") for r in rows if r.get(key) is not None]


def pareto_plot(results: Mapping[str, Any], path: str | os.PathLike) -> Path | None:
    """Success against speed-up and against FLOPs share on the standard suite (the Pareto grid
    with its frontier, the main table's methods, the chunk-stride curve), and against FLOPs
    share on the perturbed suite (its methods and chunk-stride curve). None when there is
    nothing to plot."""
    grid = results.get("grid") or []
    pert = results.get("perturbed") or {}
    if not grid and not results.get("methods") and not pert:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("speedup", True, "speed-up against dense (x)", "standard"),
        ("flops_share", False, "FLOPs share of dense", "standard"),
    ]
    if pert:
        panels.append(("flops_share", False, "FLOPs share of dense", "perturbed"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.4 * len(panels), 4.4), dpi=110)
    marks = {"dense": "ks", "ac2": "b*"}
    for ax, (key, better, label, suite) in zip(axes, panels, strict=True):
        methods = results.get("methods", {}) if suite == "standard" else pert
        sweeps = results.get("sweeps" if suite == "standard" else "perturbed_sweeps") or {}
        if suite == "standard" and grid:
            pts = [(g.get(key), g["success"]) for g in grid if g.get(key) is not None]
            lab = [
                f"k{g['keep_ratio']:g}/L{g['layer_count']}" for g in grid if g.get(key) is not None
            ]
            if pts:
                ax.scatter([p[0] for p in pts], [100 * p[1] for p in pts], s=14, color="0.6")
                for (x, y), t in zip(pts, lab, strict=True):
                    ax.annotate(
                        t, (x, 100 * y), fontsize=5, xytext=(2, 2), textcoords="offset points"
                    )
                front = pareto_front(pts, better)
                ax.plot(
                    [pts[i][0] for i in front],
                    [100 * pts[i][1] for i in front],
                    "-o",
                    color="tab:red",
                    ms=3,
                    label="ac2 grid: Pareto frontier",
                )
        curve = _stride_curve(sweeps.get("stride", []), key)
        if not curve:  # no stride sweep stored: the main table's chunk-stride rows
            rows = [
                {**m, "value": int(n.rsplit("-", 1)[1])}
                for n, m in methods.items()
                if n.startswith("chunk-stride-")
            ]
            curve = _stride_curve(sorted(rows, key=lambda r: r["value"]), key)
        if curve:
            ax.plot(
                [c[0] for c in curve],
                [100 * c[1] for c in curve],
                "-^",
                color="tab:green",
                ms=5,
                label="chunk-stride (K)",
            )
            for x, y, t in curve:
                ax.annotate(t, (x, 100 * y), fontsize=6, xytext=(2, -8), textcoords="offset points")
        for name, m in methods.items():
            if m.get(key) is None or name.startswith("chunk-stride"):
                continue
            ax.plot(
                m[key],
                100 * m["success"],
                marks.get(name, "o"),
                ms=8 if name in marks else 4,
                label=name if name in marks else None,
                color=None if name in marks else "tab:purple",
            )
            if name not in marks:
                ax.annotate(
                    name,
                    (m[key], 100 * m["success"]),
                    fontsize=5,
                    xytext=(2, 2),
                    textcoords="offset points",
                )
        ax.set_xlabel(label)
        ax.set_ylabel("success (%)")
        ax.set_title(f"{suite} suite", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


_ROW_KEYS = (
    "success",
    "success_ci",
    "successes",
    "episodes",
    "flops",
    "flops_share",
    "cache_hit_rate",
    "tokens_kept",
    "layers_run",
    "mean_length",
    "closed_loop_latency_ms",
    "perturbed_episodes",
    "paired_vs_dense",
    "paired_vs_ac2",
)


def _row(summary: Mapping[str, Any], latency: Mapping[str, Any] | None, dense_lat) -> dict:
    out = {k: summary[k] for k in _ROW_KEYS if k in summary}
    out["latency_ms"] = latency["mean_ms"] if latency else None
    out["latency_p90_ms"] = latency["p90_ms"] if latency else None
    out["speedup"] = dense_lat["mean_ms"] / latency["mean_ms"] if latency and dense_lat else None
    out["per_task"] = {}
    for t, s in summary.get("per_task", {}).items():
        lt = latency["per_task"].get(t) if latency else None
        dt = dense_lat["per_task"].get(t) if dense_lat else None
        row = {k: s[k] for k in _ROW_KEYS if k in s}
        row["latency_ms"] = lt["mean_ms"] if lt else None
        row["latency_p90_ms"] = lt["p90_ms"] if lt else None
        row["speedup"] = dt["mean_ms"] / lt["mean_ms"] if lt and dt else None
        out["per_task"][t] = row
    return out


def build_results(
    opts: SuiteOptions,
    runs: Mapping[str, Any],
    latency: Mapping[str, Any] | None,
    tuning: Mapping[str, Any] | None,
    figure: Mapping[str, Any] | None,
    command: str,
    *,
    frontier: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``results.json``'s content from the phases' results (what is missing is listed under
    ``"missing"``). ``"methods"`` and ``"sweeps"`` are the standard suite's; ``"perturbed"``
    holds the perturbed suite's main table in the same per-method shape, and
    ``"perturbed_sweeps"`` its sweeps. ``frontier``: the latency of the chunk-stride rows,
    measured beside their own dense run."""
    lat, front = latency or {}, frontier or {}

    def timing(name: str) -> tuple[Mapping[str, Any] | None, Mapping[str, Any] | None]:
        if name in front and name != "dense":
            return front.get(name), front.get("dense")
        return lat.get(name), lat.get("dense")

    def table(main: Mapping[str, Any]) -> dict[str, Any]:
        dense, ac2 = main.get("dense"), main.get("ac2")
        out = {}
        for name, r in main.items():
            ref = ac2 if name not in ("dense", "ac2") and ac2 is not None else None
            out[name] = _row(_method_summary(r, dense, ref), *timing(name))
        return out

    def sweep_rows(sweep_runs: Mapping[str, Any], dense: Mapping[str, Any]) -> dict[str, list]:
        return {
            axis: [
                {"value": v, **_row(_method_summary(r, dense), *timing(name))}
                for v, name, r in rows
            ]
            for axis, rows in sweep_runs.items()
        }

    missing = []
    methods: dict[str, Any] = {}
    main = runs.get("main")
    if main:
        methods = table(main)
    else:
        missing.append("main")
    sweeps = sweep_rows(runs.get("sweeps") or {}, runs.get("sweep_dense"))
    if not sweeps:
        missing.append("sweeps")
    pert = runs.get("perturbed") or {}
    perturbed = table(pert["main"]) if pert.get("main") else {}
    if not perturbed:
        missing.append("perturbed main")
    perturbed_sweeps = sweep_rows(pert.get("sweeps") or {}, pert.get("sweep_dense"))
    if not perturbed_sweeps:
        missing.append("perturbed sweeps")
    grid = []
    for k, n, name, r in runs.get("grid") or []:
        row = _row(_method_summary(r, runs["grid_dense"]), *timing(name))
        grid.append({**row, "keep_ratio": k, "layer_count": n})
    if not grid:
        missing.append("grid")
    if not lat:
        missing.append("latency")
    if not front:
        missing.append("chunk-stride latency")
    if figure is None:
        missing.append("figure")
    return {
        "methods": methods,
        "sweeps": sweeps,
        "perturbed": perturbed,
        "perturbed_sweeps": perturbed_sweeps,
        "perturbation": {t: perturbation_spec(t, opts.perturb) for t in opts.tasks},
        "grid": grid,
        "tuning": tuning,
        "figure4": figure,
        "episodes": {
            "main": [opts.seed, opts.seed + opts.episodes - 1],
            "perturbed": [opts.seed, opts.seed + (opts.perturbed_episodes or opts.episodes) - 1],
            "sweeps": [opts.seed, opts.seed + opts.sweep_episodes - 1],
            "grid": [opts.seed, opts.seed + opts.grid_episodes - 1],
            "selection": [opts.selection_seed, opts.selection_seed + opts.tune_episodes - 1],
            "tasks": list(opts.tasks),
        },
        "latency": {
            "rounds": opts.latency_rounds,
            "warmup_rounds": 1,
            "steps": opts.latency_steps,
            "threads": opts.latency_threads,
            "compile": opts.latency_compile,
            "seeds": [opts.seed, opts.seed + opts.latency_rounds - 1],
        },
        "machine": machine_info(),
        "command": command,
        "options": asdict(opts),
        "missing": missing,
    }


def _pct(x: float | None, digits: int = 0) -> str:
    return (
        "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{digits}f}%"
    )


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _speedup(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}x"


def _diff(d: Mapping[str, Any] | None) -> str:
    if not d:
        return "-"
    lo, hi = d["ci95"]
    return f"{100 * d['diff']:+.0f} ({100 * lo:+.0f} to {100 * hi:+.0f})"


def _methods_lines(title: str, methods: Mapping[str, Any], tasks: Sequence[str]) -> list[str]:
    """One suite's methods side by side (Table 3's layout)."""
    lines = [
        title,
        "",
        "| method | " + " | ".join(tasks) + " | all (95% CI) | vs dense, points (95% CI) "
        "| speed-up | FLOPs share | ms/step mean / p90 | cache hits | tokens kept | layers run |",
        "|---|" + "---|" * len(tasks) + "---|---|---|---|---|---|---|---|",
    ]
    for name, m in methods.items():
        per = [_pct(m["per_task"][t]["success"]) for t in tasks]
        lo, hi = m["success_ci"]
        lines.append(
            f"| {name} | " + " | ".join(per) + f" | {_pct(m['success'])} ({100 * lo:.0f}-"
            f"{100 * hi:.0f}%) | {_diff(m.get('paired_vs_dense')) if name != 'dense' else '-'} "
            f"| {_speedup(m.get('speedup'))} | {_pct(m.get('flops_share'), 1)} | "
            f"{_num(m.get('latency_ms'), '.2f')} / {_num(m.get('latency_p90_ms'), '.2f')} | "
            f"{_pct(m.get('cache_hit_rate'))} | {_num(m.get('tokens_kept'), '.1f')} | "
            f"{_num(m.get('layers_run'), '.2f')} |"
        )
    return lines


def _sweep_lines(title: str, axis: str, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """One sweep (Table 5's layout)."""
    lines = [
        "",
        title,
        "",
        f"| {axis} | success (95% CI) | vs dense, points | speed-up | FLOPs share | cache hits "
        "| tokens kept | layers run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["success_ci"]
        lines.append(
            f"| {r['value']:g} | {_pct(r['success'])} ({100 * lo:.0f}-{100 * hi:.0f}%) | "
            f"{_diff(r.get('paired_vs_dense'))} | {_speedup(r.get('speedup'))} | "
            f"{_pct(r.get('flops_share'), 1)} | {_pct(r.get('cache_hit_rate'))} | "
            f"{_num(r.get('tokens_kept'), '.1f')} | {_num(r.get('layers_run'), '.2f')} |"
        )
    return lines


def both_suites_lines(results: Mapping[str, Any]) -> list[str]:
    """The methods on both suites side by side: success standard / perturbed (each against
    dense on the same episodes), FLOPs share and speed-up (standard suite's)."""
    methods, pert = results.get("methods", {}), results.get("perturbed", {})
    if not methods or not pert:
        return []
    lines = [
        "| method | success standard / perturbed | vs dense, points: standard / perturbed "
        "| FLOPs share | speed-up |",
        "|---|---|---|---|---|",
    ]
    for name, m in methods.items():
        p = pert.get(name)
        ps = _pct(p["success"]) if p else "-"
        pd = _diff(p.get("paired_vs_dense")) if p and name != "dense" else "-"
        sd = _diff(m.get("paired_vs_dense")) if name != "dense" else "-"
        lines.append(
            f"| {name} | {_pct(m['success'])} / {ps} | {sd} / {pd} | "
            f"{_pct(m.get('flops_share'), 1)} | {_speedup(m.get('speedup'))} |"
        )
    return lines


def results_markdown(results: Mapping[str, Any]) -> str:
    """The tables in the paper's layout: both suites side by side, methods (Table 3) on each
    suite, ablations (Table 4), sweeps (Table 5), the Pareto grid, and the tuning of the
    baselines."""
    methods = results.get("methods", {})
    tasks = results.get("episodes", {}).get("tasks", [])
    lines = []
    ep = results.get("episodes", {})
    if methods:
        main = ep.get("main", [0, -1])
        lines += _methods_lines(
            f"### Methods side by side (seeds {main[0]}-{main[1]}, "
            f"{main[1] - main[0] + 1} episodes per task)",
            methods,
            tasks,
        )
        lines += [
            "",
            "Tokens kept and layers run are means per step, a cache hit counting 0 of each (it "
            "runs no backbone); the FLOPs share is the counted FLOPs per step over dense's on the "
            "same episodes. `chunk-stride-K`: the dense teacher re-plans every K steps and its "
            "chunk runs open loop in between (a step that does not plan counts as a cache hit).",
        ]
        tuned = (results.get("tuning") or {}).get("chosen") or {}
        if tuned:
            lines += [
                "Baselines' knobs (tuned on the selection seeds, below): "
                + "; ".join(
                    f"`{m}` " + ", ".join(f"{k}={v}" for k, v in knobs.items())
                    for m, knobs in tuned.items()
                )
                + "."
            ]
        vs = [
            (n, m["paired_vs_ac2"])
            for n, m in methods.items()
            if m.get("paired_vs_ac2") is not None
        ]
        if vs:
            lines += [
                "",
                "Paired difference against `ac2` on the same episodes (points, 95% CI): "
                + "; ".join(f"`{n}` {_diff(d)}" for n, d in vs)
                + ".",
            ]
    pert = results.get("perturbed") or {}
    if pert:
        main = ep.get("perturbed", ep.get("main", [0, -1]))
        std = ep.get("main", [0, -1])
        both = both_suites_lines(results)
        if both:
            lines += [
                "",
                f"### Both suites (standard: seeds {std[0]}-{std[1]}; perturbed: seeds "
                f"{main[0]}-{main[1]})",
                "",
                *both,
            ]
        lines += [""] + _methods_lines(
            f"### Perturbed suite (seeds {main[0]}-{main[1]}, the same initial scenes; "
            "the task object displaced once per episode)",
            pert,
            tasks,
        )
        disturb = results.get("perturbation") or {}
        if disturb:
            lines += [
                "",
                "Disturbances: "
                + "; ".join(
                    f"{t} steps {d['window'][0]}-{d['window'][1]}, "
                    f"{100 * d['distance'][0]:g}-{100 * d['distance'][1]:g} cm"
                    for t, d in disturb.items()
                    if d
                )
                + ".",
            ]
    for axis, rows in (results.get("sweeps") or {}).items():
        sw = ep.get("sweeps", [0, -1])
        what = "chunk-stride, no router" if axis == "stride" else "the other two axes off"
        lines += _sweep_lines(f"### Sweep of {axis} ({what}; seeds {sw[0]}-{sw[1]})", axis, rows)
    for axis, rows in (results.get("perturbed_sweeps") or {}).items():
        sw = ep.get("sweeps", [0, -1])
        lines += _sweep_lines(
            f"### Sweep of {axis} on the perturbed suite (seeds {sw[0]}-{sw[1]})", axis, rows
        )
    grid = results.get("grid") or []
    if grid:
        g = ep.get("grid", [0, -1])
        lines += [
            "",
            f"### Keep ratio x layers run (all axes on; seeds {g[0]}-{g[1]})",
            "",
            "| keep ratio | layers run on a miss | success | speed-up | FLOPs share | cache hits |",
            "|---|---|---|---|---|---|",
        ]
        for r in grid:
            lines.append(
                f"| {r['keep_ratio']:g} | {r['layer_count']} | {_pct(r['success'])} | "
                f"{_speedup(r.get('speedup'))} | {_pct(r.get('flops_share'), 1)} | "
                f"{_pct(r.get('cache_hit_rate'))} |"
            )
    tuning = results.get("tuning")
    if tuning:
        lines += [
            "",
            "### Baseline tuning (selection seeds)",
            "",
            f"Rule: {tuning['rule']}.",
            "",
            "| candidate | success | FLOPs share | chosen |",
            "|---|---|---|---|",
        ]
        chosen = {_knob_name(m, {**k}) for m, k in tuning["chosen"].items()}
        for n, c in tuning["candidates"].items():
            lines.append(
                f"| {n} | {c['successes']}/{c['episodes']} | {_pct(c['flops_share'], 1)} | "
                f"{'yes' if n in chosen else ''} |"
            )
    if results.get("missing"):
        lines += ["", f"Not yet measured: {', '.join(results['missing'])}."]
    return "\n".join(lines) + "\n"


#: the README markers :func:`write_readme_table` writes between
README_MARKERS = ("<!-- tables:begin -->", "<!-- tables:end -->")


def readme_table(results: Mapping[str, Any]) -> str:
    """The README's headline table, from ``results``: every method on both suites side by side
    (:func:`both_suites_lines`; the standard suite alone while the perturbed one is not
    stored), with the protocol and the machine in one line each."""
    ep, m = results.get("episodes", {}), results.get("machine", {})
    first, last = ep.get("main", [0, -1])
    p_first, p_last = ep.get("perturbed", [first, last])
    lines = [
        f"Made by `{results.get('command', '')}` from the stored blocks: seeds {first}-{last}, "
        f"{last - first + 1} episodes per task and method on {', '.join(ep.get('tasks', []))}; "
        f"the perturbed suite on seeds {p_first}-{p_last} ({p_last - p_first + 1} per task), "
        "the same initial scenes with the task object displaced once mid-episode; success "
        "against dense is paired per episode (95% CI); "
        "speed-up is the ratio of mean policy step times, interleaved in one process "
        f"(`results/tables/results.json`). Machine: {m.get('cpu', '?')}, {m.get('cores')} "
        f"cores, torch {m.get('torch')}.",
        "",
    ]
    both = both_suites_lines(results)
    if both:
        lines += both
    elif results.get("methods"):
        lines += _methods_lines("", results["methods"], ep.get("tasks", []))[2:]
    if results.get("missing"):
        lines += ["", "Not yet measured: " + ", ".join(results["missing"]) + "."]
    return "\n".join(lines)


def write_readme_table(path: str | os.PathLike, results: Mapping[str, Any]) -> None:
    """Replace what lies between the :data:`README_MARKERS` of the file ``path`` with
    :func:`readme_table` (atomically). ValueError when the markers are missing."""
    path = Path(path)
    text = path.read_text()
    begin, end = README_MARKERS
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{str(path)!r} has no {begin} ... {end} section to write the table into")
    new = text[: i + len(begin)] + "\n" + readme_table(results) + "\n" + text[j:]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)


# -- the whole suite ---------------------------------------------------------------------------
class NotStored(Exception):
    """Raised by ``stored_only`` calls when a result is not stored yet."""


def _phase_runs(
    phase: str,
    settings: Sequence[Setting],
    episodes: int,
    opts: SuiteOptions,
    suite: str = "standard",
    missing: list[str] | None = None,
) -> dict[str, Any] | None:
    """A table phase's runs on a suite: run (and stored) when the phase and the suite are asked
    for, else what is stored. A phase that is only read and not completely stored keeps the
    settings whose blocks are all stored (the others' names are appended to ``missing``);
    None when ``dense`` is not stored. The perturbed suite's blocks are stored under
    ``out/perturbed/<phase>``."""
    perturbed = suite == "perturbed"
    stored_only = phase not in opts.phases or suite not in opts.suites

    def run(rows: Sequence[Setting]) -> dict[str, Any]:
        return run_settings(
            rows,
            opts.tasks,
            episodes,
            opts.seed,
            teacher=opts.teacher_path,
            out=Path(opts.out) / "perturbed" / phase if perturbed else Path(opts.out) / phase,
            block=opts.block,
            workers=opts.workers,
            max_steps=opts.max_steps,
            progress=(f"{phase} ({suite})" if perturbed else phase) if opts.progress else None,
            stored_only=stored_only,
            env_kwargs={"perturb": opts.perturb} if perturbed else None,
        )

    try:
        return run(settings)
    except NotStored:
        pass
    found: dict[str, Any] = {}
    for s in settings:  # what is stored, setting by setting
        try:
            found.update(run([s]))
        except NotStored:
            if missing is not None:
                missing.append(s.name)
    return found if "dense" in found else None


def run_suite(opts: SuiteOptions, command: str = "") -> dict[str, Any]:
    """Run the phases ``opts.phases`` (module docstring) and write ``results.json``,
    ``table.md`` and ``pareto.png`` into ``opts.out`` from everything stored there (a phase not
    asked for contributes what is stored of it). Returns the results."""
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    teacher = opts.teacher_path
    tuning = tune_baselines(opts) if "tune" in opts.phases else _read_json(out / "tuning.json")
    if tuning is None and "main" in opts.phases:
        raise FileNotFoundError(
            f"{out / 'tuning.json'} is missing: the main table needs the tuned baselines; run "
            "the 'tune' phase first (it is in the default --phases)"
        )
    settings = all_settings(opts, tuning["chosen"] if tuning else {})
    if opts.methods:
        known = [s.name for s in settings["main"]]
        bad = [m for m in opts.methods if m not in known]
        if bad or "dense" not in opts.methods:
            raise ValueError(
                f"methods must include dense (the reference of every row) and name rows of the "
                f"main table; got {opts.methods}, accepted: {', '.join(known)}"
            )
        settings["main"] = [s for s in settings["main"] if s.name in opts.methods]
    absent = [s.name for s in settings["main"] if _router_missing(s)]
    if absent:
        warnings.warn(
            "left out of the main table, their router files are missing: "
            + ", ".join(f"{s.name} ({s.router})" for s in settings["main"] if _router_missing(s))
            + "; results/visual_only/run.sh distils the visual-only router",
            stacklevel=2,
        )
        settings["main"] = [s for s in settings["main"] if not _router_missing(s)]
    dense = Setting("dense", dense=True)
    runs: dict[str, Any] = {}
    gaps: dict[str, list[str]] = {}  # rows of a phase that is read, not run, and not all stored

    def phase_runs(phase, rows, episodes, suite="standard"):
        gap = gaps.setdefault(phase if suite == "standard" else f"perturbed {phase}", [])
        return _phase_runs(phase, rows, episodes, opts, suite, gap)

    def sweep_rows(found, axes):
        return {
            axis: [(v, s.name, found[s.name]) for v, s in rows if s.name in found]
            for axis, rows in axes.items()
            if any(s.name in found for _, s in rows)
        }

    main = phase_runs("main", settings["main"], opts.episodes) if tuning else None
    if main is not None:
        runs["main"] = main
    flat = [dense] + [s for rows in settings["sweeps"].values() for _, s in rows]
    sweeps = phase_runs("sweeps", flat, opts.sweep_episodes)
    if sweeps is not None:
        runs["sweep_dense"] = sweeps["dense"]
        runs["sweeps"] = sweep_rows(sweeps, settings["sweeps"])
    # the perturbed suite: the main table and the sweeps of PERTURBED_SWEEPS
    perturbed = {}
    p_episodes = opts.perturbed_episodes or opts.episodes
    p_main = phase_runs("main", settings["main"], p_episodes, "perturbed") if tuning else None
    if p_main is not None:
        perturbed["main"] = p_main
    p_rows = {a: rows for a, rows in settings["sweeps"].items() if a in PERTURBED_SWEEPS}
    p_flat = [dense] + [s for rows in p_rows.values() for _, s in rows]
    p_sweeps = phase_runs("sweeps", p_flat, opts.sweep_episodes, "perturbed")
    if p_sweeps is not None:
        perturbed["sweep_dense"] = p_sweeps["dense"]
        perturbed["sweeps"] = sweep_rows(p_sweeps, p_rows)
    runs["perturbed"] = perturbed
    grid = phase_runs("grid", [dense] + [s for _, _, s in settings["grid"]], opts.grid_episodes)
    if grid is not None:
        runs["grid_dense"] = grid["dense"]
        runs["grid"] = [
            (k, n, s.name, grid[s.name]) for k, n, s in settings["grid"] if s.name in grid
        ]
    # latency: the router methods and baselines in one interleaved group (as stored), the
    # chunk-stride rows with dense in a second one (out/frontier), each speed-up against the
    # dense of its own group
    stride_names = {s.name for s in settings["main"] if s.routing.get("method") == "chunk-stride"}
    stride_names |= {s.name for _, s in settings["sweeps"].get("stride", [])}
    lat_settings = [s for s in settings["main"] if s.name not in stride_names]
    lat_settings += [s for a, rows in settings["sweeps"].items() if a != "stride" for _, s in rows]
    lat_settings += [s for _, _, s in settings["grid"]]
    frontier_settings = [dense] + [s for s in settings["main"] if s.name in stride_names]
    frontier_settings += [s for _, s in settings["sweeps"].get("stride", [])]
    latency = frontier = None
    for group, where in ((lat_settings, out), (frontier_settings, out / "frontier")):
        try:
            measured = measure_latency(
                group,
                opts.tasks,
                teacher=teacher,
                rounds=opts.latency_rounds,
                steps=opts.latency_steps,
                seed=opts.seed,
                threads=opts.latency_threads,
                compile=opts.latency_compile,
                out=where,
                progress=opts.progress,
                stored_only="latency" not in opts.phases,
            )
        except NotStored:
            measured = None
        if group is lat_settings:
            latency = measured
        else:
            frontier = measured
    figure = _read_json(out / "figure4.json")
    if "figure" in opts.phases:
        ac2 = next((s for s in settings["main"] if s.name == "ac2"), None)
        if ac2 is None:
            raise ValueError("the figure phase records an ac2 episode: add ac2 to --methods")
        figure = figure4(
            ac2,
            opts.figure_task,
            opts.seed,
            teacher=teacher,
            png=out / "fig4.png",
            rrd=out / "fig4.rrd",
            max_steps=opts.max_steps,
        )
        figure.update(seed=opts.seed, task=opts.figure_task, setting="ac2")
        _atomic_json(figure, out / "figure4.json")
    results = build_results(opts, runs, latency, tuning, figure, command, frontier=frontier)
    results["missing"] += [f"{n} (router file missing)" for n in absent]
    results["missing"] += [f"{phase}: {', '.join(names)}" for phase, names in gaps.items() if names]
    _atomic_json(results, out / "results.json")
    (out / "table.md").write_text(results_markdown(results))
    pareto_plot(results, out / "pareto.png")
    if opts.readme:
        write_readme_table(opts.readme, results)
    return results
