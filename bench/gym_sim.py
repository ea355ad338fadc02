"""Gymnasium-Robotics' maze environments stepped with random actions: the other side of
`salt bench sim`'s paired comparison (the same task family on the same MuJoCo, 3.17).

    python3 bench/gym_sim.py --env antmaze-medium --steps 4000

With --serve it stays alive: it prints {"ready": true} after a warm-up, then times --steps env
steps (resetting at the end of an episode, as ours does) per line read from stdin and prints
{"env_steps_per_s": ...} for each, so that `salt bench sim` can alternate its rounds with these.
Needs `pip install gymnasium-robotics mujoco==3.17.0`."""
import argparse, json, sys, time

import gymnasium as gym
import gymnasium_robotics

# Our environment names -> Gymnasium-Robotics' (the D4RL mazes, as Minari's datasets use them).
ENVS = {
    "antmaze-umaze": "AntMaze_UMaze-v5",
    "antmaze-medium": "AntMaze_Medium-v5",
    "antmaze-large": "AntMaze_Large-v5",
    "pointmaze-umaze": "PointMaze_UMaze-v3",
    "pointmaze-medium": "PointMaze_Medium-v3",
    "pointmaze-large": "PointMaze_Large-v3",
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="antmaze-medium", choices=sorted(ENVS))
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--serve", action="store_true")
    a = ap.parse_args()
    gym.register_envs(gymnasium_robotics)
    env = gym.make(ENVS[a.env])
    env.action_space.seed(1)
    seed = [0]

    def run(steps):
        env.reset(seed=seed[0])
        t = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                seed[0] += 1
                env.reset(seed=seed[0])
        return steps / (time.perf_counter() - t)

    run(200)  # warm-up
    if not a.serve:
        print(json.dumps({"env": a.env, "gymnasium_env": ENVS[a.env], "env_steps_per_s": run(a.steps)}))
        return
    print(json.dumps({"ready": True}), flush=True)
    for _ in sys.stdin:
        print(json.dumps({"env_steps_per_s": run(a.steps)}), flush=True)


main()
