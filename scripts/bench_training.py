"""Training throughput on this machine: model size and FLOPs, data-loader frames/s, training steps/s.

    .venv/bin/python scripts/bench_training.py --data data/ --widths 16 32 --steps 30

The loader is measured as the uncached path costs it (PNG decode + the Rust contract's crop and
resize, in worker processes); training steps are measured on batches already in memory, so the two
numbers say whether the loader can keep up: it is not the bottleneck while its frames/s exceed the
frames/s that training consumes (batch size x steps/s).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.data import DataLoader

from derain.data.datasets import PairedFrames, open_recording, to_unit_float
from derain.data.samplers import SchemeBatchSampler
from derain.models import build_model, flops_per_frame, parameter_count


def model_table(widths: list[int]) -> None:
    print("| model | parameters | GFLOPs per frame |\n|---|---:|---:|")
    for name, arch in [
        *[("derain_net", {"width": w}) for w in widths],
        ("pilotnet", {}),
        ("prenet", {}),
    ]:
        model = build_model(name, arch)
        label = f"{name} width {arch['width']}" if arch else name
        print(f"| {label} | {parameter_count(model):,} | {flops_per_frame(model) / 1e9:.2f} |")


def loader_rate(data: PairedFrames, batch: int, workers: int, batches: int) -> float:
    sampler = SchemeBatchSampler(data.lengths, "strb", batch, seed=0, rank=0, world_size=1)
    loader = DataLoader(data, batch_sampler=sampler, num_workers=workers)
    frames, started = 0, None
    for i, item in enumerate(loader):
        if i == 1:  # skip the first batch: worker start-up
            started, frames = time.perf_counter(), 0
        frames += item["rainy"].shape[0]
        if i == batches:
            break
    return frames / (time.perf_counter() - started)


def train_rate(width: int, data: PairedFrames, batch: int, steps: int) -> float:
    torch.manual_seed(0)
    model = build_model("derain_net", {"width": width}).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4, betas=(0.5, 0.999))
    items = [data[i] for i in range(batch)]
    rainy = to_unit_float(torch.stack([it["rainy"] for it in items]))
    clear = to_unit_float(torch.stack([it["clear"] for it in items]))
    for step in range(steps + 2):
        if step == 2:  # two warm-up steps
            started = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(model(rainy), clear)
        loss.backward()
        optimizer.step()
    return steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--widths", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--flops-widths", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--batch", type=int, default=10)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--loader-batches", type=int, default=30)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model_table(args.flops_widths)
    towns = open_recording(args.data).split_towns("train")
    data = PairedFrames(args.data, towns)
    print(
        f"\n{len(data)} training pairs in {args.data}; batch {args.batch}, 256x256, {args.threads} torch threads\n"
    )
    print("| data loader | pairs/s | images/s |\n|---|---:|---:|")
    for workers in args.workers:
        rate = loader_rate(data, args.batch, workers, args.loader_batches)
        print(f"| {workers} worker(s) | {rate:.1f} | {2 * rate:.1f} |")
    print("\n| training derain_net | steps/s | frames/s |\n|---|---:|---:|")
    for width in args.widths:
        rate = train_rate(width, data, args.batch, args.steps)
        print(f"| width {width} | {rate:.3f} | {rate * args.batch:.1f} |")


if __name__ == "__main__":
    main()
