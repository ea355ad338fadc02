#!/usr/bin/env python3
"""The SALT model of salt-shared in PyTorch, for `salt bench learner`: same networks, sizes, ELBO
and EM procedure (one encoder forward per step; M: encoders held fixed, backward through the
generative networks, Adam on them; then E: the generative networks rerun, full backward, Adam on
the encoders). Prints one JSON object; with --serve, one per stdin line after {"ready": true}
(paired rounds). Not part of the tests."""
import argparse, json, math, statistics, sys, time

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {  # hidden, state_dim, skill_dim, gru_layers, batch
    "paper": (256, 32, 256, 4, 100),
    "small": (64, 16, 32, 2, 64),
    "tiny": (16, 4, 6, 1, 8),
}
H, K, OBS, ACT, GOAL, MIN_STD = 10, 4, 29, 8, 2, 1e-3


class Head(nn.Module):
    def __init__(self, i, o):
        super().__init__()
        self.mean, self.std = nn.Linear(i, o), nn.Linear(i, o)

    def forward(self, x):
        return self.mean(x), F.softplus(self.std(x)) + MIN_STD


class GaussMlp(nn.Module):
    def __init__(self, i, h, o):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU())
        self.head = Head(h, o)

    def forward(self, x):
        return self.head(self.trunk(x))


def embed(o, h):
    return nn.Sequential(nn.Linear(o, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU())


def loglik(x, m, s):
    return (-0.5 * ((x - m) / s) ** 2 - s.log() - 0.5 * math.log(2 * math.pi)).sum()


def kl(mq, sq, mp, sp):
    return ((sp / sq).log() + (sq ** 2 + (mq - mp) ** 2) / (2 * sp ** 2) - 0.5).sum()


class Salt(nn.Module):
    def __init__(self, h, s, z, layers):
        super().__init__()
        self.se_embed, self.se_gru, self.se_head = embed(OBS, h), nn.GRU(h + ACT, h, layers), Head(h, s)
        self.sk_embed = embed(OBS, h)
        self.sk_gru = nn.GRU(h + ACT, h, layers, bidirectional=True)
        self.sk_state, self.sk_head = nn.Linear(s, h), Head(3 * h, z)
        self.prior, self.dyn = GaussMlp(s, h, z), GaussMlp(s + z, h, s)
        self.dec, self.obs_dec = GaussMlp(s + z, h, OBS), GaussMlp(s, h, OBS)
        self.score, self.policy = GaussMlp(s + z + GOAL, h, 1), GaussMlp(OBS + z, h, ACT)
        self.encoders = [self.se_embed, self.se_gru, self.se_head, self.sk_embed, self.sk_gru, self.sk_state, self.sk_head]
        self.generative = [self.prior, self.dyn, self.dec, self.obs_dec, self.score, self.policy]

    def encode(self, obs, act):
        # obs [T+1, B, o], act [T, B, a] (time-major, as nn.GRU wants)
        t1, b, _ = obs.shape
        prev_a = torch.cat([torch.zeros(1, b, ACT), act], 0)
        out, _ = self.se_gru(torch.cat([self.se_embed(obs), prev_a], -1))
        ms, ss = self.se_head(out[::H])  # boundaries 0, H, ..., KH: [K+1, B, S]
        s = ms + ss * torch.randn_like(ms)
        seg_o = obs[:-1].reshape(K, H, b, OBS).permute(1, 0, 2, 3).reshape(H, K * b, OBS)
        seg_a = act.reshape(K, H, b, ACT).permute(1, 0, 2, 3).reshape(H, K * b, ACT)
        out, _ = self.sk_gru(torch.cat([self.sk_embed(seg_o), seg_a], -1))
        hid = out.shape[-1] // 2
        summary = torch.cat([out[-1, :, :hid], out[0, :, hid:], self.sk_state(s[:K].reshape(K * b, -1))], -1)
        mz, sz = self.sk_head(summary)
        z = mz + sz * torch.randn_like(mz)
        return ms, ss, s, mz, sz, z

    def elbo(self, obs, act, goal, score, enc):
        ms, ss, s, mz, sz, z = enc
        t1, b, _ = obs.shape
        sk = s[:K].reshape(K * b, -1)
        mp, sp = self.prior(sk)
        md, sd = self.dyn(torch.cat([sk, z], -1))
        alpha = (torch.arange(H, dtype=torch.float32) + 1) / H
        s0, s1 = s[:K].unsqueeze(1), s[1:].unsqueeze(1)  # [K,1,B,S]
        interp = s0 + alpha.view(1, H, 1, 1) * (s1 - s0)
        zz = z.view(K, 1, b, -1).expand(K, H, b, z.shape[-1])
        mo, so = self.dec(torch.cat([interp, zz], -1).reshape(K * H * b, -1))
        m0, s0_ = self.obs_dec(s[0])
        msc, ssc = self.score(torch.cat([sk, z, goal.repeat(K, 1)], -1))
        mpol, spol = self.policy(torch.cat([obs[:-1].reshape(K * H * b, OBS), zz.reshape(K * H * b, -1)], -1))
        terms = (loglik(obs[0], m0, s0_) + loglik(obs[1:].reshape(-1, OBS), mo, so)
                 + loglik(score.t().reshape(-1, 1), msc, ssc) + loglik(act.reshape(-1, ACT), mpol, spol)
                 - kl(ms[0], ss[0], torch.zeros_like(ms[0]), torch.ones_like(ss[0]))
                 - kl(ms[1:].reshape(K * b, -1), ss[1:].reshape(K * b, -1), md, sd) - kl(mz, sz, mp, sp))
        return -terms / b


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
    h, s, z, layers, b = PRESETS[a.preset]
    m = Salt(h, s, z, layers)
    opt_e = torch.optim.Adam(params(m.encoders), lr=5e-5)
    opt_m = torch.optim.Adam(params(m.generative), lr=5e-5)
    opt_all = torch.optim.Adam(m.parameters(), lr=5e-5)
    obs, act = torch.randn(K * H + 1, b, OBS), torch.rand(K * H, b, ACT) * 2 - 1
    goal, score = torch.randn(b, GOAL), -torch.rand(b, K)

    def em_step():
        # The M-step, then the E-step on the same encoder forward (as salt-shared's em_step): the
        # M-step's loss sees the posterior samples detached, the E-step's the live graph.
        enc = m.encode(obs, act)
        opt_m.zero_grad(set_to_none=False)
        m.elbo(obs, act, goal, score, [e.detach() for e in enc]).backward()
        opt_m.step()
        opt_e.zero_grad(set_to_none=False)
        m.elbo(obs, act, goal, score, enc).backward()
        opt_e.step()

    def full_pass():
        opt_all.zero_grad(set_to_none=False)
        m.elbo(obs, act, goal, score, m.encode(obs, act)).backward()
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
