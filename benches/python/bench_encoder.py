"""Forward latency of the Look encoder's ``encode`` (one 224x224 image), side by side in one run.

Baseline: the same model with every attention computed naively (softmax(QK^T/sqrt d) V in plain
tensor ops, ``lifd.layers.attention.set_naive_attention``). Ours: PyTorch's
``scaled_dot_product_attention``. Both run on the same weights and inputs, interleaved, and the
outputs are compared. Also prints the memory the ``paper`` preset (VGGT-1B sizes) needs: the
weights counted exactly from a meta-device build, the activations of one ``encode`` estimated
from the token count, and with ``--measure-paper`` the measured peak RSS of a real CPU run.

Run: ``python benches/python/bench_encoder.py [--repeat 20] [--measure-paper]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import torch
from machine import describe

from lifd.config import apply_overrides, preset
from lifd.layers.attention import set_naive_attention
from lifd.look.encoder import LookEncoder


def time_encode(encoder: LookEncoder, image: torch.Tensor, naive: bool, repeat: int) -> list[float]:
    set_naive_attention(naive)
    try:
        with torch.inference_mode():
            for _ in range(3):
                encoder.encode(image)
            times = []
            for _ in range(repeat):
                if image.is_cuda:
                    torch.cuda.synchronize()
                t = time.perf_counter()
                encoder.encode(image)
                if image.is_cuda:
                    torch.cuda.synchronize()
                times.append((time.perf_counter() - t) * 1e3)
    finally:
        set_naive_attention(False)
    return times


def latency(repeat: int, device: torch.device) -> None:
    print(f"encode latency, one 224x224 image, {device} ({describe()})")
    print(f"{'preset':8s} {'attention':10s} {'p50 ms':>8s} {'p90 ms':>8s} {'speed-up':>9s}")
    for name in ("tiny", "base"):
        cfg = apply_overrides(preset(name), ["encoder.image_size=224"]).encoder
        torch.manual_seed(0)
        encoder = LookEncoder(cfg, heads=()).to(device).eval()
        image = torch.rand(1, 3, 224, 224, device=device)
        with torch.inference_mode():
            set_naive_attention(True)
            ref = encoder.encode(image)
            set_naive_attention(False)
            diff = float((encoder.encode(image) - ref).abs().max())
        # Interleave the two so that drifting clocks or background load hit both equally.
        naive, fused = [], []
        for _ in range(2):
            naive += time_encode(encoder, image, True, repeat // 2)
            fused += time_encode(encoder, image, False, repeat // 2)
        p50n, p50f = statistics.median(naive), statistics.median(fused)
        p90n = statistics.quantiles(naive, n=10)[-1]
        p90f = statistics.quantiles(fused, n=10)[-1]
        print(f"{name:8s} {'naive':10s} {p50n:8.2f} {p90n:8.2f} {'':>9s}")
        print(f"{name:8s} {'sdpa':10s} {p50f:8.2f} {p90f:8.2f} {p50n / p50f:8.2f}x")
        print(
            f"{'':8s} N={cfg.num_tokens} tokens, d={cfg.lst_dim}, max |sdpa - naive| = {diff:.1e}"
        )


def paper_memory() -> None:
    cfg = preset("paper").encoder
    with torch.device("meta"):
        encoder = LookEncoder(cfg)
    n_params = sum(p.numel() for p in encoder.vggt.parameters())
    n_adapters = sum(p.numel() for p in encoder.lora.parameters()) if encoder.lora else 0
    side = cfg.image_size // cfg.patch_size
    tokens = 1 + cfg.num_register_tokens + side * side
    c = cfg.embed_dim
    # One encode of one image: the aggregator keeps every layer output (P x 2C) alive; the
    # largest transient is one attention score matrix (heads x P x P, if SDPA falls back to the
    # math kernel) or the MLP hidden layer (P x 4C).
    layers = cfg.depth * tokens * 2 * c
    transient = max(cfg.num_heads * tokens * tokens, tokens * 4 * c)
    gib = 1024**3
    print(f"\npaper preset (VGGT-1B sizes), {cfg.image_size}x{cfg.image_size}, P={tokens} tokens:")
    print(
        f"  backbone + heads: {n_params:,} parameters = {n_params * 4 / gib:.2f} GiB fp32, "
        f"{n_params * 2 / gib:.2f} GiB bf16; LoRA adapters r={cfg.lora_rank}: {n_adapters:,}"
    )
    act = (layers + transient) * 4 / gib
    fp32, bf16 = n_params * 4 / gib + act, n_params * 2 / gib + act / 2
    print(
        f"  encode activations (estimate): {act:.2f} GiB fp32 -> inference peak "
        f"~{fp32:.2f} GiB fp32 / ~{bf16:.2f} GiB bf16"
    )


_MEASURE = """
import resource, time, torch
from lifd.config import preset
from lifd.look.encoder import LookEncoder
cfg = preset("paper").encoder
torch.manual_seed(0)
enc = LookEncoder(cfg, heads=()).eval()
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with torch.inference_mode():
    t = time.perf_counter()
    enc.encode(torch.rand(1, 3, cfg.image_size, cfg.image_size))
    dt = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(f"{base / 2**20:.2f} {peak / 2**20:.2f} {dt:.1f}")
"""


def measure_paper() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE], capture_output=True, text=True, check=True
    ).stdout.split()
    base, peak, seconds = (float(x) for x in out)
    print(
        f"  measured (CPU, fp32, encode-only model): RSS {base:.2f} GiB after building, "
        f"peak {peak:.2f} GiB during one encode ({seconds:.1f} s)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument(
        "--measure-paper",
        action="store_true",
        help="also build the paper preset and measure one encode's peak RSS",
    )
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    latency(args.repeat, torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    paper_memory()
    if args.measure_paper:
        measure_paper()


if __name__ == "__main__":
    main()
