"""Rerun recordings of closed-loop rollouts: token maps, gate timelines and cache hits.

A recording shows, step by step, what the router decided (the paper's Figures 3 and 4): the camera
image with the vision-token keep scores as a heatmap and the kept tokens as a mask, one timeline
per backbone layer gate, the cache gate with its requests and hits, the step's kept-token count,
executed layers and FLOPs, the action and the previous action. A dense policy writes the same keys
(everything kept), so dense and routed runs are recorded, and compared, alike.

Log after the fact from a rollout (``env.rollout(...)`` or a collector batch) with
:func:`log_rollout`, or live, one step at a time, with a :class:`RerunLogger`. Both write the same
entity paths; :func:`make_blueprint` lays the viewer out as camera | layer gates | cache.

Entity paths (under ``<method>/`` when a ``method`` is given, e.g. ``dense/camera/image``):

=========================  ==================================================================
``camera/image``           ``pixels`` (uint8 RGB, as the policy saw it)
``camera/token_scores``    ``("gates", "tokens")`` [N_v] keep scores, a heatmap over the image at
                           patch resolution: a grid x grid RGBA image (viridis, half transparent,
                           :func:`token_colors`) that a static ``Transform3D`` (scale: the patch
                           size, translation: the crop offsets) lays over ``camera/image``
``camera/token_mask``      ``("route", "token_mask")`` [N_v]: pruned patches darkened (likewise)
``gates/layers``           ``("gates", "layers")`` [L], one series per layer (``L0`` ... ``L{L-1}``)
``gates/layers_bar``       the same step's layer gates as a bar chart
``gates/cache``            ``("gates", "cache")`` p_cache
``route/cache_request``    ``("route", "cache_request")`` as 0/1
``route/cache_hit``        ``("route", "cache_hit")`` as 0/1
``route/tokens_kept``      number of kept vision tokens (sum of ``token_mask``; 0 on a cache hit,
                           when the backbone does not run)
``route/layers_run``       number of executed layers (sum of ``("route", "layer_mask")``)
``route/flops``            ``("route", "flops")`` in GFLOP
``action``                 ``action`` [A] (series ``x y z rx ry rz gripper`` for A = 7)
``prev_action``            ``prev_action`` [A] (a(t-1); zeros at an episode's first step; taken
                           from the previous logged action when the rollout lacks the key)
``episode``                text log: each episode's start (task, instruction, seed, method) and
                           end (length, success)
=========================  ==================================================================

On the perturbed suite (:mod:`ac2vla_rl.envs.perturbation`), a step whose ``("next",
"perturbed")`` is True also logs (:data:`EVENT_PATHS`; absent from standard-suite recordings):

=========================  ==================================================================
``events/perturbed``       text log (level ``WARN``) at that step: "object displaced ..."
``gates/perturbed``        a point at 1.0 at that step, drawn in the layer-gates plot
=========================  ==================================================================

Timelines: ``step`` (a global, increasing step index across a recording's episodes, so episodes
never overlap), ``episode`` (episode index) and ``episode_step`` (step within the episode).

The grid of the token maps is ``sqrt(N_v)`` patches per side; the patch size is
``image_size // grid`` and the remainder is cropped centrally, as the model does (84 px, patch 8:
a 10 x 10 grid over the central 80 x 80 pixels). ``RobosuiteEnv`` already flips robosuite's
bottom-up frames, so ``pixels`` are shown as they are; pass ``flip_images=True`` for raw
(upside-down) robosuite frames.

Examples:
    >>> import os, tempfile, torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.viz import RerunLogger
    >>> path = os.path.join(tempfile.mkdtemp(), "run.rrd")
    >>> step = TensorDict({
    ...     "pixels": torch.zeros(3, 84, 84, dtype=torch.uint8), "task_id": torch.tensor([0]),
    ...     "action": torch.zeros(7), ("gates", "tokens"): torch.rand(100),
    ...     ("route", "token_mask"): torch.rand(100) > 0.6, ("gates", "layers"): torch.ones(8),
    ...     ("route", "layer_mask"): torch.ones(8, dtype=torch.bool),
    ...     ("gates", "cache"): torch.zeros(1), ("route", "cache_request"): torch.zeros(1).bool(),
    ...     ("route", "cache_hit"): torch.zeros(1).bool(), ("route", "flops"): torch.ones(1),
    ... }, [])
    >>> with RerunLogger(path) as logger:
    ...     for _ in range(3):
    ...         logger.log_step(step)
    >>> logger.step, os.path.getsize(path) > 0
    (3, True)
"""

from __future__ import annotations

import math
import os
import re
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch
from tensordict import TensorDictBase

from ac2vla_rl.keys import (
    ACTION,
    CACHE_HIT,
    CACHE_REQUEST,
    FLOPS,
    LAYER_MASK,
    LAYER_PROBS,
    P_CACHE,
    TOKEN_MASK,
    TOKEN_SCORES,
)

__all__ = [
    "ENTITY_PATHS",
    "EVENT_PATHS",
    "STEP_ENTITY_PATHS",
    "TIMELINES",
    "RerunLogger",
    "close_recording",
    "log_rollout",
    "make_blueprint",
    "open_recording",
    "token_colors",
    "token_geometry",
    "token_overlay",
]

#: entity paths and what they hold (relative to the method prefix, when there is one)
ENTITY_PATHS: dict[str, str] = {
    "camera/image": "pixels, uint8 RGB",
    "camera/token_scores": f"{TOKEN_SCORES!r} keep scores: a patch-resolution heatmap",
    "camera/token_mask": f"{TOKEN_MASK!r}: pruned patches darkened (patch resolution)",
    "gates/layers": f"{LAYER_PROBS!r}, one series per layer",
    "gates/layers_bar": "this step's layer gates as a bar chart",
    "gates/cache": f"{P_CACHE!r} p_cache",
    "route/cache_request": f"{CACHE_REQUEST!r} as 0/1",
    "route/cache_hit": f"{CACHE_HIT!r} as 0/1",
    "route/tokens_kept": "number of kept vision tokens",
    "route/layers_run": "number of executed layers",
    "route/flops": f"{FLOPS!r} in GFLOP",
    "action": ACTION,
    "prev_action": "prev_action (a(t-1))",
    "episode": "episode boundaries and the task's instruction (text log)",
}
#: entity paths logged only at a perturbed step (the perturbed suite's object displacement)
EVENT_PATHS: dict[str, str] = {
    "events/perturbed": "text log at the step the task object was displaced",
    "gates/perturbed": "a point at 1.0 at that step, in the layer-gates plot",
}
#: the entity paths that receive data at every logged step (all but ``episode``)
STEP_ENTITY_PATHS: tuple[str, ...] = tuple(p for p in ENTITY_PATHS if p != "episode")
#: the recording's timelines
TIMELINES = ("step", "episode", "episode_step")

_ACTION_NAMES7 = ("x", "y", "z", "rx", "ry", "rz", "gripper")
_METHOD_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_HEAT_ALPHA = 110
_PRUNED_RGBA = (0, 0, 0, 180)
_METHOD_PALETTE = (
    (200, 200, 200),
    (255, 140, 0),
    (60, 200, 90),
    (80, 140, 255),
    (220, 90, 220),
    (80, 210, 210),
)
_COLORS = {
    "p_cache": (255, 160, 0),
    "cache_request": (80, 140, 255),
    "cache_hit": (60, 200, 90),
    "token_mask": (220, 90, 220),
    "layer_mask": (80, 210, 210),
    "flops": (240, 240, 240),
    "perturbed": (255, 60, 60),
}

# the td keys each part of a step reads, by the name a buffered row keeps them under
_KEYS: dict[str, Any] = {
    "pixels": "pixels",
    "tokens": TOKEN_SCORES,
    "token_mask": TOKEN_MASK,
    "layers": LAYER_PROBS,
    "layer_mask": LAYER_MASK,
    "p_cache": P_CACHE,
    "cache_request": CACHE_REQUEST,
    "cache_hit": CACHE_HIT,
    "flops": FLOPS,
    "action": ACTION,
    "prev_action": "prev_action",
    "task_id": "task_id",
    "is_init": "is_init",
    "done": ("next", "done"),
    "success": ("next", "success"),
    "perturbed": ("next", "perturbed"),
}
# the per-step values a row keeps (flattened), and the keys whose absence is warned about
_ROW_KEYS = (
    "tokens",
    "token_mask",
    "layers",
    "layer_mask",
    "p_cache",
    "cache_request",
    "cache_hit",
    "flops",
    "action",
    "prev_action",
)
_VISUAL_KEYS = ("pixels", "tokens", "token_mask", "layers", "p_cache")
# the token maps over the camera image: (row name, entity path, draw order, a bool mask)
_TOKEN_MAPS = (
    ("tokens", "camera/token_scores", 1.0, False),
    ("token_mask", "camera/token_mask", 2.0, True),
)
# the route step series: (row name, entity path, series label, the mask's set entries counted)
_ROUTE_SERIES = (
    ("cache_request", "route/cache_request", "cache request", False),
    ("cache_hit", "route/cache_hit", "cache hit", False),
    ("token_mask", "route/tokens_kept", "tokens kept", True),
    ("layer_mask", "route/layers_run", "layers run", True),
)


def _viridis_lut() -> np.ndarray:
    anchors = np.array(
        [
            (68, 1, 84),
            (71, 44, 122),
            (59, 81, 139),
            (44, 113, 142),
            (33, 144, 141),
            (39, 173, 129),
            (92, 200, 99),
            (170, 220, 50),
            (253, 231, 37),
        ],
        dtype=np.float64,
    )
    x = np.linspace(0.0, 1.0, 256)
    xp = np.linspace(0.0, 1.0, len(anchors))
    rgb = np.stack([np.interp(x, xp, anchors[:, c]) for c in range(3)], axis=1)
    lut = np.empty((256, 4), dtype=np.uint8)
    lut[:, :3] = np.round(rgb).astype(np.uint8)
    lut[:, 3] = _HEAT_ALPHA
    return lut


_LUT = _viridis_lut()


def token_geometry(n_tokens: int, height: int, width: int) -> tuple[int, int, int, int]:
    """The patch grid of ``n_tokens`` vision tokens over an image of ``height`` x ``width``.

    Returns ``(grid, patch, top, left)``: ``grid`` patches per side (``n_tokens = grid**2``),
    the patch size in pixels and the offsets of the centrally cropped grid (the model crops the
    remainder ``size % patch`` centrally).

    Raises:
        ValueError: ``n_tokens`` is not a perfect square or the grid does not fit the image.

    Examples:
        >>> from ac2vla_rl.viz import token_geometry
        >>> token_geometry(100, 84, 84)
        (10, 8, 2, 2)
    """
    grid = math.isqrt(int(n_tokens))
    if n_tokens < 1 or grid * grid != n_tokens:
        raise ValueError(
            f"the token maps need a square patch grid: {n_tokens} vision tokens is not a perfect "
            "square (accepted: grid * grid tokens, e.g. 100 for a 10 x 10 grid)"
        )
    side = min(height, width)
    if grid > side:
        raise ValueError(f"a {grid} x {grid} patch grid does not fit a {height} x {width} image")
    patch = side // grid
    used = grid * patch
    return grid, patch, (height - used) // 2, (width - used) // 2


def token_colors(values: np.ndarray | torch.Tensor) -> np.ndarray:
    """RGBA colours [..., grid, grid, 4] uint8 of per-token values [..., N_v] (one pixel a token).

    Float ``values`` (keep scores, clipped to [0, 1]) give a half-transparent viridis heatmap;
    bool ``values`` (the kept-token mask) darken the pruned tokens and leave kept ones clear.
    This is what ``camera/token_scores`` and ``camera/token_mask`` hold; the viewer places
    the grid over the image with a static transform (scale: the patch size, translation: the
    crop offsets of :func:`token_geometry`).

    Examples:
        >>> import numpy as np
        >>> from ac2vla_rl.viz import token_colors
        >>> heat = token_colors(np.linspace(0, 1, 100))
        >>> heat.shape, int(heat[0, 0, 3])
        ((10, 10, 4), 110)
        >>> mask = token_colors(np.arange(100) % 2 == 0)
        >>> int(mask[0, 0, 3]), int(mask[0, 1, 3])  # token 0 kept, token 1 pruned
        (0, 180)
    """
    if isinstance(values, torch.Tensor):
        values = _to_numpy(values)
    values = np.asarray(values)
    n = values.shape[-1]
    grid = math.isqrt(int(n))
    if n < 1 or grid * grid != n:
        token_geometry(n, n, n)  # raises the error that says what is accepted
    if values.dtype == np.bool_:
        colors = np.where(values[..., None], np.uint8(0), np.array(_PRUNED_RGBA, np.uint8))
        colors = colors.astype(np.uint8)
    else:
        scaled = np.nan_to_num(values.astype(np.float64), nan=0.0).clip(0.0, 1.0) * 255.0
        colors = _LUT[np.round(scaled).astype(np.int64)]
    return colors.reshape(*values.shape[:-1], grid, grid, 4)


def token_overlay(values: np.ndarray | torch.Tensor, height: int, width: int) -> np.ndarray:
    """The token colours of :func:`token_colors` at image resolution: RGBA [H, W, 4] uint8,
    each token filling its patch of the centrally cropped grid, transparent outside it (what
    the viewer draws; e.g. for a PNG of the paper's Figure 3).

    Examples:
        >>> import numpy as np
        >>> from ac2vla_rl.viz import token_overlay
        >>> heat = token_overlay(np.linspace(0, 1, 100), 84, 84)
        >>> heat.shape, int(heat[0, 0, 3]), int(heat[2, 2, 3])  # crop border clear
        ((84, 84, 4), 0, 110)
        >>> mask = token_overlay(np.arange(100) % 2 == 0, 84, 84)
        >>> int(mask[2, 2, 3]), int(mask[2, 10, 3])  # token 0 kept, token 1 pruned
        (0, 180)
    """
    if isinstance(values, torch.Tensor):
        values = _to_numpy(values)
    values = np.asarray(values).reshape(-1)
    grid, patch, top, left = token_geometry(values.shape[0], height, width)
    cells = np.repeat(np.repeat(token_colors(values), patch, axis=0), patch, axis=1)
    out = np.zeros((height, width, 4), dtype=np.uint8)
    out[top : top + grid * patch, left : left + grid * patch] = cells
    return out


def _to_numpy(value: torch.Tensor) -> np.ndarray:
    value = value.detach()
    if value.is_floating_point() and value.dtype not in (torch.float32, torch.float64):
        value = value.float()
    return value.cpu().numpy()


def _read_arrays(td: TensorDictBase) -> dict[str, np.ndarray]:
    """The :data:`_KEYS` entries ``td`` holds, as numpy arrays by their :data:`_KEYS` name."""
    arrays = {}
    for name, key in _KEYS.items():
        value = td.get(key, None)
        if value is not None:
            arrays[name] = _to_numpy(value)
    return arrays


def _rows_with(rows: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [r for r in rows if name in r]


def _first_values(rows: list[dict[str, Any]], name: str, scale: float = 1.0) -> Any:
    """Scalar columns of each row's first ``name`` value (times ``scale``)."""
    values = np.stack([r[name][:1] for r in rows]).astype(np.float64) * scale
    return rr.Scalars.columns(scalars=values)


def _set_counts(rows: list[dict[str, Any]], name: str) -> Any:
    """Scalar columns of the number of set entries of each row's ``name`` mask."""
    values = np.array([[r[name].astype(bool).sum()] for r in rows], np.float64)
    return rr.Scalars.columns(scalars=values)


def _vectors(rows: list[dict[str, Any]], name: str) -> Any:
    """Scalar columns, one series per entry, of each row's ``name`` vector."""
    return rr.Scalars.columns(scalars=np.stack([r[name] for r in rows]).astype(np.float64))


def _check_method(method: str | None) -> str:
    if method is None or method == "":
        return ""
    if not isinstance(method, str) or not _METHOD_RE.match(method):
        raise ValueError(
            f"method must be a plain entity-path segment (letters, digits, '_' or '-'), "
            f"got {method!r}"
        )
    return method + "/"


def _method_layout(method: str | None) -> rrb.Container:
    root = _check_method(method)

    def path(p: str) -> str:
        return "/" + root + p

    camera = rrb.Vertical(
        rrb.Spatial2DView(
            origin=path("camera"),
            contents=[path("camera/image"), path("camera/token_scores")],
            name="camera · token keep scores",
        ),
        rrb.Spatial2DView(
            origin=path("camera"),
            contents=[path("camera/image"), path("camera/token_mask")],
            name="camera · kept tokens",
        ),
    )
    unit = rrb.ScalarAxis(range=(-0.05, 1.05))
    gates = rrb.Vertical(
        rrb.TimeSeriesView(
            origin=path("gates/layers"),
            contents=[path("gates/layers/**"), path("gates/perturbed")],
            name="layer gates (per layer)",
            axis_y=unit,
        ),
        rrb.BarChartView(origin=path("gates/layers_bar"), name="layer gates (this step)"),
        row_shares=[3, 2],
    )
    cache = rrb.Vertical(
        rrb.TimeSeriesView(
            origin="/" + root.rstrip("/") if root else "/",
            contents=[path("gates/cache"), path("route/cache_request"), path("route/cache_hit")],
            name="cache: p_cache, requests, hits",
            axis_y=unit,
        ),
        rrb.TimeSeriesView(
            origin=path("route"),
            contents=[path("route/tokens_kept"), path("route/layers_run")],
            name="tokens kept, layers run",
        ),
        rrb.TimeSeriesView(origin=path("route/flops"), name="GFLOP per step"),
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(origin=path("action"), name="action"),
        rrb.TimeSeriesView(origin=path("prev_action"), name="prev_action"),
        rrb.TextLogView(
            origin="/" + root.rstrip("/") if root else "/",
            contents=[path("episode"), path("events/**")],
            name="episodes and events",
        ),
    )
    top = rrb.Horizontal(camera, gates, cache, column_shares=[1.2, 1.0, 1.0])
    return rrb.Vertical(top, bottom, row_shares=[3, 1], name=method or "rollout")


def _compare_layout(methods: Sequence[str]) -> rrb.Container:
    """One tab comparing methods: their kept tokens, and FLOPs, tokens, layers, cache hits."""
    colors = {m: _METHOD_PALETTE[i % len(_METHOD_PALETTE)] for i, m in enumerate(methods)}

    def series(path: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            origin="/",
            contents=[f"/{m}/{path}" for m in methods],
            name=name,
            overrides={
                f"/{m}/{path}": rr.SeriesLines(names=[m], colors=[colors[m]]) for m in methods
            },
        )

    cameras = rrb.Vertical(
        *[
            rrb.Spatial2DView(
                origin=f"/{m}/camera",
                contents=[f"/{m}/camera/image", f"/{m}/camera/token_mask"],
                name=f"{m} · kept tokens",
            )
            for m in methods
        ]
    )
    plots = rrb.Grid(
        series("route/flops", "GFLOP per step"),
        series("route/tokens_kept", "tokens kept"),
        series("route/layers_run", "layers run"),
        series("route/cache_hit", "cache hits"),
    )
    return rrb.Horizontal(cameras, plots, column_shares=[1, 2], name="compare")


def make_blueprint(
    methods: Sequence[str | None] = (None,), *, active: str | None = None
) -> rrb.Blueprint:
    """The viewer layout: camera with token maps | layer gates | cache, then action and episodes.

    With several methods (their entity paths prefixed by the method): a ``compare`` tab (each
    method's kept tokens; FLOPs, kept tokens, executed layers and cache hits of all methods in
    one plot each) and one tab per method; ``active`` names the tab shown first (default
    ``compare``).

    Examples:
        >>> from ac2vla_rl.viz import make_blueprint
        >>> bp = make_blueprint(["dense", "routed"], active="routed")
    """
    methods = list(methods) or [None]
    for m in methods:
        _check_method(m)
    if len(methods) == 1:
        body = _method_layout(methods[0])
    else:
        if any(m is None or m == "" for m in methods):
            raise ValueError(f"several methods need a name each, got {methods}")
        names = ["compare", *methods]
        if active is not None and active not in names:
            raise ValueError(f"active tab {active!r} is none of {names}")
        body = rrb.Tabs(
            _compare_layout(methods),
            *[_method_layout(m) for m in methods],
            active_tab=names.index(active or "compare"),
        )
    return rrb.Blueprint(
        body,
        rrb.TimePanel(timeline="step", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def open_recording(
    path: str | os.PathLike | None = None,
    *,
    spawn: bool = False,
    methods: Sequence[str | None] = (None,),
    application_id: str = "ac2vla_rl",
    recording_id: str | None = None,
) -> rr.RecordingStream:
    """A new Rerun recording stream writing to ``path`` (an ``.rrd`` file) or a spawned viewer.

    The default layout (:func:`make_blueprint` of ``methods``) is stored with the recording. Close
    it with :func:`close_recording` (it writes the file's footer).

    Raises:
        ValueError: neither or both of ``path`` and ``spawn``.

    Examples:
        >>> import os, tempfile
        >>> from ac2vla_rl.viz import close_recording, open_recording
        >>> rec = open_recording(os.path.join(tempfile.mkdtemp(), "run.rrd"))
        >>> close_recording(rec)
    """
    if (path is None) == (not spawn):
        raise ValueError(
            "open_recording needs exactly one target: a path to an .rrd file or spawn=True "
            f"(got path={path!r}, spawn={spawn})"
        )
    for m in methods:
        _check_method(m)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
    blueprint = make_blueprint(methods)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(path, default_blueprint=blueprint)
    else:
        rec.spawn(default_blueprint=blueprint)
    return rec


def close_recording(recording: rr.RecordingStream) -> None:
    """Flush a recording and close its sink (an ``.rrd`` file is complete afterwards)."""
    recording.flush()
    recording.disconnect()


class RerunLogger:
    """Logs a rollout step by step into a Rerun recording, under the documented entity paths.

    Call :meth:`log_step` with each step's tensordict (after ``env.step``, so it holds the
    observation the policy saw, the policy's outputs and ``("next", ...)``). Episodes start and end
    by themselves: a step whose ``("next", "done")`` is set ends one (its success read from
    ``("next", "success")``), and the next step starts another; :meth:`new_episode` starts one
    explicitly (to record its seed, or to align several methods' episodes on the ``step``
    timeline with ``start_step``).

    Steps are buffered and sent column-wise (``rr.send_columns``, one call per entity) every
    ``flush_every`` steps, at each episode's end and on :meth:`flush`/:meth:`close`: a viewer
    sees the data at most ``flush_every - 1`` steps late, and logging stays cheap.

    Args:
        recording: a ``rr.RecordingStream`` (shared, e.g. by one logger per method; the caller
            closes it), or a path to an ``.rrd`` file, or ``None`` with ``spawn=True`` (the
            logger opens the recording and :meth:`close` closes it).

    Keyword Args:
        method: entity-path prefix (``"dense"`` logs ``dense/camera/image``, ...); ``None``
            logs the paths as documented.
        spawn: open a viewer instead of a file (with ``recording=None``).
        flip_images: flip ``pixels`` (and the token maps) upside down: for raw robosuite frames
            (``RobosuiteEnv``'s are already right side up).
        flush_every: steps buffered before they are sent (>= 1).

    Keys read (missing gate/route keys are skipped, with one warning): ``pixels`` uint8
    ``[3, H, W]``, ``action``, ``prev_action``, ``task_id``, ``is_init``, ``("gates", ...)``,
    ``("route", ...)``, ``("next", "done")``, ``("next", "success")``.

    Examples:
        >>> import os, tempfile, torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.viz import RerunLogger
        >>> path = os.path.join(tempfile.mkdtemp(), "run.rrd")
        >>> step = TensorDict({"pixels": torch.zeros(3, 16, 16, dtype=torch.uint8),
        ...                    "task_id": torch.tensor([0]), "action": torch.zeros(7),
        ...                    ("next", "done"): torch.tensor([True])}, [])
        >>> logger = RerunLogger(path, method="dense")
        >>> logger.new_episode("Lift", seed=3)
        >>> logger.log_step(step)  # done: ends episode 0 (a warning names the missing keys)
        >>> logger.log_step(step)  # starts episode 1
        >>> logger.close()
        >>> logger.step, logger.episode
        (2, 1)
    """

    def __init__(
        self,
        recording: rr.RecordingStream | str | os.PathLike | None = None,
        *,
        method: str | None = None,
        spawn: bool = False,
        flip_images: bool = False,
        flush_every: int = 16,
    ) -> None:
        self.prefix = _check_method(method)
        self.method = method or None
        if not isinstance(flush_every, int) or flush_every < 1:
            raise ValueError(f"flush_every must be an int >= 1, got {flush_every!r}")
        if isinstance(recording, rr.RecordingStream):
            if spawn:
                raise ValueError("spawn=True opens a new recording: pass recording=None with it")
            self.recording = recording
            self._owns = False
        elif recording is None and not spawn:
            raise ValueError(
                "RerunLogger needs a target: a rr.RecordingStream, a path to an .rrd file, "
                "or spawn=True"
            )
        else:
            self.recording = open_recording(recording, spawn=spawn, methods=(method,))
            self._owns = True
        self.flip_images = bool(flip_images)
        self.flush_every = flush_every
        #: the global ``step`` index the next logged step gets
        self.step = 0
        #: the current (or last) episode's index; -1 before the first one
        self.episode = -1
        self.episode_step = 0
        self._open = False
        self._pending_start: tuple[Any, Any, Any] | None = None
        self._last_action: np.ndarray | None = None
        self._rows: list[dict[str, Any]] = []
        self._styled: dict[str, Any] = {}
        self._warned = False
        self._closed = False

    @property
    def in_episode(self) -> bool:
        """Whether an episode is open (started and not yet ended)."""
        return self._open

    # -- episodes ------------------------------------------------------------------------
    def new_episode(
        self,
        task: str | int | None = None,
        *,
        seed: int | None = None,
        start_step: int | None = None,
        note: str | None = None,
    ) -> None:
        """Start an episode (ending the open one, if any) and log its start as text.

        Args:
            task: task name or id, for the instruction text (``None``: read ``task_id`` at the
                first step).
            seed: the episode's seed, shown in the text.
            start_step: the ``step`` of the episode's first step (default: right after the
                previous one); at least the current step (episodes never overlap).
            note: more text for the start line.
        """
        if self._open:
            self.end_episode()
        if start_step is not None:
            if start_step < self.step:
                raise ValueError(
                    f"start_step {start_step} would overlap logged steps (accepted: >= {self.step})"
                )
            self.step = int(start_step)
        self.episode += 1
        self.episode_step = 0
        self._open = True
        self._last_action = None
        self._pending_start = (task, seed, note)
        if task is not None:
            self._log_start()

    def _log_start(self, task_id: int | None = None) -> None:
        task, seed, note = self._pending_start
        self._pending_start = None
        parts = [f"episode {self.episode} start"]
        if task is None and task_id is not None:
            task = task_id
        if task is not None:
            from ac2vla_rl.envs import get_task

            try:
                spec = get_task(task)
                parts.append(f"{spec.name}: {spec.instruction!r}")
            except KeyError:
                parts.append(f"task {task!r} (not registered)")
        if seed is not None:
            parts.append(f"seed {seed}")
        if self.method:
            parts.append(f"method {self.method}")
        if note:
            parts.append(note)
        self._text(" · ".join(parts), self.step)

    def _text(self, text: str, step: int, color: tuple[int, int, int] | None = None) -> None:
        rec = self.recording
        rec.set_time("step", sequence=step)
        rec.set_time("episode", sequence=max(self.episode, 0))
        rec.set_time("episode_step", sequence=max(step - (self.step - self.episode_step), 0))
        rec.log(self.prefix + "episode", rr.TextLog(text, level="INFO", color=color))

    def end_episode(self, success: bool | None = None) -> None:
        """End the open episode, log its length (and success, when known) as text and flush."""
        if not self._open:
            return
        if self._pending_start is not None:
            self._log_start()
        self._open = False
        outcome = "" if success is None else (": success" if success else ": failure")
        color = None if success is None else ((40, 200, 80) if success else (230, 80, 60))
        self._text(
            f"episode {self.episode} end after {self.episode_step} steps{outcome}",
            max(self.step - 1, 0),
            color,
        )
        self.flush()

    def log_event(self, text: str, step: int | None = None) -> None:
        """Log a perturbation event at ``step`` (default: the last logged step): a text log
        on ``events/perturbed`` and a point on ``gates/perturbed`` (see :data:`EVENT_PATHS`)."""
        step = max(self.step - 1, 0) if step is None else int(step)
        rec = self.recording
        rec.set_time("step", sequence=step)
        rec.set_time("episode", sequence=max(self.episode, 0))
        rec.set_time("episode_step", sequence=max(step - (self.step - self.episode_step), 0))
        rec.log(
            self.prefix + "events/perturbed",
            rr.TextLog(text, level="WARN", color=_COLORS["perturbed"]),
        )
        self._style(
            "gates/perturbed",
            rr.SeriesPoints(
                names=["object displaced"],
                colors=[_COLORS["perturbed"]],
                markers=["diamond"],
                marker_sizes=[6.0],
            ),
        )
        rec.log(self.prefix + "gates/perturbed", rr.Scalars(1.0))

    # -- steps ---------------------------------------------------------------------------
    def log_step(self, tensordict: TensorDictBase, *, event: str | None = None) -> None:
        """Log one env step (a tensordict of batch size ``[]`` or ``[1]``).

        A step whose ``("next", "perturbed")`` is True also logs an event (:meth:`log_event`),
        with the text ``event`` when given (e.g. the displacement, from the env's
        ``last_perturbation``).
        """
        if self._closed:
            raise RuntimeError("this RerunLogger is closed")
        if tensordict.batch_size.numel() != 1:
            raise ValueError(
                f"log_step logs one env's step, got batch size {list(tensordict.batch_size)}; "
                "log td[i] with one logger (method) per env, or use log_rollout for rollouts"
            )
        arrays = {
            name: value.reshape(1, *value.shape[tensordict.ndim :])
            for name, value in _read_arrays(tensordict).items()
        }
        self._log_row(arrays, 0, event)

    def _log_row(self, arrays: dict[str, np.ndarray], i: int, event: str | None = None) -> None:
        """Buffer step ``i`` of ``arrays`` (time-major numpy arrays, by :data:`_KEYS` name)."""
        if "action" not in arrays:
            raise ValueError("a logged step needs 'action' (the policy's output) in its tensordict")
        if not self._open:
            self.new_episode()
        if self._pending_start is not None:
            task_id = int(arrays["task_id"][i].reshape(-1)[0]) if "task_id" in arrays else None
            self._log_start(task_id)
        missing = [n for n in _VISUAL_KEYS if n not in arrays]
        if missing and not self._warned:
            self._warned = True
            warnings.warn(
                f"RerunLogger: the step has no {', '.join(repr(_KEYS[n]) for n in missing)}; "
                "those entity paths are skipped (a DenseVLAPolicy or RoutedVLAPolicy writes them)",
                stacklevel=3,
            )
        row: dict[str, Any] = {
            "step": self.step,
            "episode": self.episode,
            "episode_step": self.episode_step,
        }
        if "pixels" in arrays:
            image = arrays["pixels"][i]
            if image.ndim != 3 or image.shape[0] != 3 or image.dtype != np.uint8:
                raise ValueError(
                    f"'pixels' must be uint8 [3, H, W] (channels first), got {image.dtype} "
                    f"{list(image.shape)}"
                )
            row["pixels"] = image
        for name in _ROW_KEYS:
            if name in arrays:
                row[name] = arrays[name][i].reshape(-1)
        action = row["action"]
        if "prev_action" not in row:
            row["prev_action"] = (
                self._last_action if self._last_action is not None else np.zeros_like(action)
            )
        self._last_action = action
        self._rows.append(row)
        if "perturbed" in arrays and bool(arrays["perturbed"][i].any()):
            self.log_event(
                event or f"object displaced at episode step {self.episode_step} (perturbed suite)",
                self.step,
            )
        self.step += 1
        self.episode_step += 1
        if "done" in arrays and bool(arrays["done"][i].any()):
            success = bool(arrays["success"][i].any()) if "success" in arrays else None
            self.end_episode(success)
        elif len(self._rows) >= self.flush_every:
            self.flush()

    def _style(self, path: str, archetype: Any, key: Any = None) -> None:
        """Log static styling (series names, transforms) once, again when ``key`` changes."""
        if self._styled.get(path, ()) != key:
            self._styled[path] = key
            self.recording.log(self.prefix + path, archetype, static=True)

    def flush(self) -> None:
        """Send the buffered steps (``rr.send_columns``, one call per entity)."""
        rows, self._rows = self._rows, []
        if not rows:
            return
        self._send_camera(rows)
        self._send_layer_gates(rows)
        self._send_cache_gate(rows)
        self._send_route(rows)
        self._send_actions(rows)

    def _send(self, path: str, rows: list[dict[str, Any]], columns: Any) -> None:
        """Send ``columns`` (one entry per row of ``rows``) to ``path``, on every timeline."""
        indexes = [
            rr.TimeColumn(t, sequence=np.array([r[t] for r in rows], dtype=np.int64))
            for t in TIMELINES
        ]
        self.recording.send_columns(self.prefix + path, indexes=indexes, columns=columns)

    def _send_camera(self, rows: list[dict[str, Any]]) -> None:
        """``camera/image`` and the token maps over it."""
        images = _rows_with(rows, "pixels")
        if not images:
            return
        pixels = np.stack([r["pixels"] for r in images]).transpose(0, 2, 3, 1)
        if self.flip_images:
            pixels = pixels[:, ::-1]
        t, height, width, _ = pixels.shape
        fmt = rr.components.ImageFormat(
            width=width, height=height, color_model="RGB", channel_datatype="U8"
        )
        self._send(
            "camera/image", images, rr.Image.columns(buffer=pixels.reshape(t, -1), format=[fmt] * t)
        )
        for name, path, draw_order, is_mask in _TOKEN_MAPS:
            self._send_token_map(images, name, path, draw_order, is_mask, height, width)

    def _send_token_map(
        self,
        images: list[dict[str, Any]],
        name: str,
        path: str,
        draw_order: float,
        is_mask: bool,
        height: int,
        width: int,
    ) -> None:
        """A token map at patch resolution, placed over the image by a static transform."""
        sub = _rows_with(images, name)
        if not sub:
            return
        values = np.stack([r[name] for r in sub])
        if is_mask:
            values = values.astype(bool)
        grid, patch, top, left = token_geometry(values.shape[-1], height, width)
        if self.flip_images:
            top = height - grid * patch - top
        self._style(
            path,
            rr.Transform3D(translation=[left, top, 0.0], scale=[patch, patch, 1.0]),
            key=(grid, patch, top, left),
        )
        colors = token_colors(values)
        if self.flip_images:
            colors = colors[:, ::-1]
        colors = np.ascontiguousarray(colors).reshape(len(sub), -1)
        fmt = rr.components.ImageFormat(
            width=grid, height=grid, color_model="RGBA", channel_datatype="U8"
        )
        columns = rr.Image.columns(
            buffer=colors, format=[fmt] * len(sub), draw_order=[draw_order] * len(sub)
        )
        self._send(path, sub, columns)

    def _send_layer_gates(self, rows: list[dict[str, Any]]) -> None:
        """``gates/layers`` (one series per layer) and ``gates/layers_bar``."""
        layer_rows = _rows_with(rows, "layers")
        if not layer_rows:
            return
        n_layers = len(layer_rows[0]["layers"])
        self._style(
            "gates/layers",
            rr.SeriesLines(names=[f"L{k}" for k in range(n_layers)]),
            key=n_layers,
        )
        self._send("gates/layers", layer_rows, _vectors(layer_rows, "layers"))
        rec = self.recording
        for r in layer_rows:  # a bar chart per step (BarChart has no column form)
            for timeline in TIMELINES:
                rec.set_time(timeline, sequence=r[timeline])
            rec.log(self.prefix + "gates/layers_bar", rr.BarChart(r["layers"].astype(np.float64)))

    def _send_cache_gate(self, rows: list[dict[str, Any]]) -> None:
        """``gates/cache``: p_cache."""
        sub = _rows_with(rows, "p_cache")
        if not sub:
            return
        self._style("gates/cache", rr.SeriesLines(names=["p_cache"], colors=[_COLORS["p_cache"]]))
        self._send("gates/cache", sub, _first_values(sub, "p_cache"))

    def _send_route(self, rows: list[dict[str, Any]]) -> None:
        """The route decisions as 0/1 or counts, and ``route/flops`` in GFLOP."""
        for name, path, label, count in _ROUTE_SERIES:
            sub = _rows_with(rows, name)
            if not sub:
                continue
            self._style(
                path,
                rr.SeriesLines(
                    names=[label], colors=[_COLORS[name]], interpolation_mode="StepAfter"
                ),
            )
            self._send(path, sub, _set_counts(sub, name) if count else _first_values(sub, name))
        sub = _rows_with(rows, "flops")
        if sub:
            self._style("route/flops", rr.SeriesLines(names=["GFLOP"], colors=[_COLORS["flops"]]))
            self._send("route/flops", sub, _first_values(sub, "flops", scale=1e-9))

    def _send_actions(self, rows: list[dict[str, Any]]) -> None:
        """``action`` and ``prev_action`` (every row has both)."""
        n_action = len(rows[0]["action"])
        names = list(_ACTION_NAMES7) if n_action == 7 else [f"a{k}" for k in range(n_action)]
        for path in ("action", "prev_action"):
            self._style(path, rr.SeriesLines(names=names), key=n_action)
            self._send(path, rows, _vectors(rows, path))

    # -- closing -------------------------------------------------------------------------
    def close(self) -> None:
        """End the open episode and flush; a recording this logger opened is closed."""
        if self._closed:
            return
        if self._open:
            self.end_episode()
        self.flush()
        if self._owns:
            close_recording(self.recording)
        else:
            self.recording.flush()
        self._closed = True

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _time_major(td: TensorDictBase) -> list[TensorDictBase]:
    """Split a rollout into one time-major [T] tensordict per env."""
    if td.ndim == 0:
        raise ValueError("log_rollout needs a rollout with a time dimension, got batch size []")
    if td.ndim == 1:
        return [td]
    names = list(td.names)
    time_dim = names.index("time") if "time" in names else td.ndim - 1
    td = td.transpose(time_dim, td.ndim - 1) if time_dim != td.ndim - 1 else td
    flat = td.reshape(-1, td.shape[-1])
    return [flat[b] for b in range(flat.shape[0])]


def log_rollout(
    rollout: TensorDictBase,
    recording: rr.RecordingStream | str | os.PathLike | None = None,
    *,
    method: str | None = None,
    spawn: bool = False,
    task: str | int | None = None,
    seed: int | None = None,
    start_step: int | None = None,
    flip_images: bool = False,
) -> RerunLogger:
    """Log a stored rollout (``env.rollout``'s ``[T]`` or a collector's ``[B, T]`` tensordict).

    Episodes are split at ``("next", "done")`` (and ``is_init``); each env of a batched rollout
    is logged after the previous one on the ``step`` timeline.

    Args:
        rollout: the rollout; the time dimension is the one named ``"time"`` or the last.
        recording: as for :class:`RerunLogger` (a stream, a path, or ``None`` with ``spawn``).

    Keyword Args:
        method: entity-path prefix (several methods in one recording).
        spawn: open a viewer (with ``recording=None``).
        task: task name or id for the episode text (default: from ``task_id``).
        seed: seed of the first episode, shown in its text.
        start_step: ``step`` of the first logged step (default: 0).
        flip_images: see :class:`RerunLogger`.

    Returns:
        The (closed) logger: ``logger.step`` steps were logged in ``logger.episode + 1``
        episodes.

    Examples:
        >>> import os, tempfile, torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.viz import log_rollout
        >>> done = torch.tensor([[False], [True], [False], [True]])
        >>> td = TensorDict({"pixels": torch.zeros(4, 3, 16, 16, dtype=torch.uint8),
        ...                  "action": torch.zeros(4, 7), ("gates", "tokens"): torch.ones(4, 4),
        ...                  ("route", "token_mask"): torch.ones(4, 4, dtype=torch.bool),
        ...                  ("gates", "layers"): torch.ones(4, 2), ("gates", "cache"): torch.zeros(4, 1),
        ...                  ("next", "done"): done}, [4])
        >>> logger = log_rollout(td, os.path.join(tempfile.mkdtemp(), "run.rrd"))
        >>> logger.step, logger.episode + 1
        (4, 2)
    """
    if not isinstance(rollout, TensorDictBase):
        raise TypeError(f"log_rollout needs a TensorDict rollout, got {type(rollout).__name__}")
    logger = RerunLogger(recording, method=method, spawn=spawn, flip_images=flip_images)
    if start_step is not None:
        logger.step = int(start_step)
    try:
        first = True
        for env_td in _time_major(rollout):
            arrays = _read_arrays(env_td)
            steps = env_td.shape[0]
            done = arrays.get("done")
            init = arrays.get("is_init")
            for t in range(steps):
                start = t == 0 or (done is not None and bool(done[t - 1].any()))
                start = start or (init is not None and bool(init[t].any()))
                if start:
                    logger.new_episode(task, seed=seed if first else None)
                    first = False
                logger._log_row(arrays, t)
    finally:
        logger.close()
    return logger
