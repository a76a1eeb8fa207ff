"""Compiled inference: the dense VLA's stages as ``torch.compile`` graphs with bucketed static shapes.

On a CPU at batch 1 an eager step is bound by per-operator overhead (``docs/design.md``, "Speed on a
CPU at batch 1"). :class:`CompiledVLA` compiles the three stages every step pays for, each as
one graph per input signature (``dynamic=False``):

- the vision encoder (patch embedding, position embeddings and the token-mixing blocks when
  ``vision_mixer`` > 0; the patch embedding as one matrix product,
  :meth:`VisionEncoder.forward_matmul <ac2vla_rl.models.VisionEncoder.forward_matmul>`);
- one backbone block. The six blocks share one graph per shape: the compiled function takes the
  block as an argument and its weights are graph inputs, so a layer-gated backbone calls the
  same graph for whichever layers run, and a skipped layer is still not computed;
- the whole DDIM loop of the action head (its 8 denoising passes and updates) as one graph.

Shapes are kept static per bucket so that recompiles stay bounded: the batch (or the sub-batch
of the samples that run a block) is padded up to the next size in ``buckets`` (1, 2, 4, 8, ...)
by repeating its first row, and the result is cut back. Every stage is batch-independent
(sample ``b``'s result depends on row ``b`` only), so padding changes nothing. The sequence
length is static per kept-token count and instruction length, so a closed-loop run of one task
builds one graph per stage and signature; :attr:`CompiledVLA.graphs` lists them.

Gradients never flow through the compiled stages: :class:`~ac2vla_rl.models.DenseVLA` uses them
only with gradients off (policies act under ``torch.no_grad``), and training runs the eager
modules. On CUDA the default mode is ``"reduce-overhead"`` (CUDA graphs); outputs are cloned
out of the graphs' static buffers.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.compiled import batch_bucket, pad_batch
    >>> batch_bucket(3), batch_bucket(1), batch_bucket(130)
    (4, 1, 256)
    >>> pad_batch(torch.tensor([[1.0], [2.0], [3.0]]), 4)[:, 0].tolist()
    [1.0, 2.0, 3.0, 1.0]

    Compiling a policy (the first calls build the graphs; later ones reuse them):

    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> vla = DenseVLA(VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2))
    >>> compiled = vla.compile_inference()  # what DenseVLAPolicy(..., compile=True) does
    >>> compiled.num_graphs  # nothing is built before the first call
    0
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn
from torch.utils import _pytree as pytree

from ac2vla_rl.models.rope import RopeAngles
from ac2vla_rl.models.routable import RoutableVLA

__all__ = [
    "BATCH_BUCKETS",
    "COMPILE_MODES",
    "DEFAULT_BACKEND",
    "CompiledVLA",
    "batch_bucket",
    "pad_batch",
]

#: the batch sizes a compiled stage is built for (a larger batch rounds up to a multiple of 128)
BATCH_BUCKETS: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128)
#: ``torch.compile`` modes accepted (None: the device's default)
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
#: the ``torch.compile`` backend a :class:`CompiledVLA` uses when none is given. ``"inductor"``
#: generates fused kernels (the speed-up); ``"eager"`` captures the same dynamo graphs and runs
#: them eagerly: the bucketing, signatures and guards behave alike, with no kernel compilation
#: (what the tests of that logic use, since compiling kernels from a cold cache takes minutes)
DEFAULT_BACKEND = "inductor"
#: compiled graphs allowed per stage function before dynamo falls back to eager (the default of
#: 8 is too few for several tasks' instruction lengths times sub-batch buckets)
RECOMPILE_LIMIT = 64


def batch_bucket(n: int, buckets: Sequence[int] = BATCH_BUCKETS) -> int:
    """The smallest bucket ``>= n`` (beyond the largest: ``n`` rounded up to its multiple)."""
    if n < 1:
        raise ValueError(f"batch size must be >= 1, got {n}")
    for size in buckets:
        if size >= n:
            return size
    top = buckets[-1]
    return -(-n // top) * top


def pad_batch(x: torch.Tensor | None, size: int) -> torch.Tensor | None:
    """``x`` ``[n, ...]`` padded to ``[size, ...]`` by repeating its first row (None stays None)."""
    if x is None or x.shape[0] == size:
        return x
    return torch.cat((x, x[:1].expand(size - x.shape[0], *x.shape[1:])), dim=0)


def _global_state() -> tuple:
    """The global state dynamo's ``GLOBAL_STATE`` guard checks that inference can change: the
    thread count, the default dtype, autocast and deterministic algorithms (grad mode is off on
    the compiled path)."""
    return (
        torch.get_num_threads(),
        torch.get_default_dtype(),
        torch.is_autocast_enabled("cpu"),
        torch.is_autocast_enabled("cuda"),
        torch.are_deterministic_algorithms_enabled(),
    )


# Module-level functions, so that every block (and every CompiledVLA) shares one code object and
# dynamo's cache: a graph per input signature, not per module instance.
def _dtype_device(t: torch.Tensor) -> tuple[torch.dtype, torch.device]:
    return t.dtype, t.device


def _vision(vla: RoutableVLA, pixels: torch.Tensor) -> torch.Tensor:
    return vla.encode_vision(pixels, traced=True)


def _block(
    block: nn.Module,
    h: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    mask: torch.Tensor | None,
) -> torch.Tensor:
    return block(h, RopeAngles(cos, sin), mask)


def _ddim(head: nn.Module, z: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
    return head.ddim(z, noise, steps)


class CompiledVLA:
    """The compiled inference stages of a :class:`~ac2vla_rl.models.DenseVLA` (module docstring).

    Build it with :meth:`DenseVLA.compile_inference
    <ac2vla_rl.models.DenseVLA.compile_inference>`, which also makes the model use it; the
    policies do so with ``compile=True``.

    Args:
        vla: the dense network (its weights are read at every call, not copied).

    Keyword Args:
        mode: the ``torch.compile`` mode (:data:`COMPILE_MODES`); None is ``"reduce-overhead"``
            (CUDA graphs) on CUDA and the default mode elsewhere. Modes other than the default
            are inductor's.
        backend: the ``torch.compile`` backend (``"inductor"``, ``"aot_eager"``, ``"eager"``,
            ...); None is :data:`DEFAULT_BACKEND`.
        buckets: the batch sizes to build graphs for (:data:`BATCH_BUCKETS`).
        skip_guards: once a call's exact signature has built a graph, run it with dynamo's
            guards reduced to those that tell built graphs apart (:meth:`_run`).

    Attributes:
        graphs: the distinct ``(stage, signature)`` pairs called so far; with static shapes each
            is one compiled graph (the warm-up builds them).
    """

    def __init__(
        self,
        vla: RoutableVLA,
        *,
        mode: str | None = None,
        buckets: Sequence[int] = BATCH_BUCKETS,
        skip_guards: bool = True,
        backend: str | None = None,
    ):
        if mode not in COMPILE_MODES:
            raise ValueError(f"unknown compile mode {mode!r}; accepted: {COMPILE_MODES}")
        backend = DEFAULT_BACKEND if backend is None else backend
        if not isinstance(backend, str) or backend not in torch._dynamo.list_backends(None):
            raise ValueError(
                f"unknown compile backend {backend!r}; accepted: "
                f"{sorted(torch._dynamo.list_backends(None))}"
            )
        if backend != "inductor" and mode not in (None, "default"):
            raise ValueError(f"compile mode {mode!r} is inductor's; backend {backend!r} takes none")
        buckets = tuple(int(b) for b in buckets)
        if not buckets or any(b < 1 for b in buckets) or list(buckets) != sorted(set(buckets)):
            raise ValueError(f"buckets must be increasing positive sizes, got {buckets}")
        self.vla = vla
        self.device_type = vla.readout_token(1).device.type
        if mode is None:
            cuda = self.device_type == "cuda" and backend == "inductor"
            mode = "reduce-overhead" if cuda else "default"
        self.mode = mode
        self.backend = backend
        self.cudagraphs = mode == "reduce-overhead" and self.device_type == "cuda"
        self.buckets = buckets
        self.skip_guards = bool(skip_guards)
        self.graphs: set[tuple[Any, ...]] = set()
        dynamo = torch._dynamo.config
        limit = max(getattr(dynamo, "recompile_limit", 8), RECOMPILE_LIMIT)
        if hasattr(dynamo, "recompile_limit"):
            dynamo.recompile_limit = limit
        else:  # pragma: no cover - older torch
            dynamo.cache_size_limit = limit
        opts = {"dynamic": False, "mode": None if mode == "default" else mode, "backend": backend}
        self._opts = opts
        self._extra: dict[Callable[..., Any], Callable[..., Any]] = {}
        self._vision = torch.compile(_vision, **opts)
        self._block = torch.compile(_block, **opts)
        self._ddim = torch.compile(_ddim, **opts)
        #: callables ``block(h, angles, mask)`` in the backbone's order, each through the
        #: shared compiled graph (the executor runs them)
        self.blocks: list[Callable[..., torch.Tensor]] = list(map(self._bind, vla.backbone.blocks))

    def _bind(self, block: nn.Module) -> Callable[..., torch.Tensor]:
        def run(h: torch.Tensor, angles: RopeAngles, mask: torch.Tensor | None) -> torch.Tensor:
            return self.block(block, h, angles, mask)

        return run

    def _out(self, x: torch.Tensor, n: int) -> torch.Tensor:
        x = x[:n]
        return x.clone() if self.cudagraphs else x

    def _note(
        self, stage: Any, *tensors: torch.Tensor | None, extra: Any = None, state: Any = None
    ) -> bool:
        """Record the call's signature (the stage, each tensor's shape, strides and dtype,
        ``extra``, the caller's ``state`` and the network's mode, dtype and device); True when
        it was seen before, so that its graph is built."""
        vla = self.vla
        sig = (
            stage,
            tuple(
                None if t is None else (tuple(t.shape), t.stride(), t.dtype, t.device)
                for t in tensors
            ),
            extra,
            state,
            (vla.training, *_dtype_device(vla.readout_token(1))),
            _global_state(),
        )
        if sig in self.graphs:
            return True
        self.graphs.add(sig)
        return False

    def _run(self, seen: bool, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``; once ``seen``, with dynamo's guards reduced to those that tell the
        graphs already built apart (``skip_guard_eval_unsafe``, when ``skip_guards``).

        Dynamo otherwise evaluates every guard of the graph on each call: at batch 1 that was
        0.33 ms of a 1.7 ms DDIM call (the head's parameters and attributes). Skipping them is
        safe here because a call only counts as ``seen`` when its exact signature
        (:meth:`_note`) built a graph before: the same stage, input shapes, strides, dtypes,
        constants, the caller's options (``state``: the routing options of a routed stage)
        and the network's mode, dtype and device. Anything else runs with every guard, and
        compiles when it must."""
        if seen and self.skip_guards:
            try:
                with torch.compiler.set_stance("default", skip_guard_eval_unsafe=True):
                    return fn(*args)
            except RuntimeError as err:  # a state the signature missed: every guard, then
                if "skip_guard_eval_unsafe" not in str(err):  # compile (before any kernel ran)
                    raise
        return fn(*args)

    def vision(self, pixels: torch.Tensor) -> torch.Tensor:
        """``VisionEncoder(pixels)`` ``[B, N_v, d]`` through the compiled graph."""
        n = pixels.shape[0]
        px = pad_batch(pixels, batch_bucket(n, self.buckets))
        seen = self._note("vision", px)
        return self._out(self._run(seen, self._vision, self.vla, px), n)

    def block(
        self,
        block: nn.Module,
        h: torch.Tensor,
        angles: RopeAngles,
        mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """``block(h, angles, mask)`` through the shared compiled block graph (``angles``
        per sample ``[B, ...]`` or shared ``[1, ...]``)."""
        n = h.shape[0]
        size = batch_bucket(n, self.buckets)
        cos, sin = angles.cos, angles.sin
        if cos.shape[0] == n:
            cos, sin = pad_batch(cos, size), pad_batch(sin, size)
        h, mask = pad_batch(h, size), pad_batch(mask, size)
        seen = self._note("block", h, cos, mask)
        return self._out(self._run(seen, self._block, block, h, cos, sin, mask), n)

    def ddim(self, z: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """The head's DDIM loop (:meth:`DiffusionActionHead.ddim
        <ac2vla_rl.models.DiffusionActionHead.ddim>`) as one compiled graph."""
        n = z.shape[0]
        size = batch_bucket(n, self.buckets)
        z, noise = pad_batch(z, size), pad_batch(noise, size)
        seen = self._note("ddim", z, noise, extra=int(steps))
        return self._out(self._run(seen, self._ddim, self.vla.head, z, noise, int(steps)), n)

    def call(
        self, stage: Any, fn: Callable[..., Any], n: int, *args: Any, state: Any = None
    ) -> Any:
        """``fn(*args)`` through its compiled graph (compiled once per ``fn``), every tensor in
        ``args`` (nested in tuples, lists and named tuples too) being batch-first with batch
        ``n``: they are padded to the bucket, and every tensor of the result is cut back to
        ``n`` rows. ``fn`` must be batch-independent (row ``b`` of the result depends on row
        ``b`` of the inputs only) and free of data-dependent Python control flow. ``state``
        (hashable) must hold every option ``fn`` reads from its non-tensor arguments: a call
        with other options is another signature (:meth:`_note`)."""
        compiled = self._extra.get(fn)
        if compiled is None:
            compiled = self._extra[fn] = torch.compile(fn, **self._opts)
        size = batch_bucket(n, self.buckets)
        # one flatten serves the padding and the signature; at a full bucket (batch 1 is one)
        # nothing is padded or cut, so the arguments and the result pass through untouched
        leaves, spec = pytree.tree_flatten(args)
        tensors = [x for x in leaves if isinstance(x, torch.Tensor)]
        if size != n:
            leaves = [pad_batch(x, size) if isinstance(x, torch.Tensor) else x for x in leaves]
            args = pytree.tree_unflatten(leaves, spec)
            tensors = [x for x in leaves if isinstance(x, torch.Tensor)]
        seen = self._note(stage, *tensors, state=state)
        out = self._run(seen, compiled, *args)
        if size == n and not self.cudagraphs:
            return out
        return pytree.tree_map_only(torch.Tensor, lambda t: self._out(t, n), out)

    @property
    def num_graphs(self) -> int:
        """How many graphs the calls so far have built (one per :attr:`graphs` entry)."""
        return len(self.graphs)
