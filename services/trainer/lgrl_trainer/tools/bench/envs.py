"""Raw env stepping: one env in this process, and the trainer's worker layout (one collector
subprocess stepping every env in a flat loop)."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np


def raw_env_fps(env_id: str, steps: int, seed: int, fast_obs: bool) -> float:
    """Steps per second of one env, random actions, reset on episode end; 10% warm-up."""
    import gymnasium as gym
    import minigrid  # noqa: F401

    from lgrl_trainer.grounding.observation import install_fast_obs

    env = gym.make(env_id).unwrapped
    if fast_obs:
        install_fast_obs(env)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, env.action_space.n, size=steps + steps // 10).tolist()
    warm = steps // 10
    t0 = 0.0
    for k, a in enumerate(actions):
        if k == warm:
            t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    fps = steps / (time.perf_counter() - t0)
    env.close()
    return fps


def _workers_main(conn, env_id: str, num_envs: int, steps: int, seed: int) -> None:
    from lgrl_trainer.rl.vec_env import make_env

    envs = [make_env(env_id) for _ in range(num_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    rng = np.random.default_rng(seed)
    rounds = max(1, steps // num_envs)
    warm = max(1, rounds // 10)
    t0 = 0.0
    for r in range(rounds + warm):
        if r == warm:
            t0 = time.perf_counter()
        for env, a in zip(envs, rng.integers(0, 7, size=num_envs).tolist()):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
    conn.send(rounds * num_envs / (time.perf_counter() - t0))
    conn.close()


def raw_env_fps_workers(env_id: str, num_envs: int, steps: int, seed: int) -> float:
    """The trainer's layout: one collector subprocess steps all envs; this process waits."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_workers_main, args=(child, env_id, num_envs, steps, seed), name="bench-workers")
    proc.start()
    child.close()
    try:
        return float(parent.recv())
    finally:
        proc.join(timeout=30)
        parent.close()
