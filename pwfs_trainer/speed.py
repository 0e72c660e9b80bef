"""Times one AdamW training step of the CNN on random input (no data needed), to plan runs.

    python -m pwfs_trainer.speed [--layout full|quadrants] [--batch 256] [--steps 3] [--threads 2]

Prints the median step time for fp32, bf16 autocast, channels-last, and both, at the paper's mask
size (4 x 2,820 pupil pixels for the full frame, 2,820 for quadrants).
"""
import argparse
import time

import numpy as np
import torch

from .model import ModelConfig, PWFSNet


def step_time(layout, batch, steps, bf16, channels_last, device="cpu"):
    full = layout == "full"
    cfg = ModelConfig(in_channels=1 if full else 4, height=140 if full else 70, width=140 if full else 70,
                      n_mask=11280 if full else 2820, layout=layout)
    rng = np.random.default_rng(0)
    mask = np.sort(rng.choice(cfg.height * cfg.width, cfg.n_mask, replace=False))
    torch.manual_seed(0)
    model = PWFSNet(cfg, mask).to(device)
    x = torch.randn(batch, cfg.in_channels, cfg.height, cfg.width, device=device) * 0.05
    y = torch.randn(batch, cfg.n_modes, device=device) * 20
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=8e-5, weight_decay=1e-5)
    times = []
    for i in range(steps + 1):                      # the first step warms up (allocations, kernels)
        t = time.perf_counter()
        with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
            pred = model(x)
        loss = ((pred.float() - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device != "cpu":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pwfs_trainer.speed", description=__doc__.split("\n")[0])
    ap.add_argument("--layout", choices=["full", "quadrants", "both"], default="both")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    for layout in (["full", "quadrants"] if a.layout == "both" else [a.layout]):
        for bf16, cl in ((False, False), (True, False), (False, True), (True, True)):
            t = step_time(layout, a.batch, a.steps, bf16, cl, a.device)
            print(f"{layout:9s} batch {a.batch} {'bf16' if bf16 else 'fp32'}"
                  f"{' channels_last' if cl else '              '}: {t:.2f} s/step "
                  f"({a.batch / t:.0f} frames/s)", flush=True)


if __name__ == "__main__":
    main()
