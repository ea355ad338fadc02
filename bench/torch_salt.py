#!/usr/bin/env python3
"""The SALT model (bench/salt_torch.py, the one PyTorch definition) timed for `salt bench learner`:
same networks, sizes, ELBO and EM procedure (one encoder forward per step; M: encoders held fixed, backward through the
generative networks, Adam on them; then E: the generative networks rerun, full backward, Adam on
the encoders). Prints one JSON object; with --serve, one per stdin line after {"ready": true}
(paired rounds). Not part of the tests."""
import argparse, json, math, statistics, sys, time

import torch

from salt_torch import PRESETS, Salt, elbo, model_config

BATCH = {"paper": 100, "small": 64, "tiny": 8}  # the presets' batch sizes


def params(mods):
    return [p for m in mods for p in m.parameters()]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--serve", action="store_true")
    ap.add_argument("--matmul", choices=["f32", "bf16"], default="f32",
                    help="bf16: oneDNN rounds the inputs of fp32 matmuls to bf16 (AMX), sums in fp32")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.matmul == "bf16":
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
        torch.backends.mkldnn.rnn.fp32_precision = "bf16"
    torch.manual_seed(0)
    c, b = model_config(a.preset), BATCH[a.preset]
    m = Salt(c)
    t = c["segments"] * c["segment_len"]
    opt_e = torch.optim.Adam(params(m.encoders()), lr=5e-5)
    opt_m = torch.optim.Adam(params(m.generative()), lr=5e-5)
    opt_all = torch.optim.Adam(m.parameters(), lr=5e-5)
    obs, act = torch.randn(b, t + 1, c["obs_dim"]), torch.rand(b, t, c["act_dim"]) * 2 - 1
    goal, score = torch.randn(b, c["goal_dim"]), -torch.rand(b, c["segments"])
    loss = lambda enc: -elbo(m.elbo_terms(obs, act, goal, score, encoded=enc))

    def em_step():
        # The M-step, then the E-step on the same encoder forward (as salt-shared's em_step): the
        # M-step's loss sees the posterior samples detached, the E-step's the live graph.
        enc = m.encode(obs.transpose(0, 1), act.transpose(0, 1))
        opt_m.zero_grad(set_to_none=False)
        loss([tuple(None if e is None else e.detach() for e in part) for part in enc]).backward()
        opt_m.step()
        opt_e.zero_grad(set_to_none=False)
        loss(enc).backward()
        opt_e.step()

    def full_pass():
        opt_all.zero_grad(set_to_none=False)
        loss(None).backward()
        opt_all.step()

    def timed(f):
        t = time.perf_counter(); f(); return (time.perf_counter() - t) * 1e3

    em_step(); full_pass()  # warm-up
    if a.serve:
        # Paired rounds for `salt bench learner`: one EM step and one joint pass per stdin line.
        print(json.dumps({"ready": True}), flush=True)
        for _ in sys.stdin:
            print(json.dumps({"ms_per_step": timed(em_step), "ms_per_full_pass": timed(full_pass)}), flush=True)
        return
    em, full = [], []
    for _ in range(a.repeats):
        em.append(timed(em_step))
        full.append(timed(full_pass))
    print(json.dumps({"preset": a.preset, "threads": a.threads, "torch": torch.__version__,
                      "ms_per_step": statistics.median(em), "ms_per_full_pass": statistics.median(full)}))


if __name__ == "__main__":
    main()
