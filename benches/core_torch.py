"""PyTorch (eager, CPU) version of benches/core.rs: the same model, steps and JSON output.

Model: observation 32 -> Linear -> learned positions -> 4 pre-LN blocks (4-head causal attention
via scaled_dot_product_attention, 4x ReLU MLP) -> LN -> Linear to 4 classes; cross-entropy at all
2048 positions of a 32x64 batch; AdamW. Modes: train, forward (no_grad), controller (rank-16
linear controller after block 2, model frozen, gradients through the frozen upper blocks), infer
(one incremental step for B=256 sequences with a KV cache, inference_mode), meta (the
metacontroller of src/stages/meta/model.rs at the cpu preset's sizes after block 2 of the frozen
model, on a 64x32 batch: GRU embedder and history, encoder, step-by-step switch and temporal
integration, rank-16 hypernetwork decoder; loss NLL + alpha KL; AdamW).

Usage: python3 benches/core_torch.py --mode train --d 64 --threads 1 --seconds 3 [--input onehot]
(torch is not a project dependency: install it into a cache folder and put it on PYTHONPATH,
with its dependencies: `pip install --target DIR torch==2.15.0`. The registry's Linux wheel
loads its CUDA libraries when imported, even on a machine without a GPU, so `--no-deps` gives a
torch that cannot be imported.)
"""

import argparse
import json
import resource
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, LAYERS, HEADS, CLASSES, BATCH, SEQ = 32, 4, 4, 4, 32, 64
# `--input onehot`: the grid's egocentric one-hot view, 13 x 13 cells of 13 channels.
ONEHOT_CELLS, ONEHOT_CHANNELS = 169, 13
INFER_BATCH, CTRL_LAYER, CTRL_RANK = 256, 2, 16
# The cpu preset's MetaConfig (src/stages/meta/mod.rs) and the bench's batch.
META_BATCH, META_SEQ = 64, 32
N_Z, N_H, N_S, ENC_HIDDEN, SWITCH_HIDDEN, DEC_HIDDEN, META_RANK = 8, 32, 32, 64, 32, 32, 16
META_LR, META_WD, META_ALPHA = 3e-3, 0.03, 0.1


class Block(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, 4 * d)
        self.fc2 = nn.Linear(4 * d, d)

    def forward(self, e):
        b, t, d = e.shape
        q, k, v = self.qkv(self.ln1(e)).view(b, t, 3, HEADS, d // HEADS).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        e = e + self.out(a.transpose(1, 2).reshape(b, t, d))
        return e + self.fc2(F.relu(self.fc1(self.ln2(e))))


def inputs(rows, onehot):
    """Observations for `rows` positions, as benches/core.rs draws them: one-hot rows (cell c of
    row r shows channel (r + c) mod 13 unless (7r + 3c) mod 5 = 0) or standard normals."""
    if not onehot:
        return torch.randn(rows, OBS)
    r = torch.arange(rows).unsqueeze(1)
    c = torch.arange(ONEHOT_CELLS).unsqueeze(0)
    on = ((7 * r + 3 * c) % 5 != 0).float()
    x = torch.zeros(rows, ONEHOT_CELLS, ONEHOT_CHANNELS)
    x.scatter_(2, ((r + c) % ONEHOT_CHANNELS).unsqueeze(2), on.unsqueeze(2))
    return x.view(rows, ONEHOT_CELLS * ONEHOT_CHANNELS)


class Model(nn.Module):
    def __init__(self, d, obs):
        super().__init__()
        self.embed = nn.Linear(obs, d)
        self.pos = nn.Parameter(0.02 * torch.randn(SEQ, d))
        self.blocks = nn.ModuleList([Block(d) for _ in range(LAYERS)])
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, CLASSES)

    def embed_pos(self, x):
        return self.embed(x) + self.pos[: x.shape[1]]

    def forward(self, x):
        e = self.embed_pos(x)
        for blk in self.blocks:
            e = blk(e)
        return self.head(self.ln_f(e))

    @torch.inference_mode()
    def step(self, obs, t, kc, vc):
        """One time step for B sequences: obs [B, obs] -> logits [B, CLASSES]; caches [L, B, H, T, dh]."""
        b, d = obs.shape[0], self.pos.shape[1]
        e = self.embed(obs) + self.pos[t]
        for li, blk in enumerate(self.blocks):
            q, k, v = blk.qkv(blk.ln1(e)).view(b, 3, HEADS, d // HEADS).unbind(1)
            kc[li, :, :, t] = k
            vc[li, :, :, t] = v
            s = torch.einsum("bhd,bhtd->bht", q, kc[li, :, :, : t + 1]) / (d // HEADS) ** 0.5
            a = torch.einsum("bht,bhtd->bhd", s.softmax(-1), vc[li, :, :, : t + 1])
            e = e + blk.out(a.reshape(b, d))
            e = e + blk.fc2(F.relu(blk.fc1(blk.ln2(e))))
        return self.head(self.ln_f(e))


class Metacontroller(nn.Module):
    """Eqs. 11-18 as src/stages/meta/model.rs computes them (embedder = last, one GRU layer)."""

    def __init__(self, d):
        super().__init__()
        self.embedder = nn.GRU(d, N_S, batch_first=True)
        self.history = nn.GRU(d, N_H, batch_first=True)
        self.encoder = nn.Sequential(nn.Linear(d + N_H + N_S, ENC_HIDDEN), nn.ReLU(),
                                     nn.Linear(ENC_HIDDEN, 2 * N_Z))
        self.switch = nn.Sequential(nn.Linear(d + N_H + N_Z, SWITCH_HIDDEN), nn.ReLU(),
                                    nn.Linear(SWITCH_HIDDEN, 1))
        self.dec_hidden = nn.Linear(N_Z, DEC_HIDDEN)
        self.dec_up = nn.Linear(DEC_HIDDEN, d * META_RANK)
        self.dec_down = nn.Linear(DEC_HIDDEN, META_RANK * d)
        nn.init.zeros_(self.dec_up.weight)

    def forward(self, e, eps):
        b, t, d = e.shape
        seq = self.embedder(e)[0][:, -1:].expand(b, t, N_S)
        h = self.history(e)[0]
        h_prev = torch.cat([torch.zeros(b, 1, N_H), h[:, :-1]], 1)
        mu, logvar = self.encoder(torch.cat([e, h_prev, seq], 2)).split(N_Z, 2)
        z_tilde = mu + torch.exp(0.5 * logvar) * eps
        z_prev, zs = z_tilde[:, 0], [z_tilde[:, 0]]
        for s in range(1, t):
            beta = torch.sigmoid(self.switch(torch.cat([e[:, s], h_prev[:, s], z_prev], 1)))
            z_prev = z_prev + beta * (z_tilde[:, s] - z_prev)
            zs.append(z_prev)
        hid = F.relu(self.dec_hidden(torch.stack(zs, 1)))
        up = self.dec_up(hid).view(b * t, d, META_RANK)
        down = self.dec_down(hid).view(b * t, META_RANK, d)
        u = torch.bmm(up, torch.bmm(down, e.reshape(b * t, d, 1)))
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).sum()
        return e + u.view(b, t, d), kl


def fwd_flops_per_token(obs, d, t):
    return 2 * obs * d + LAYERS * (24 * d * d + 4 * t * d) + 2 * d * CLASSES


def timed(seconds, step):
    """Steps per second of wall time and of this process's CPU time (as benches/core.rs)."""
    for _ in range(3):
        step()
    start, cpu, n = time.perf_counter(), time.process_time(), 0
    while n < 5 or time.perf_counter() - start < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - start), n / (time.process_time() - cpu)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--mode", required=True)
    p.add_argument("--d", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--input", choices=["randn", "onehot"], default="randn")
    a = p.parse_args()
    onehot = a.input == "onehot"
    obs_dim = ONEHOT_CELLS * ONEHOT_CHANNELS if onehot else OBS
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    d = a.d
    model = Model(d, obs_dim)
    x = inputs(BATCH * SEQ, onehot).view(BATCH, SEQ, obs_dim)
    y = (torch.arange(BATCH * SEQ) * 7 % CLASSES).view(BATCH, SEQ)
    tokens = BATCH * SEQ
    fwd = fwd_flops_per_token(obs_dim, d, SEQ) * tokens
    if a.mode == "train":
        opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.03)

        def step():
            loss = F.cross_entropy(model(x).reshape(-1, CLASSES), y.reshape(-1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        sps, flops = timed(a.seconds, step), 3 * fwd
    elif a.mode == "forward":

        def step():
            with torch.no_grad():
                F.cross_entropy(model(x).reshape(-1, CLASSES), y.reshape(-1))

        sps, flops = timed(a.seconds, step), fwd
    elif a.mode == "controller":
        model.requires_grad_(False)
        down = nn.Linear(d, CTRL_RANK, bias=False)
        up = nn.Linear(CTRL_RANK, d, bias=False)
        opt = torch.optim.AdamW(list(down.parameters()) + list(up.parameters()), lr=1e-3, weight_decay=0.03)

        def step():
            e = model.embed_pos(x)
            for blk in model.blocks[:CTRL_LAYER]:
                e = blk(e)
            e = e + up(down(e))
            for blk in model.blocks[CTRL_LAYER:]:
                e = blk(e)
            loss = F.cross_entropy(model.head(model.ln_f(e)).reshape(-1, CLASSES), y.reshape(-1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        upper = (LAYERS - CTRL_LAYER) * (24 * d * d + 4 * SEQ * d) + 2 * d * CLASSES
        sps, flops = timed(a.seconds, step), fwd + tokens * (upper + 3 * 4 * d * CTRL_RANK)
    elif a.mode == "infer":
        obs = inputs(INFER_BATCH, onehot)
        kc = torch.zeros(LAYERS, INFER_BATCH, HEADS, SEQ, d // HEADS)
        vc = torch.zeros_like(kc)
        state = {"t": 0}

        def step():
            if state["t"] == SEQ:
                state["t"] = 0
            model.step(obs, state["t"], kc, vc)
            state["t"] += 1

        per = 2 * obs_dim * d + LAYERS * (24 * d * d + 2 * (SEQ + 1) * d) + 2 * d * CLASSES
        sps, flops = timed(a.seconds, step), per * INFER_BATCH
    elif a.mode == "meta":
        model.requires_grad_(False)
        meta = Metacontroller(d)
        opt = torch.optim.AdamW(meta.parameters(), lr=META_LR, weight_decay=META_WD)
        b, t = META_BATCH, META_SEQ
        xm = inputs(b * t, onehot).view(b, t, obs_dim)
        ym = (torch.arange(b * t) * 7 % CLASSES)
        eps = torch.randn(b, t, N_Z)

        def step():
            e = model.embed_pos(xm)
            for blk in model.blocks[:CTRL_LAYER]:
                e = blk(e)
            e, kl = meta(e, eps)
            for blk in model.blocks[CTRL_LAYER:]:
                e = blk(e)
            nll = F.cross_entropy(model.head(model.ln_f(e)).reshape(-1, CLASSES), ym)
            loss = nll + META_ALPHA * kl / (b * t)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        # The same count as benches/core.rs.
        tok = b * t
        upper = (LAYERS - CTRL_LAYER) * (24 * d * d + 4 * t * d) + 2 * d * CLASSES
        gru = lambda i, h: 2 * 3 * h * (i + h)
        per = (gru(d, N_S) + gru(d, N_H) + 2 * (d + N_H + N_S) * ENC_HIDDEN + 2 * ENC_HIDDEN * 2 * N_Z
               + 2 * (d + N_H + N_Z) * SWITCH_HIDDEN + 2 * SWITCH_HIDDEN + 2 * N_Z * DEC_HIDDEN
               + 2 * 2 * DEC_HIDDEN * d * META_RANK + 2 * 2 * d * META_RANK)
        sps, flops = timed(a.seconds, step), fwd_flops_per_token(obs_dim, d, t) * tok + tok * (upper + 3 * per)
    else:
        raise SystemExit(f"unknown --mode {a.mode}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"impl": "torch", "mode": a.mode, "d": d, "threads": a.threads,
                      "steps_per_s": round(sps[0], 3), "steps_per_cpu_s": round(sps[1], 3),
                      "gflops": round(sps[0] * flops / 1e9, 2),
                      "peak_rss_mib": round(peak, 1)}))


if __name__ == "__main__":
    main()
