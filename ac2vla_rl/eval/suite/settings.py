"""The suite's rows and options: what each table runs, and what a stored result depends on.

- :class:`Setting`: one row (a named policy on the suite's teacher) and its :meth:`Setting.spec`
  (the teacher's and router's file hashes, the options), which a stored block or latency
  measurement is keyed on; :func:`perturbation_spec` adds the perturbed suite's disturbance;
- the rows of each table phase: :func:`main_settings` (dense, ac2, its ablations, the tuned
  baselines, visual-only, chunk-stride), :func:`tuning_grids` (the baselines' candidate knobs),
  :func:`sweep_settings` (one axis at a time, :data:`SWEEPS`) and :func:`grid_settings` (the
  Pareto grid); :func:`all_settings` gathers them for a :class:`SuiteOptions`;
- :class:`SuiteOptions`: the options of :func:`~ac2vla_rl.eval.suite.run_suite` (and of
  ``train/tables.py``, one flag each).

Examples:
    >>> from ac2vla_rl.eval.suite.settings import chunk_stride_setting, main_settings
    >>> [s.name for s in main_settings({})][-2:]
    ['chunk-stride-4', 'chunk-stride-8']
    >>> chunk_stride_setting(8).routing
    {'method': 'chunk-stride', 'stride': 8}
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ac2vla_rl.eval.episode_log import file_digest
from ac2vla_rl.models.routing import RoutingConfig

__all__ = [
    "BASELINES",
    "MAIN_STRIDES",
    "PERTURBED_SWEEPS",
    "PHASES",
    "SUITES",
    "SWEEPS",
    "Setting",
    "SuiteOptions",
    "all_settings",
    "baseline_setting",
    "chunk_stride_setting",
    "grid_settings",
    "main_settings",
    "perturbation_spec",
    "sweep_settings",
    "tuning_grids",
]

#: the phases of :func:`run_suite`, in order
PHASES = ("tune", "main", "sweeps", "grid", "latency", "figure", "report")
#: the baselines whose knob is tuned on the selection seeds
BASELINES = ("fastv-style", "visual-similarity-cache", "static-layer-drop")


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
    visual_only_router: str = "default",
    n_layers: int = 6,
) -> list[Setting]:
    """The rows of the main table: dense, ac2, its three ablations, the baselines (with the
    ``tuned`` knobs; a baseline missing from ``tuned`` gets its first grid candidate),
    visual-only (``visual_only_router``; ``"default"``: the shipped
    :data:`ac2vla_rl.DEFAULT_VISUAL_ONLY_ROUTER`) and chunk-stride at :data:`MAIN_STRIDES`."""
    import ac2vla_rl

    if visual_only_router == "default":
        visual_only_router = str(ac2vla_rl.DEFAULT_VISUAL_ONLY_ROUTER)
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


@dataclass
class SuiteOptions:
    """Options of :func:`run_suite` (and of ``train/tables.py``, one flag each)."""

    teacher: str = field(default="", metadata={"help": "dense teacher (empty: the shipped one)"})
    router: str = field(
        default="default", metadata={"help": "ac2 router file (default: the shipped router)"}
    )
    visual_only_router: str = field(
        default="default",
        metadata={
            "help": "the visual-only router file (default: the shipped one; "
            "experiments/distill_router.py --method visual-only distils it)"
        },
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
