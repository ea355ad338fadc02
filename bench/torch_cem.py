#!/usr/bin/env python3
"""One CEM iteration of the SALT planner in PyTorch (prior, dynamics and score MLPs rolled out over
the horizon for the whole population), for `salt bench planner`. Prints one JSON object.

With --serve it stays alive for a paired comparison: it prints {"ready": true} after warming up,
then times one decision (--iterations iterations) per line read from stdin and prints one JSON
object per decision, so that `salt bench planner` can alternate its rounds with these."""
import argparse, json, statistics, sys, time

import torch
import torch.nn as nn
import torch.nn.functional as F

from salt_torch import PRESETS  # hidden, state_dim, skill_dim, gru_layers


def mlp(i, h, o):
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--population", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--envs", type=int, default=1, help="environments planned together, each with its own S_0 and goal")
    ap.add_argument("--serve", action="store_true")
    ap.add_argument("--matmul", choices=["f32", "bf16"], default="f32",
                    help="bf16: oneDNN rounds the inputs of fp32 matmuls to bf16 (AMX), sums in fp32")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.matmul == "bf16":
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
    h, s, z, _ = PRESETS[a.preset]
    prior_trunk = nn.Sequential(nn.Linear(s, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU())
    prior_mean, prior_std = nn.Linear(h, z), nn.Linear(h, z)
    dyn, score = mlp(s + z, h, s), mlp(s + z + 2, h, 1)
    n, pop = a.envs, a.population
    s0, goal = torch.randn(n, s), torch.randn(n, 2)
    mean, std = torch.zeros(n, a.horizon, z), torch.ones(n, a.horizon, z)
    elites = pop // 2

    @torch.no_grad()
    def iteration(mean, std):
        # Rows are environment-major: environment e's population is rows e*pop .. (e+1)*pop.
        eps = (mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(n, pop, a.horizon, z)).reshape(n * pop, a.horizon, z)
        st, total = s0.repeat_interleave(pop, 0), torch.zeros(n * pop)
        g = goal.repeat_interleave(pop, 0)
        # As the Rust rollout: the prior runs once per environment on its S_0 at the first step,
        # and the state after the last skill (never scored) is not computed.
        for k in range(a.horizon):
            t = prior_trunk(s0).repeat_interleave(pop, 0) if k == 0 else prior_trunk(st)
            zk = prior_mean(t) + (F.softplus(prior_std(t)) + 1e-3) * eps[:, k]
            total += score(torch.cat([st, zk, g], -1)).squeeze(-1)
            if k + 1 < a.horizon:
                st = dyn(torch.cat([st, zk], -1))
        idx = total.view(n, pop).topk(elites, dim=1).indices
        e = eps.view(n, pop, a.horizon, z).gather(1, idx[:, :, None, None].expand(n, elites, a.horizon, z))
        return e.mean(1), e.std(1, unbiased=False).clamp_min(0.05)

    def decision():
        t = time.perf_counter()
        m, sd = mean, std
        for _ in range(a.iterations):
            m, sd = iteration(m, sd)
        return (time.perf_counter() - t) * 1e3 / a.iterations

    for _ in range(3):
        iteration(mean, std)
    if a.serve:
        print(json.dumps({"ready": True}), flush=True)
        for _ in sys.stdin:
            print(json.dumps({"ms_per_iteration": decision()}), flush=True)
        return
    times = [decision() for _ in range(5)]
    print(json.dumps({"preset": a.preset, "threads": a.threads, "envs": n, "ms_per_iteration": statistics.median(times)}))


if __name__ == "__main__":
    main()
