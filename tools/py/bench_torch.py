"""PyTorch twins of the Rust benchmarks (issue 18), measured in the same run.

Runs `cargo bench --bench clip` and then its PyTorch twins, then for each preset
`cargo bench --bench learn` and then its twin (each pair back to back, so a machine whose
speed drifts over minutes moves both sides of a ratio together), and prints each pair and
its ratio:

* sgemm 1024x1024x1024, f32 (GFLOP/s, best of many short runs);
* CLIP ViT-B/16 image tower at 128x128 (8x8 patches + the class token), batch 32,
  random weights, inference (images/s);
* one learner training step of the `cpu` and `paper` presets from cached embeddings:
  DMPEL's policy with 3 experts on every adapted layer (the newest trainable), the
  router (top-3 of 3), frozen base weights, GMM loss, AdamW + clipping (ms/step).

The twins mirror `src/embed/clip.rs` and `src/learn/{policy,lora,film,attention,router,
gmm}.rs` layer for layer (sizes, ranks, which tensors train), written with PyTorch's own
idioms (`scaled_dot_product_attention`, `torch.optim.AdamW`), which is what a PyTorch
user would run. Weights are random: timing does not depend on them.

    tools/bench-torch --install      # once: tools/.venv-torch with PyTorch (CPU)
    tools/bench-torch                # DMPEL_BENCH_REPS, DMPEL_BENCH_PRESETS as the Rust benches
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def best(reps: int, f) -> float:
    """Best wall time of `reps` calls of f after one warm-up call."""
    f()
    t = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        t = min(t, time.perf_counter() - t0)
    return t


# ---------------------------------------------------------------- image tower


class ClipBlock(nn.Module):
    """Pre-norm CLIP encoder layer: LN, multi-head attention, LN, MLP with quick GELU."""

    def __init__(self, d: int, heads: int, mlp: int):
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q, self.k, self.v, self.out = (nn.Linear(d, d) for _ in range(4))
        self.fc1, self.fc2 = nn.Linear(d, mlp), nn.Linear(mlp, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        h = self.ln1(x)
        split = lambda t: t.view(b, n, self.heads, d // self.heads).transpose(1, 2)  # noqa: E731
        a = F.scaled_dot_product_attention(split(self.q(h)), split(self.k(h)), split(self.v(h)))
        x = x + self.out(a.transpose(1, 2).reshape(b, n, d))
        h = self.fc1(self.ln2(x))
        return x + self.fc2(h * torch.sigmoid(1.702 * h))


class ClipVision(nn.Module):
    """CLIP's image tower (`vision_model`): patch conv, class token, positions, pre-LN,
    blocks, post-LN of the class token (HF's `pooler_output`), as `benches/clip.rs` times."""

    def __init__(self, side=128, patch=16, d=768, layers=12, heads=12, mlp=3072):
        super().__init__()
        self.patch = nn.Conv2d(3, d, patch, patch, bias=False)
        self.cls = nn.Parameter(torch.randn(d) * 0.02)
        self.pos = nn.Parameter(torch.randn((side // patch) ** 2 + 1, d) * 0.02)
        self.pre_ln, self.post_ln = nn.LayerNorm(d), nn.LayerNorm(d)
        self.blocks = nn.ModuleList(ClipBlock(d, heads, mlp) for _ in range(layers))

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = self.patch(pixels).flatten(2).transpose(1, 2)  # (B, 64, D)
        x = torch.cat([self.cls.expand(x.shape[0], 1, -1), x], 1) + self.pos
        x = self.pre_ln(x)
        for blk in self.blocks:
            x = blk(x)
        return self.post_ln(x[:, 0])


def vision_flops(side=128, patch=16, d=768, layers=12, mlp=3072) -> float:
    """Matrix-product FLOPs of one image (as `ClipConfig::vision_flops`)."""
    g = side // patch
    n = g * g + 1
    f = 2.0 * g * g * 3 * patch * patch * d
    f += layers * (2.0 * n * d * d * 4 + 2.0 * 2.0 * n * n * d + 2.0 * n * d * mlp * 2)
    return f


# ---------------------------------------------------------------- learner step

PRESETS = {
    # embed, layers, heads, mlp, film_hidden, head_hidden, image_dim, text_dim
    "cpu": dict(embed=64, layers=2, heads=4, mlp=128, film_hidden=64, head_hidden=64, image_dim=64, text_dim=64),
    "paper": dict(embed=768, layers=6, heads=8, mlp=1024, film_hidden=256, head_hidden=256, image_dim=768, text_dim=512),
}
MODES, ACTION, JOINT, GRIPPER, CONTEXT, RANK, ALPHA, EXPERTS, CAMERAS = 5, 7, 7, 2, 10, 16, 16.0, 3, 2
ROUTER_HIDDEN = 256


class LoraLinear(nn.Module):
    """Frozen base y = x W^T + b plus the coefficient mix of D experts (A_j, B_j): the mixed
    A = sum c_j A_j and B = sum c_j B_j per sample, delta = x A B * alpha / r. The newest
    expert trains; the others and the base are frozen (`src/learn/lora.rs`)."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.r = min(RANK, d_in, d_out)
        self.base = nn.Linear(d_in, d_out)
        self.base.requires_grad_(False)
        a = torch.randn(EXPERTS, d_in * self.r) / math.sqrt(d_in * self.r)
        self.frozen_a = nn.Parameter(a[:-1], requires_grad=False)
        self.frozen_b = nn.Parameter(torch.randn(EXPERTS - 1, self.r * d_out) * 0.02, requires_grad=False)
        self.a = nn.Parameter(a[-1:].clone())
        self.b = nn.Parameter(torch.zeros(1, self.r * d_out))
        self.d_in, self.d_out = d_in, d_out

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        squeeze = x.dim() == 2
        x3 = x.unsqueeze(1) if squeeze else x
        bsz = x3.shape[0]
        a_mix = (c @ torch.cat([self.frozen_a, self.a])).view(bsz, self.d_in, self.r)
        b_mix = (c @ torch.cat([self.frozen_b, self.b])).view(bsz, self.r, self.d_out)
        y = self.base(x3) + (x3 @ a_mix @ b_mix) * (ALPHA / self.r)
        return y.squeeze(1) if squeeze else y


class Policy(nn.Module):
    """The DMPEL base policy of `src/learn/policy.rs`, from cached embeddings."""

    def __init__(self, p: dict):
        super().__init__()
        e = p["embed"]
        self.p = p
        self.vision = nn.ModuleList(LoraLinear(p["image_dim"], e) for _ in range(CAMERAS))
        self.text = LoraLinear(p["text_dim"], p["text_dim"])
        self.joint, self.gripper = LoraLinear(JOINT, e), LoraLinear(GRIPPER, e)
        self.film1, self.film2 = LoraLinear(p["text_dim"], p["film_hidden"]), LoraLinear(p["film_hidden"], 2 * e)
        n = 2 + CAMERAS
        self.pos = nn.Parameter(torch.randn(CONTEXT, e) * 0.02, requires_grad=False)
        self.kinds = nn.Parameter(torch.randn(n, e) * 0.02, requires_grad=False)
        self.layers = nn.ModuleList()
        for _ in range(p["layers"]):
            layer = nn.Module()
            layer.ln1, layer.ln2 = nn.LayerNorm(e), nn.LayerNorm(e)
            layer.q, layer.v = LoraLinear(e, e), LoraLinear(e, e)
            layer.k, layer.out = nn.Linear(e, e), nn.Linear(e, e)
            layer.fc1, layer.fc2 = nn.Linear(e, p["mlp"]), nn.Linear(p["mlp"], e)
            for m in (layer.ln1, layer.ln2, layer.k, layer.out, layer.fc1, layer.fc2):
                m.requires_grad_(False)
            self.layers.append(layer)
        self.ln_f = nn.LayerNorm(e)
        self.ln_f.requires_grad_(False)
        h = p["head_hidden"]
        self.head = nn.ModuleList(
            [LoraLinear(e, h), LoraLinear(h, h), LoraLinear(h, 2 * MODES * ACTION + MODES)]
        )
        steps = torch.arange(CONTEXT * n) // n
        # block-causal: a token sees every token of its own and earlier steps
        self.register_buffer("mask", steps[None, :] <= steps[:, None])

    def forward(self, images, text, joint, gripper, c):
        b, t, _ = joint.shape
        e, n = self.p["embed"], 2 + CAMERAS
        g = c.view(b, 6, EXPERTS)
        cv, ct, cs, cf, ctm, ch = (g[:, i] for i in range(6))
        txt = self.text(text, ct)
        tokens = [self.joint(joint, cs), self.gripper(gripper, cs)]
        tokens += [l(im, cv) for l, im in zip(self.vision, images)]
        x = torch.stack(tokens, 2) + self.kinds.view(1, 1, n, e) + self.pos[:t].view(1, t, 1, e)
        x = x.reshape(b, t * n, e)
        gb = self.film2(F.gelu(self.film1(txt, cf), approximate="tanh"), cf)
        x = x * gb[:, None, :e] + gb[:, None, e:]
        heads = self.p["heads"]
        mask = self.mask[: t * n, : t * n]
        for layer in self.layers:
            h = layer.ln1(x)
            split = lambda z: z.view(b, t * n, heads, e // heads).transpose(1, 2)  # noqa: E731
            a = F.scaled_dot_product_attention(split(layer.q(h, ctm)), split(layer.k(h)), split(layer.v(h, ctm)), attn_mask=mask)
            x = x + layer.out(a.transpose(1, 2).reshape(b, t * n, e))
            x = x + layer.fc2(F.gelu(layer.fc1(layer.ln2(x)), approximate="tanh"))
        j = self.ln_f(x).view(b, t, n, e)[:, :, 0]
        z = F.gelu(self.head[0](j, ch), approximate="tanh")
        z = F.gelu(self.head[1](z, ch), approximate="tanh")
        o = self.head[2](z, ch)
        k, a = MODES, ACTION
        return o[..., : k * a].view(b, t, k, a), o[..., k * a : 2 * k * a].view(b, t, k, a), o[..., 2 * k * a :]


def gmm_nll(means, scales, logits, actions, mask, min_std=1e-2):
    mu = torch.tanh(means)
    std = F.softplus(scales) + min_std
    z = (actions.unsqueeze(2) - mu) / std
    log_comp = (-0.5 * z * z - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    total = torch.logsumexp(torch.log_softmax(logits, -1) + log_comp, -1)
    return -(total * mask).sum() / mask.sum().clamp(min=1)


class Router(nn.Module):
    """MLP to 2 * sigmoid coefficients, 6 groups of D experts (top-3 of 3 keeps all)."""

    def __init__(self, d_in: int):
        super().__init__()
        self.l1, self.l2 = nn.Linear(d_in, ROUTER_HIDDEN), nn.Linear(ROUTER_HIDDEN, ROUTER_HIDDEN)
        self.l3 = nn.Linear(ROUTER_HIDDEN, 6 * EXPERTS)

    def forward(self, r):
        h = F.gelu(self.l2(F.gelu(self.l1(r), approximate="tanh")), approximate="tanh")
        return 2 * torch.sigmoid(self.l3(h))


def learner_step_ms(preset: str, reps: int, batch=32) -> tuple[float, int]:
    p = PRESETS[preset]
    torch.manual_seed(0)
    policy = Policy(p)
    router = Router(CAMERAS * p["image_dim"] + p["text_dim"] + JOINT + GRIPPER)
    params = [q for q in list(policy.parameters()) + list(router.parameters()) if q.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.1, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 1000)
    t = CONTEXT
    images = [torch.randn(batch, t, p["image_dim"]) for _ in range(CAMERAS)]
    text = torch.randn(batch, p["text_dim"])
    joint, gripper = torch.randn(batch, t, JOINT), torch.randn(batch, t, GRIPPER)
    actions = torch.tanh(torch.randn(batch, t, ACTION) * 0.3) * 0.9
    mask = torch.ones(batch, t)
    r = torch.cat([im.mean(1) for im in images] + [text, joint.mean(1), gripper.mean(1)], 1)

    def step():
        c = router(r)
        loss = gmm_nll(*policy(images, text, joint, gripper, c), actions, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 100.0)
        opt.step()
        sched.step()

    return best(reps, step) * 1e3, sum(q.numel() for q in params)


# ---------------------------------------------------------------- the Rust side


def cargo_bench(name: str, env: dict) -> str:
    cmd = ["cargo", "bench", "--quiet", "--bench", name]
    print(f"$ {' '.join(cmd)}", file=sys.stderr, flush=True)
    out = subprocess.run(cmd, cwd=REPO, env=env, check=True, capture_output=True, text=True).stdout
    print(out, file=sys.stderr, end="", flush=True)
    return out


def number(pattern: str, text: str, what: str) -> float:
    m = re.search(pattern, text)
    if not m:
        sys.exit(f"error: cannot find {what} in the Rust benchmark's output (pattern {pattern!r})")
    return float(m.group(1))


def measure(args, presets: list[str], env: dict) -> tuple[dict, dict, dict]:
    """One round: each Rust measurement followed at once by its PyTorch twin (sgemm and
    the tower, then each preset's step), so a machine whose speed drifts over minutes
    moves both sides of a ratio together. Returns (dmpel's, PyTorch's, trainable counts)."""
    rust, torch_side, trainable = {}, {}, {}
    if not args.no_rust:
        clip = cargo_bench("clip", env)
        rust["sgemm"] = number(r"sgemm \S+\s.*?([\d.]+) GFLOP/s", clip, "sgemm")
        rust["tower"] = number(r"image tower\s+([\d.]+) images/s", clip, "the image tower's images/s")
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch_side["sgemm"] = 2.0 * n**3 / best(max(args.reps, 20) * 2, lambda: a @ b) / 1e9
    vision = ClipVision().eval()
    x = torch.randn(args.batch, 3, 128, 128)
    with torch.inference_mode():
        torch_side["tower"] = args.batch / best(args.reps, lambda: vision(x))
    for p in presets:
        if not args.no_rust:
            learn = cargo_bench("learn", dict(env, DMPEL_BENCH_PRESETS=p))
            rust[p] = number(rf"(?m)^{p}\s+\d+\s+([\d.]+)", learn, f"the {p} preset's step_ms")
            trainable["rust." + p] = int(number(rf"(?m)^{p}\s.*\s(\d+)\s*$", learn, f"the {p} preset's trainable count"))
        torch_side[p], trainable[p] = learner_step_ms(p, max(args.reps, 3), args.batch)
    return rust, torch_side, trainable


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=int(os.environ.get("DMPEL_BENCH_BATCH", 32)))
    ap.add_argument("--reps", type=int, default=int(os.environ.get("DMPEL_BENCH_REPS", 5)))
    ap.add_argument("--presets", default=os.environ.get("DMPEL_BENCH_PRESETS", "cpu,paper"))
    ap.add_argument("--rounds", type=int, default=1,
                    help="repeat every pair this many times; each round's ratio and their median are printed")
    ap.add_argument("--no-rust", action="store_true", help="only the PyTorch side (no ratios)")
    args = ap.parse_args()
    presets = [p for p in args.presets.split(",") if p]
    for p in presets:
        if p not in PRESETS:
            sys.exit(f"error: unknown preset `{p}` (cpu, paper)")
    if args.rounds < 1:
        sys.exit(f"error: --rounds must be at least 1, got {args.rounds}")
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)

    env = dict(os.environ, DMPEL_BENCH_BATCH=str(args.batch), DMPEL_BENCH_REPS=str(args.reps))
    rounds = [measure(args, presets, env) for _ in range(args.rounds)]
    trainable = rounds[-1][2]

    print(f"PyTorch {torch.__version__} vs dmpel (candle), cpu, {threads} threads, batch {args.batch}, "
          f"best of {args.reps}, {args.rounds} round(s)")
    median = "  median" if args.rounds > 1 else ""
    w = 10 if args.rounds == 1 else 9 * args.rounds  # room for "1234.5 / " per round
    wr = 7 if args.rounds == 1 else 7 * args.rounds
    print(f"{'what':34} {'dmpel':>{w}} {'PyTorch':>{w}} {'ratio':>{wr}}{median}  (ratio: dmpel speed / PyTorch speed)")

    def row(what, key, unit, higher_is_better=True):
        ours = [r[0].get(key) for r in rounds]
        theirs = [r[1][key] for r in rounds]
        cell = lambda vs: " / ".join(f"{v:.1f}" for v in vs)
        if ours[0] is None:
            print(f"{what + ' (' + unit + ')':34} {'':>{w}} {cell(theirs):>{w}}")
            return
        ratios = [(o / t if higher_is_better else t / o) for o, t in zip(ours, theirs)]
        mid = f"  {statistics.median(ratios):6.2f}" if len(ratios) > 1 else ""
        print(f"{what + ' (' + unit + ')':34} {cell(ours):>{w}} {cell(theirs):>{w}} "
              f"{' / '.join(f'{r:.2f}' for r in ratios):>{wr}}{mid}")

    row("sgemm 1024^3", "sgemm", "GFLOP/s")
    row("ViT-B/16 128x128 tower", "tower", "images/s")
    for p in presets:
        row(f"learner step, {p} preset", p, "ms", higher_is_better=False)
        ours = trainable.get("rust." + p)
        same = "" if ours is None else (", the same as dmpel's" if ours == trainable[p] else f", dmpel's {ours:,}: THE TWIN DIFFERS")
        print(f"  ({p}: {trainable[p]:,} trainable parameters in the PyTorch twin{same})")
    tower = rounds[-1][1]["tower"]
    print(f"  (ViT-B/16 at 128x128: {vision_flops() / 1e9:.1f} GFLOP/image; PyTorch tower {tower * vision_flops() / 1e9:.1f} GFLOP/s, last round)")


if __name__ == "__main__":
    main()
