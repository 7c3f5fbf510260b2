"""Rendering cost: env steps/s with one fixed camera against state observations, per task and resolution.

    .venv/bin/python benchmarks/bench_render.py [--tasks StackCube-Green,...] [--sizes 64,128] [--steps 60]

For each task (default: the StackCube family) it measures, side by side in this run and on one core, random-action
stepping with ``obs_mode="state"`` and no renderer (what collection uses today) and with ``obs_mode="rgb"``, the
task's own ``base_camera`` at each size, on SAPIEN's CPU renderer (lavapipe Vulkan here). It prints steps/s and
the ratio, and the time one observation with its camera image costs without a physics step. Writes nothing.
Not run in CI.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tdagger_dist.sim.factory import SIM_KWARGS, _quiet_imports
from tdagger_dist.sim.registry import get_task, task_names


def _make(task: str, size: int | None):
    import gymnasium as gym

    from tdagger_dist.sim.envs import env_class

    spec = get_task(task)
    env_class(spec)
    if size is None:
        return gym.make(spec.env_id, condition="ood", **SIM_KWARGS)
    kwargs = {**SIM_KWARGS, "obs_mode": "rgb", "render_backend": "cpu"}
    return gym.make(spec.env_id, condition="ood", sensor_configs={"width": size, "height": size}, **kwargs)


def steps_per_s(task: str, size: int | None, steps: int) -> tuple[float, float]:
    """(env steps/s with random actions, seconds per observation without a step) for one env."""
    env = _make(task, size)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(rng.uniform(-1, 1, 7).astype(np.float32))  # first-step costs (shader compilation) out of the timing
    t0 = time.perf_counter()
    for i in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        if bool(term[0]) or bool(trunc[0]):
            env.reset(seed=i + 1)
    rate = steps / (time.perf_counter() - t0)
    raw = env.unwrapped
    t0 = time.perf_counter()
    for _ in range(20):
        raw.get_obs()
    obs_s = (time.perf_counter() - t0) / 20
    env.close()
    return rate, obs_s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default=None, help="comma-separated tasks (default: the StackCube family)")
    p.add_argument("--sizes", default="64,128", help="camera sizes (square), comma-separated")
    p.add_argument("--steps", type=int, default=60)
    args = p.parse_args()
    _quiet_imports()
    tasks = args.tasks.split(",") if args.tasks else [t for t in task_names() if get_task(t).family == "stack_cube"]
    sizes = [int(s) for s in args.sizes.split(",")]
    print("| task | state steps/s | " + " | ".join(f"rgb {s}x{s} steps/s (of state)" for s in sizes)  # noqa: T201
          + " | " + " | ".join(f"one {s}x{s} observation, ms" for s in sizes) + " |")  # fmt: skip
    print("|---" * (2 + 2 * len(sizes)) + "|")  # noqa: T201
    for task in tasks:
        state, _ = steps_per_s(task, None, args.steps)
        rgb = [steps_per_s(task, s, args.steps) for s in sizes]
        cells = [f"{r:.0f} ({r / state:.2f})" for r, _ in rgb] + [f"{o * 1e3:.0f}" for _, o in rgb]
        print(f"| {task} | {state:.0f} | " + " | ".join(cells) + " |")  # noqa: T201


if __name__ == "__main__":
    main()
