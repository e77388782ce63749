#!/usr/bin/env python3
"""relockit's training step and feature inference, rebuilt in PyTorch, timed next to relockit's.

Runs `relockit bench train --json` (same arguments), reads the resolved config from it, builds the
same Siamese U-Net (widths, D per level, 3x3 "same" convolutions + ReLU, 2x2 max-pooling, nearest
upsampling, skip concatenation, 1x1 heads), the same per-level loss (contrastive positives and
negatives, one Gauss-Newton step with the closed-form 2x2 inverse, bilinear border sampling with
align_corners) on the same batch shape (pairs, crop, matches, non-matches), and the same Adam step,
then prints both step times, both inference times and the ratios.

    pip install torch numpy
    python bench/torch_unet_step.py --relockit target/release/relockit [--config C | --preset P]
        [--size S] [--steps N] [--threads T]

Sample positions are random (as in `relockit bench train`): the figures are speed, not accuracy.
"""
import argparse
import json
import math
import statistics
import subprocess
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(self, i, o):
        super().__init__()
        self.first = nn.Conv2d(i, o, 3, padding=1)
        self.second = nn.Conv2d(o, o, 3, padding=1)

    def forward(self, x):
        return F.relu(self.second(F.relu(self.first(x))))


class UNet(nn.Module):
    def __init__(self, model):
        super().__init__()
        w = model["widths"]
        dims = [model["feature_dims"][l] if l < len(model["feature_dims"]) else model["feature_dim"]
                for l in range(len(w))]
        self.encoder = nn.ModuleList(
            [Block(model["in_channels"] if l == 0 else w[l - 1], w[l]) for l in range(len(w))])
        self.decoder = nn.ModuleList([Block(w[l + 1] + w[l], w[l]) for l in range(len(w) - 1)])
        self.heads = nn.ModuleList([nn.Conv2d(w[l], dims[l], 1) for l in range(len(w))])

    def forward(self, x):
        levels = len(self.encoder)
        skips = []
        x = x - 0.5
        for l, block in enumerate(self.encoder):
            if l > 0:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        out = [self.heads[levels - 1](x)]
        for l in reversed(range(levels - 1)):
            up = F.interpolate(x, scale_factor=2, mode="nearest")
            x = self.decoder[l](torch.cat([up, skips[l]], 1))
            out.append(self.heads[l](x))
        return out[::-1]


def sample(f, grid):
    return F.grid_sample(f, grid, mode="bilinear", padding_mode="border", align_corners=True)


def level_loss(fa, fb, t, loss):
    b, d = fa.shape[:2]
    n, m = t["a_pos"].shape[2], t["a_neg"].shape[2]
    dot = lambda x, y: (x * y).sum(1, keepdim=True)
    f_t = sample(fa, t["a_pos"]).reshape(b, d, n)
    pts = sample(fb, t["b_pts"])
    three = lambda k: pts[:, :, k, :]
    diff = f_t - three(0)
    positive = dot(diff, diff).mean()
    dn = sample(fa, t["a_neg"]).reshape(b, d, m) - sample(fb, t["b_neg"]).reshape(b, d, m)
    dist = (dot(dn, dn) + 1e-12).sqrt()
    negative = (loss["margin"] - dist).clamp_min(0).pow(2).mean()
    h2 = 2.0 * loss["derivative_step"]
    r = three(1) - f_t
    jx, jy = (three(2) - three(3)) / h2, (three(4) - three(5)) / h2
    h11, h12, h22 = dot(jx, jx) + loss["gn_eps"], dot(jx, jy), dot(jy, jy) + loss["gn_eps"]
    b1, b2 = dot(jx, r), dot(jy, r)
    det = h11 * h22 - h12 ** 2
    off = t["start_to_true"].reshape(b, n, 2)
    ex = off[:, :, 0].reshape(b, 1, n) + (h22 * b1 - h12 * b2) / det
    ey = off[:, :, 1].reshape(b, 1, n) + (h11 * b2 - h12 * b1) / det
    quad = (h11 * ex ** 2 + 2 * h12 * ex * ey + h22 * ey ** 2) * 0.5
    gn = (quad + math.log(2 * math.pi) - 0.5 * det.log()).mean()
    contrastive = (positive + negative) * loss["contrastive_weight"]
    mode = loss.get("mode", "both")
    if mode == "contrastive":
        return contrastive
    if mode == "gn":
        return gn * loss["gn_weight"]
    return contrastive + gn * loss["gn_weight"]


def median_time(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--relockit", default="relockit", help="the relockit binary")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default: what relockit reports it used)")
    ap.add_argument("--burn-autodiff", action="store_true",
                    help="also time relockit's step through burn's autodiff (`bench train --burn-autodiff`)")
    a = ap.parse_args()

    cmd = [a.relockit, "bench", "train", "--json", "--steps", str(a.steps)]
    for flag, v in (("--preset", a.preset), ("--config", a.config), ("--size", a.size)):
        if v is not None:
            cmd += [flag, str(v)]
    print("running", " ".join(cmd), file=sys.stderr)
    ours = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    cfg, size = ours["config"], ours["size"]
    torch.set_num_threads(a.threads or ours["threads"])
    torch.manual_seed(0)

    model, data, loss = cfg["model"], cfg["data"], cfg["loss"]
    bp, n, m = data["batch_pairs"], data["positives"], data["negatives"]
    net = UNet(model)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    c = model["in_channels"]
    images_a, images_b = torch.rand(bp, c, size, size), torch.rand(bp, c, size, size)
    g = lambda *s: torch.rand(*s) * 2 - 1
    targets = [dict(a_pos=g(bp, 1, n, 2), b_pts=g(bp, 6, n, 2), start_to_true=g(bp, 1, n, 2),
                    a_neg=g(bp, 1, m, 2), b_neg=g(bp, 1, m, 2)) for _ in model["widths"]]
    weights = loss.get("level_weights") or []

    def step():
        opt.zero_grad(set_to_none=True)
        pyramid = net(torch.cat([images_a, images_b], 0))
        total = 0
        for l, f in enumerate(pyramid):
            w = weights[l] if l < len(weights) else 1.0
            total = total + w * level_loss(f[:bp], f[bp:], targets[l], loss)
        total.backward()
        opt.step()

    torch_step = median_time(step, a.steps)
    burn = None
    if a.burn_autodiff:
        run = cmd + ["--burn-autodiff"]
        print("running", " ".join(run), file=sys.stderr)
        burn = json.loads(subprocess.run(run, check=True, capture_output=True, text=True).stdout)
    print(f"train step, {bp} pairs of {size}x{size}, widths {model['widths']}, D {model['feature_dim']}, "
          f"{n} + {m} samples, {torch.get_num_threads()} threads:")
    print(f"  relockit {ours['step_s']:.3f} s   torch {torch.__version__} {torch_step:.3f} s   "
          f"relockit / torch = {ours['step_s'] / torch_step:.2f}")
    if burn is not None:
        print(f"  relockit through burn's autodiff {burn['step_s']:.3f} s   "
              f"/ torch = {burn['step_s'] / torch_step:.2f}")
    with torch.no_grad():
        net.eval()
        for inf in ours["inference"]:
            s = inf["size"]
            img = torch.rand(1, c, s, s)
            t = median_time(lambda: net(img), a.steps)
            burn = inf.get("burn_forward_s")
            burn = f" (burn's forward {burn:.4f} s)" if burn is not None else ""
            print(f"inference, one {s}x{s} image: relockit {inf['forward_s']:.4f} s{burn}   torch {t:.4f} s   "
                  f"relockit / torch = {inf['forward_s'] / t:.2f}")


if __name__ == "__main__":
    main()
