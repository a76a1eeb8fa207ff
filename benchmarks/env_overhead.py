"""RobosuiteEnv costs, measured side by side in one run.

Prints three ratios (medians over interleaved repeats):

1. wrapper overhead: per-step time of ``RobosuiteEnv.step`` against the raw robosuite env's
   ``step`` on the same task, seed, render settings and actions, and the wrapper's own work
   (``RobosuiteEnv.step`` less the physics step inside it, timed in the same calls) as a share
   of the raw step (target: <= 2%). The total ratio carries the noise of two ~20-40 ms
   physics steps; the wrapper's own work is timed directly and varies far less;
2. rendering: offscreen frames/s with the fast settings (no multisampling, no reflections)
   against robosuite's defaults, at the same image size (target: >= 3x);
3. collection: frames/s of a ``MultiSyncCollector`` over two env processes against one
   (target: >= 1.7x).

Usage::

    python benchmarks/env_overhead.py                 # Lift, 84 px
    python benchmarks/env_overhead.py --task Door --steps 100 --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import torch

from ac2vla_rl.keys import ACTION


def _median_ratio(a: list[float], b: list[float]) -> float:
    return statistics.median(x / y for x, y in zip(a, b, strict=True))


def wrapper_overhead(task: str, image_size: int, steps: int, repeats: int, seed: int) -> None:
    """Raw ``robosuite`` steps against ``RobosuiteEnv.step`` on the *same* robosuite instance.

    Both paths step the very env the wrapper holds (same model, render context and settings),
    alternating step by step in one episode with the same actions, so the difference is the
    wrapper (its action check, observation reading and TorchRL's step bookkeeping).
    """
    from ac2vla_rl.envs import RobosuiteEnv

    env = RobosuiteEnv(task, image_size=image_size)
    raw = env._env
    actions = torch.rand(steps, 7, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    raw_step = raw.step
    inner: list[float] = []

    def timed_step(action):  # the physics step inside RobosuiteEnv.step, timed on its own
        t0 = time.perf_counter()
        out = raw_step(action)
        inner.append(time.perf_counter() - t0)
        return out

    # raw and wrapped steps alternate step by step on the one env (which goes first flips at
    # every pair), so drifts in machine load, which on a shared machine last seconds, hit both
    raw_times, env_times, own_times = [], [], []
    for r in range(repeats + 1):  # the first pass is a warm-up
        env.set_seed(seed + r)
        td = env.reset()
        raw_t, env_t = [], []
        inner.clear()
        for i in range(0, steps, 2):
            for which in (0, 1) if (i // 2) % 2 == 0 else (1, 0):
                a = actions[(i + which) % steps]
                if which == 0:
                    t0 = time.perf_counter()
                    raw_step(a.double().numpy())  # one env in the process: its context is current
                else:
                    raw.step = timed_step
                    t0 = time.perf_counter()
                    td = env.step(td.set(ACTION, a)).get("next")
                (raw_t if which == 0 else env_t).append(time.perf_counter() - t0)
                raw.step = raw_step
        if r:
            raw_times.append(statistics.fmean(raw_t))
            env_times.append(statistics.fmean(env_t))
            # the wrapper's own work: the wrapped step less the physics step inside it
            own_times.append(statistics.fmean(e - p for e, p in zip(env_t, inner, strict=True)))
    ratio = _median_ratio(env_times, raw_times)
    own = statistics.median(o / r for o, r in zip(own_times, raw_times, strict=True))
    print(
        f"[step] {task} {image_size}px, {steps} steps x {repeats} repeats, one robosuite instance, "
        f"raw and wrapped steps alternating: raw robosuite "
        f"{statistics.median(raw_times) * 1e3:.2f} ms/step, "
        f"RobosuiteEnv {statistics.median(env_times) * 1e3:.2f} ms/step, "
        f"ratio {ratio:.3f} (overhead {100 * (ratio - 1):+.1f}%); the wrapper's own work "
        f"(RobosuiteEnv.step less the physics step inside it) "
        f"{statistics.median(own_times) * 1e3:.3f} ms/step = {100 * own:.2f}% of the raw step "
        f"(target <= 2%)"
    )
    env.close()


def render_speed(task: str, image_size: int, frames: int, repeats: int) -> None:
    from ac2vla_rl.envs import build_robosuite_env, get_task
    from ac2vla_rl.envs.rendering import apply_fast_render

    camera = get_task(task).camera
    default = build_robosuite_env(task, image_size=image_size)
    fast = build_robosuite_env(task, image_size=image_size)
    fast.sim._render_context_offscreen.gl_ctx.make_current()
    apply_fast_render(fast.sim)

    def fps(env) -> float:
        ctx = env.sim._render_context_offscreen.gl_ctx
        ctx.make_current()
        env.sim.render(image_size, image_size, camera_name=camera)
        t0 = time.perf_counter()
        for _ in range(frames):
            env.sim.render(image_size, image_size, camera_name=camera)
        return frames / (time.perf_counter() - t0)

    fast_fps, default_fps = [], []
    for r in range(repeats):
        pair = (fast, default) if r % 2 == 0 else (default, fast)
        out = {id(e): fps(e) for e in pair}
        fast_fps.append(out[id(fast)])
        default_fps.append(out[id(default)])
    print(
        f"[render] {task} {image_size}px, {frames} frames x {repeats} repeats: "
        f"robosuite default {statistics.median(default_fps):.1f} frames/s, "
        f"fast {statistics.median(fast_fps):.1f} frames/s, "
        f"ratio {_median_ratio(fast_fps, default_fps):.2f}x (target >= 3x)"
    )
    default.close()
    fast.close()


def collector_speed(task: str, image_size: int, frames: int, repeats: int) -> None:
    from torchrl.collectors import MultiSyncCollector

    from ac2vla_rl.envs import RobosuiteEnv

    make = partial(RobosuiteEnv, task, image_size=image_size)
    frames_per_batch = 50

    def fps(workers: int) -> float:
        collector = MultiSyncCollector(
            [make] * workers,
            policy=None,  # random actions from the action spec
            frames_per_batch=frames_per_batch * workers,
            total_frames=-1,  # workers start with "spawn", TorchRL's default
        )
        try:
            it = iter(collector)
            next(it)  # start-up and warm-up
            t0 = time.perf_counter()
            n = 0
            while n < frames * workers:
                n += next(it).numel()
            return n / (time.perf_counter() - t0)
        finally:
            collector.shutdown()

    one, two = [], []
    for r in range(repeats):
        order = (1, 2) if r % 2 == 0 else (2, 1)
        out = {w: fps(w) for w in order}
        one.append(out[1])
        two.append(out[2])
    print(
        f"[collect] {task} {image_size}px, MultiSyncCollector, random policy, {repeats} repeats: "
        f"1 env process {statistics.median(one):.1f} frames/s, "
        f"2 env processes {statistics.median(two):.1f} frames/s, "
        f"ratio {_median_ratio(two, one):.2f}x (target >= 1.7x)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--steps", type=int, default=100, help="steps per timed block")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--collect-frames", type=int, default=300, help="frames per worker")
    parser.add_argument("--collect-repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--skip", nargs="*", default=[], choices=["step", "render", "collect"], help="parts to skip"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if "step" not in args.skip:
        wrapper_overhead(args.task, args.image_size, args.steps, args.repeats, args.seed)
    if "render" not in args.skip:
        render_speed(args.task, args.image_size, args.steps, args.repeats)
    if "collect" not in args.skip:
        collector_speed(args.task, args.image_size, args.collect_frames, args.collect_repeats)


if __name__ == "__main__":
    main()
