#!/usr/bin/env python3
"""The SALT model of salt-shared in PyTorch, under the tensor names of its checkpoints.

`Salt(model_config).state_dict()` has exactly a checkpoint's network tensors (names, shapes,
order); `load_checkpoint` reads a checkpoint written by `salt train` (config and normalisation
from its header) and `save_checkpoint` writes a model back in the form `salt eval` accepts. The
ELBO terms follow `shared/src/salt/model.rs`; `elbo_terms(..., noise=False)` is its
`Pass::PosteriorMeans` (every posterior replaced by its mean).

Command line (the tests in `tests/torch_interop.rs` drive it):
  salt_torch.py manifest                        the parameter layout of every preset, as JSON
  salt_torch.py terms --checkpoint CK --batch B [--grads OUT]  ELBO terms on a batch file, as
      JSON (posterior means); with --grads, also the gradient of the mean -ELBO w.r.t. every
      tensor, written as safetensors under the tensors' names
  salt_torch.py roundtrip --checkpoint CK --out OUT   load into PyTorch and write back
  salt_torch.py fixture --out FILE               the reference fixture of tests/torch_reference.rs:
      a `tiny` model's parameters, one batch, its ELBO terms and gradients (posterior means)
"""
import argparse
import ctypes
import json
import math
import struct
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

# hidden, state_dim, skill_dim, gru_layers of `SaltConfig::preset`; the layout test in
# tests/torch_interop.rs fails if these drift from the Rust presets.
PRESETS = {"paper": (256, 32, 256, 4), "small": (64, 16, 32, 2), "tiny": (16, 4, 6, 1)}
FORMAT = "salt-checkpoint-v1"


def model_config(preset, obs_dim=29, act_dim=8, raw_state=False):
    """A preset's model config as `salt train` binds it to data of these dimensions."""
    hidden, state_dim, skill_dim, gru_layers = PRESETS[preset]
    return {"obs_dim": obs_dim, "act_dim": act_dim, "goal_dim": 2, "hidden": hidden, "policy_hidden": None,
            "state_dim": obs_dim if raw_state else state_dim, "skill_dim": skill_dim, "segment_len": 10,
            "segments": 4, "gru_layers": gru_layers, "min_std": 1e-3, "state_abstraction": not raw_state,
            "state_kl_weight": 1.0, "skill_e_step": "elbo"}


class Head(nn.Module):
    """mean = Linear(x), std = softplus(Linear(x)) + min_std."""

    def __init__(self, i, o, min_std):
        super().__init__()
        self.mean, self.std, self.min_std = nn.Linear(i, o), nn.Linear(i, o), min_std

    def forward(self, x):
        return self.mean(x), F.softplus(self.std(x)) + self.min_std


def mlp(i, h):
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU())


class GaussMlp(nn.Module):
    def __init__(self, i, h, o, min_std):
        super().__init__()
        self.trunk, self.head = mlp(i, h), Head(h, o, min_std)

    def forward(self, x):
        return self.head(self.trunk(x))


class Net(nn.Module):
    """A generative network (`<name>.net.trunk...`, `<name>.net.head...`)."""

    def __init__(self, i, h, o, min_std):
        super().__init__()
        self.net = GaussMlp(i, h, o, min_std)

    def forward(self, x):
        return self.net(x)


class StateEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        h = c["hidden"]
        self.embed = mlp(c["obs_dim"], h)
        self.gru = nn.GRU(h + c["act_dim"], h, c["gru_layers"])
        self.head = Head(h, c["state_dim"], c["min_std"])


class SkillEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        h = c["hidden"]
        self.embed = mlp(c["obs_dim"], h)
        self.gru = nn.GRU(h + c["act_dim"], h, c["gru_layers"], bidirectional=True)
        self.state_embed = nn.Linear(c["state_dim"], h)
        self.head = Head(3 * h, c["skill_dim"], c["min_std"])


def loglik(x, m, s):
    return (-0.5 * ((x - m) / s) ** 2 - s.log() - 0.5 * math.log(2 * math.pi)).sum()


def kl(mq, sq, mp, sp):
    return ((sp / sq).log() + (sq ** 2 + (mq - mp) ** 2) / (2 * sp ** 2) - 0.5).sum()


class Salt(nn.Module):
    """`c`: a checkpoint's `config.model` (see `model_config`)."""

    def __init__(self, c):
        super().__init__()
        self.c = dict(c)
        h, s, z, o, a, g = c["hidden"], c["state_dim"], c["skill_dim"], c["obs_dim"], c["act_dim"], c["goal_dim"]
        ms, ph = c["min_std"], c.get("policy_hidden") or h
        # Registration order is the checkpoint's parameter order (encoders, then generative).
        if c["state_abstraction"]:
            self.state_encoder = StateEncoder(c)
        self.skill_encoder = SkillEncoder(c)
        self.skill_prior = Net(s, h, z, ms)
        self.dynamics = Net(s + z, h, s, ms)
        self.segment_decoder = Net(s + z, h, o, ms)
        self.obs_decoder = Net(s, h, o, ms)
        self.score = Net(s + z + g, h, 1, ms)
        self.policy = Net(o + z, ph, a, ms)
        # Set by load_checkpoint: the header's normalisation and metadata.
        self.norm, self.metadata = None, {}

    def encoders(self):
        return [m for m in (getattr(self, "state_encoder", None), self.skill_encoder) if m is not None]

    def generative(self):
        return [self.skill_prior, self.dynamics, self.segment_decoder, self.obs_decoder, self.score, self.policy]

    def encode(self, obs, act, noise=True):
        """obs `[T+1, B, o]`, act `[T, B, a]` (time-major, normalised). Returns the boundary
        states' posterior (mean, std, sample) `[K+1, B, S]` and the skills' `[K*B, Z]`."""
        c = self.c
        hh, k, o, a = c["segment_len"], c["segments"], c["obs_dim"], c["act_dim"]
        b = obs.shape[1]
        draw = (lambda m, s: m + s * torch.randn_like(m)) if noise else (lambda m, s: m)
        if c["state_abstraction"]:
            se = self.state_encoder
            prev_a = torch.cat([torch.zeros(1, b, a, dtype=act.dtype), act], 0)  # a_{t-1}, a_{-1} = 0
            out, _ = se.gru(torch.cat([se.embed(obs), prev_a], -1))
            ms, ss = se.head(out[::hh])
            s = draw(ms, ss)
        else:  # raw-state variant: S_k = o_{kH}
            ms, ss, s = None, None, obs[::hh]
        sk = self.skill_encoder
        seg_o = obs[:-1].reshape(k, hh, b, o).permute(1, 0, 2, 3).reshape(hh, k * b, o)
        seg_a = act.reshape(k, hh, b, a).permute(1, 0, 2, 3).reshape(hh, k * b, a)
        out, _ = sk.gru(torch.cat([sk.embed(seg_o), seg_a], -1))
        h = c["hidden"]
        summary = torch.cat([out[-1, :, :h], out[0, :, h:], sk.state_embed(s[:k].reshape(k * b, -1))], -1)
        mz, sz = sk.head(summary)
        return (ms, ss, s), (mz, sz, draw(mz, sz))

    def elbo_terms(self, obs, act, goal, score, noise=True, encoded=None):
        """The ELBO's terms per window (averaged over the batch), as `ElboTerms`. Batch-major
        inputs as in `salt_shared::salt::Batch`: obs `[B, T+1, o]`, act `[B, T, a]`, goal
        `[B, g]`, score `[B, K]`, all normalised. `noise=False`: posterior means. `encoded`: an
        `encode` of this batch to reuse (the EM step's M-step holds it fixed)."""
        c = self.c
        hh, k, o, a = c["segment_len"], c["segments"], c["obs_dim"], c["act_dim"]
        b = obs.shape[0]
        obs, act = obs.transpose(0, 1), act.transpose(0, 1)
        (ms, ss, s), (mz, sz, z) = encoded if encoded is not None else self.encode(obs, act, noise)
        sk = s[:k].reshape(k * b, -1)
        mp, sp = self.skill_prior(sk)
        md, sd = self.dynamics(torch.cat([sk, z], -1))
        alpha = (torch.arange(hh, dtype=obs.dtype) + 1) / hh
        s0, s1 = s[:k].unsqueeze(1), s[1:].unsqueeze(1)  # [K, 1, B, S]
        interp = s0 + alpha.view(1, hh, 1, 1) * (s1 - s0)
        zz = z.view(k, 1, b, -1).expand(k, hh, b, z.shape[-1])
        mo, so = self.segment_decoder(torch.cat([interp, zz], -1).reshape(k * hh * b, -1))
        msc, ssc = self.score(torch.cat([sk, z, goal.repeat(k, 1)], -1))
        mpol, spol = self.policy(torch.cat([obs[:-1].reshape(k * hh * b, o), zz.reshape(k * hh * b, -1)], -1))
        t = {
            "rec_segment": loglik(obs[1:].reshape(-1, o), mo, so),
            "score": loglik(score.t().reshape(-1, 1), msc, ssc),
            "policy": loglik(act.reshape(-1, a), mpol, spol),
            "kl_z": kl(mz, sz, mp, sp),
            "action_mse": ((act.reshape(-1, a) - mpol) ** 2).sum() / (k * hh * a),
        }
        if c["state_abstraction"]:
            m0, s0_ = self.obs_decoder(s[0])
            t["rec_o0"] = loglik(obs[0], m0, s0_)
            t["kl_s0"] = kl(ms[0], ss[0], torch.zeros_like(ms[0]), torch.ones_like(ss[0]))
            t["kl_s"] = kl(ms[1:].reshape(k * b, -1), ss[1:].reshape(k * b, -1), md, sd)
        else:
            t["rec_o0"], t["kl_s0"] = torch.zeros(()), torch.zeros(())
            t["kl_s"] = -loglik(s[1:].reshape(k * b, -1), md, sd)
        return {name: v / b for name, v in t.items()}


def elbo(t):
    return t["rec_o0"] + t["rec_segment"] + t["score"] + t["policy"] - t["kl_s0"] - t["kl_s"] - t["kl_z"]


# ---- safetensors, read and written here (F32 only, as the checkpoints are) ----

def read_safetensors(path):
    with open(path, "rb") as f:
        buf = f.read()
    if len(buf) < 8:
        raise ValueError(f"{path}: not a safetensors file (too short)")
    (n,) = struct.unpack("<Q", buf[:8])
    if 8 + n > len(buf):
        raise ValueError(f"{path}: not a safetensors file (header of {n} bytes in a {len(buf)}-byte file)")
    header = json.loads(buf[8:8 + n])
    meta = header.pop("__metadata__", {}) or {}
    data = memoryview(buf)[8 + n:]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            raise ValueError(f"{path}: tensor '{name}' is {t['dtype']}, expected F32")
        lo, hi = t["data_offsets"]
        tensors[name] = torch.frombuffer(bytearray(data[lo:hi]), dtype=torch.float32).reshape(t["shape"])
    return meta, tensors


def write_safetensors(path, tensors, meta):
    header, chunks, off = {"__metadata__": meta}, [], 0
    for name, t in tensors.items():
        flat = t.detach().to(torch.float32).contiguous()
        raw = ctypes.string_at(flat.data_ptr(), flat.numel() * 4)  # little-endian f32, as safetensors
        header[name] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [off, off + len(raw)]}
        chunks.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(chunks))


NORM = ("norm.obs_mean", "norm.obs_std", "norm.goal_mean", "norm.goal_std", "norm.score_scale")


def load_checkpoint(path):
    """A checkpoint of `salt train` (or an online snapshot) as a `Salt` in eval mode, with its
    normalisation in `.norm` and its header in `.metadata`. Adam moments are not loaded."""
    meta, tensors = read_safetensors(path)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a SALT checkpoint (no 'format: {FORMAT}' metadata)")
    model = Salt(json.loads(meta["config"])["model"])
    expected = model.state_dict()
    missing = [n for n in expected if n not in tensors]
    if missing:
        raise ValueError(f"{path}: no tensor {missing[0]} ({len(missing)} missing)")
    for n, t in expected.items():
        if tuple(tensors[n].shape) != tuple(t.shape):
            raise ValueError(f"{path}: tensor {n} has shape {list(tensors[n].shape)}, the model's is {list(t.shape)}")
    model.load_state_dict({n: tensors[n] for n in expected})
    model.norm = {n: tensors[n] for n in NORM}
    model.metadata = meta
    return model.eval()


def save_checkpoint(model, path, config=None):
    """Write `model` as a checkpoint `salt eval` accepts: its network tensors, its `.norm`
    (identity normalisation if it has none) and the header it was loaded with. A model built in
    PyTorch needs `config`, the whole `{"model": ..., "train": ...}` of a `salt train` config."""
    c = model.c
    meta = dict(model.metadata)
    if config is not None:
        meta["config"] = json.dumps(config)
    if "config" not in meta:
        raise ValueError("save_checkpoint: the model was not loaded from a checkpoint; pass config={'model': ..., 'train': ...}")
    meta["format"] = FORMAT
    state = json.loads(meta.get("state", "{}"))
    state["adam_steps"] = []  # no Adam moments are written
    meta["state"] = json.dumps(state)
    norm = model.norm or {
        "norm.obs_mean": torch.zeros(c["obs_dim"]), "norm.obs_std": torch.ones(c["obs_dim"]),
        "norm.goal_mean": torch.zeros(c["goal_dim"]), "norm.goal_std": torch.ones(c["goal_dim"]),
        "norm.score_scale": torch.ones(1),
    }
    write_safetensors(path, {**model.state_dict(), **norm}, meta)


def manifest():
    """Names, shapes and dtypes of every preset's parameters (antmaze dimensions), SALT and raw-state."""
    out = {}
    for preset in PRESETS:
        for raw in (False, True):
            c = model_config(preset, raw_state=raw)
            out[preset + ("-raw-state" if raw else "")] = {
                "config": c,
                "tensors": [[n, list(t.shape), "F32"] for n, t in Salt(c).state_dict().items()],
            }
    return out


def fixture(path, seed=0):
    """A `tiny` model (antmaze dimensions) with PyTorch's initialisation, one random batch, and
    PyTorch's ELBO terms and gradients on it at the posterior means: what our engine must
    reproduce without torch (`tests/torch_reference.rs`)."""
    torch.manual_seed(seed)
    c = model_config("tiny")
    model = Salt(c)
    b, t, k = 4, c["segments"] * c["segment_len"], c["segments"]
    batch = {"obs": torch.randn(b, t + 1, c["obs_dim"]), "act": torch.rand(b, t, c["act_dim"]) * 2 - 1,
             "goal": torch.randn(b, c["goal_dim"]), "score": -3 * torch.rand(b, k)}
    terms = model.elbo_terms(batch["obs"], batch["act"], batch["goal"], batch["score"], noise=False)
    (-elbo(terms)).backward()
    tensors = {f"batch.{n}": v for n, v in batch.items()}
    for n, p in model.named_parameters():
        tensors[f"param.{n}"] = p
        tensors[f"grad.{n}"] = p.grad if p.grad is not None else torch.zeros_like(p)
    meta = {"config": json.dumps(c), "terms": json.dumps({n: float(v) for n, v in terms.items()}),
            "torch": torch.__version__, "seed": str(seed)}
    write_safetensors(path, tensors, meta)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("manifest")
    t = sub.add_parser("terms")
    t.add_argument("--checkpoint", required=True)
    t.add_argument("--batch", required=True, help="safetensors with obs [B,T+1,o], act [B,T,a], goal [B,g], score [B,K]")
    t.add_argument("--grads", help="also write d(-ELBO)/d(tensor) here")
    r = sub.add_parser("roundtrip")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--out", required=True)
    f = sub.add_parser("fixture")
    f.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.cmd == "manifest":
        json.dump(manifest(), sys.stdout, indent=1)
        print()
    elif a.cmd == "terms":
        model = load_checkpoint(a.checkpoint)
        _, batch = read_safetensors(a.batch)
        terms = model.elbo_terms(batch["obs"], batch["act"], batch["goal"], batch["score"], noise=False)
        if a.grads:
            model.zero_grad()
            (-elbo(terms)).backward()
            write_safetensors(a.grads, {n: p.grad if p.grad is not None else torch.zeros_like(p) for n, p in model.named_parameters()}, {})
        print(json.dumps({n: float(v) for n, v in terms.items()}))
    elif a.cmd == "roundtrip":
        save_checkpoint(load_checkpoint(a.checkpoint), a.out)
    elif a.cmd == "fixture":
        fixture(a.out)


if __name__ == "__main__":
    main()
