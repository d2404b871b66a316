"""MuJoCo's Ant-v5 `env.step` per second on one core, random actions: the baseline of
`tempo bench env --env ant --mujoco` (run by it in the same run; never in CI).

Needs the `mujoco` and `gymnasium` wheels from the Python package registry, e.g.
`pip install --target /tmp/pymj mujoco gymnasium imageio packaging` and
`PYTHONPATH=/tmp/pymj`.
Prints one JSON line: {"steps_per_s": ..., "steps": ..., "resets": ...}. With `--excursion`,
instead the largest excursion of MuJoCo's hinges past their ranges, in degrees, under the
controls of tests/ant_body.rs (every actuator at +1, at -1, bang-bang every 7 steps, 200 steps
each from a reset; and 200 episodes of 60 uniformly random controls): MuJoCo's limits are soft
constraints, the reference for docs/environments.md's "Joint limits".
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--excursion", action="store_true")
    a = p.parse_args()
    if a.excursion:
        print(json.dumps(excursions(a.seed)))
        return
    env = gym.make("Ant-v5")
    env.reset(seed=a.seed)
    rng = np.random.default_rng(a.seed)
    actions = rng.uniform(-1.0, 1.0, size=(4096, 8)).astype(np.float32)
    steps = resets = 0
    start = time.perf_counter()
    while time.perf_counter() - start < a.seconds:
        for i in range(256):
            _, _, terminated, truncated, _ = env.step(actions[(steps + i) % 4096])
            if terminated or truncated:
                env.reset()
                resets += 1
        steps += 256
    secs = time.perf_counter() - start
    print(json.dumps({"steps_per_s": steps / secs, "steps": steps, "resets": resets}))


def excursions(seed):
    env = gym.make("Ant-v5")
    model, data = env.unwrapped.model, env.unwrapped.data
    ranges = model.jnt_range[1:]  # the hinges (joint 0 is the free root)
    addr = model.jnt_qposadr[1:]
    rng = np.random.default_rng(seed)

    def past():
        q = data.qpos[addr]
        return float(np.degrees(np.maximum(ranges[:, 0] - q, q - ranges[:, 1]).clip(0).max()))

    saturated = 0.0
    for pattern in range(4):
        env.reset(seed=seed + pattern)
        c = np.zeros(8)
        for t in range(200):
            if t % 7 == 0:
                c[:] = (1.0, -1.0)[pattern] if pattern < 2 else rng.choice([-1.0, 1.0], 8)
            env.step(c)
            saturated = max(saturated, past())
    random = 0.0
    for episode in range(200):
        env.reset(seed=seed + 100 + episode)
        for _ in range(60):
            env.step(rng.uniform(-1.0, 1.0, 8))
            random = max(random, past())
    return {"saturated_deg": saturated, "random_deg": random}


if __name__ == "__main__":
    main()
