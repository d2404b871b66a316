"""MuJoCo's Ant-v5 `env.step` per second on one core, random actions: the baseline of
`tempo bench env --env ant --mujoco` (run by it in the same run; never in CI).

Needs the `mujoco` and `gymnasium` wheels from the Python package registry, e.g.
`pip install --target /tmp/pymj mujoco gymnasium imageio packaging` and
`PYTHONPATH=/tmp/pymj`.
Prints one JSON line: {"steps_per_s": ..., "steps": ..., "resets": ...}.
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
    a = p.parse_args()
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


if __name__ == "__main__":
    main()
