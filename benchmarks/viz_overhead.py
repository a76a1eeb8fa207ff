"""Cost of Rerun logging in a closed-loop evaluation, measured side by side in one run.

The same closed-loop run (the shipped dense teacher, or the routed policy, on one env, the same
seeds, so the same actions and images) is timed without logging and with a
:class:`~ac2vla_rl.viz.RerunLogger` writing an ``.rrd`` file (the file closed, i.e. complete,
inside the timed region); the two alternate in order over repeats. Prints, as medians:

1. the wall time per step without and with logging and their ratio (target: <= 1.05, i.e.
   logging <= 5% of the evaluation's wall time), and the time spent inside ``log_step``;
2. the recording's size per 100 steps.

Usage::

    python benchmarks/viz_overhead.py                       # Lift, dense teacher, 60 steps x 7
    python benchmarks/viz_overhead.py --mode routed --steps 100 --repeats 9
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def closed_loop(env, policy, steps: int, seed: int, path: Path | None) -> tuple[float, float]:
    """Run ``steps`` closed-loop steps (resetting on done); return (wall s, s inside logging)."""
    from ac2vla_rl.viz import RerunLogger

    log_s = 0.0
    start = time.perf_counter()
    logger = RerunLogger(path) if path is not None else None
    env.set_seed(seed)
    policy.reset_noise(seed)
    with torch.no_grad():
        td = env.reset()
        for _ in range(steps):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            if logger is not None:
                t0 = time.perf_counter()
                logger.log_step(td)
                log_s += time.perf_counter() - t0
            td = td_next
    if logger is not None:
        t0 = time.perf_counter()
        logger.close()  # flushes: the file is complete
        log_s += time.perf_counter() - t0
    return time.perf_counter() - start, log_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--mode", default="dense", help="dense, routed, cache, tokens, layers")
    parser.add_argument("--router", default=None, help="router checkpoint (routed modes)")
    parser.add_argument("--steps", type=int, default=60, help="closed-loop steps per timed run")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    import ac2vla_rl
    from ac2vla_rl.viz.record import make_policy, make_record_env

    policy = make_policy(args.mode, ac2vla_rl.DEFAULT_TEACHER, args.router, seed=args.seed)
    env = make_record_env(args.task, policy)
    plain, logged, inside, sizes = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        closed_loop(env, policy, 5, args.seed, None)  # warm-up
        closed_loop(env, policy, 5, args.seed, Path(tmp) / "warm.rrd")
        for r in range(args.repeats):
            path = Path(tmp) / f"run{r}.rrd"
            # alternate which runs first, so drifts in machine load hit both alike
            order = [None, path] if r % 2 == 0 else [path, None]
            out = {p: closed_loop(env, policy, args.steps, args.seed + r, p) for p in order}
            plain.append(out[None][0] / args.steps)
            logged.append(out[path][0] / args.steps)
            inside.append(out[path][1] / args.steps)
            sizes.append(path.stat().st_size / args.steps * 100)
    env.close()
    ratio = statistics.median(b / a for a, b in zip(plain, logged, strict=True))
    print(
        f"[overhead] {args.task} {args.mode}, {args.steps} closed-loop steps x {args.repeats} "
        f"repeats, {args.threads} thread(s): without logging "
        f"{statistics.median(plain) * 1e3:.2f} ms/step, with RerunLogger "
        f"{statistics.median(logged) * 1e3:.2f} ms/step, ratio {ratio:.3f} "
        f"(overhead {100 * (ratio - 1):+.1f}%; target <= +5%); inside log_step and close "
        f"{statistics.median(inside) * 1e3:.2f} ms/step "
        f"({100 * statistics.median(i / p for i, p in zip(inside, logged, strict=True)):.1f}% "
        "of the logged run's wall time)"
    )
    print(
        f"[size] recording: {statistics.median(sizes) / 1e6:.2f} MB per 100 steps "
        f"({statistics.median(sizes) / 100 / 1e3:.1f} kB per step)"
    )


if __name__ == "__main__":
    main()
