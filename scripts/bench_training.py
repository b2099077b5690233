"""Training throughput on this machine, in one run: what each CPU speed-up gives the training step.

    .venv/bin/python scripts/bench_training.py --data data/ --steps 20

Prints, with the CPU it ran on (model name, torch's vector ISA, bf16/AMX support):
- this machine's matrix-multiply peak in fp32 and bf16 (GFLOP/s, a large square matmul),
- the bare training step (forward, backward, Adam; batches already in memory) of derain_net widths 16
  and 32 (paper and residual variants cost the same), with ``--guided`` the residual variant with a
  guided output, and PilotNet, in frames/s and achieved GFLOP/s,
  for today's step (fp32, NCHW) and each change on its own and together: ``channels_last``, bf16
  autocast, both;
- the loader: PNG decode + the contract's crop and resize in worker processes (what the first epoch
  and an uncached run cost), against the cache's gather (every later epoch).

A training frame costs about 3x its forward FLOPs (forward, and backward for inputs and weights).
The rows are measured interleaved round by round and the best round is reported, since the machine
is shared and its speed moves.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.data import DataLoader

from derain.data.datasets import PairedFrames, open_recording, to_unit_float
from derain.data.samplers import SchemeBatchSampler
from derain.experiments.speed import cpu_name
from derain.models import build_model, flops_per_frame
from derain.train import cpu_capability

VARIANTS = {  # name -> (channels_last, bf16)
    "fp32 NCHW (before)": (False, False),
    "channels_last": (True, False),
    "bf16": (False, True),
    "bf16 + channels_last": (True, True),
}


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def make_step(name: str, arch: dict, batch: int, channels_last: bool, bf16: bool):
    """A closure running one training step of the model on fixed random data."""
    torch.manual_seed(0)
    model = build_model(name, arch).train()
    shape = (3, 66, 200) if name == "pilotnet" else (3, 256, 256)
    x = torch.rand(batch, *shape) * (255.0 if name == "pilotnet" else 1.0)
    target = torch.rand(batch, 1) if name == "pilotnet" else torch.rand(batch, *shape)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
        if target.dim() == 4:
            target = target.contiguous(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4, betas=(0.5, 0.999))

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = model(x)
        torch.nn.functional.mse_loss(y.float(), target).backward()
        optimizer.step()

    return step, flops_per_frame(build_model(name, arch))


def time_steps(step, steps: int) -> float:
    """Seconds per step over ``steps`` steps, after two warm-up steps."""
    step()
    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps


def loader_rate(data: PairedFrames, batch: int, workers: int, batches: int) -> float:
    sampler = SchemeBatchSampler(data.lengths, "strb", batch, seed=0, rank=0, world_size=1)
    loader = DataLoader(data, batch_sampler=sampler, num_workers=workers)
    frames, started = 0, time.perf_counter()
    for i, item in enumerate(loader):
        if i == 1:  # skip the first batch: worker start-up
            started, frames = time.perf_counter(), 0
        frames += item["rainy"].shape[0]
        if i == batches:
            break
    return frames / (time.perf_counter() - started)


def cache_rate(n: int, batch: int, repeats: int = 200) -> float:
    """Frames/s of the cache's gather + uint8 -> float (what a cached epoch's loader costs)."""
    store = torch.randint(0, 255, (n, 3, 256, 256), dtype=torch.uint8)
    t0 = time.perf_counter()
    for _ in range(repeats):
        idx = torch.randint(0, n, (batch,))
        to_unit_float(store.index_select(0, idx))
    return repeats * batch / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="a recording, for the loader rows (omit to skip them)")
    parser.add_argument("--widths", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--batch", type=int, default=10)
    parser.add_argument("--steering-batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--loader-batches", type=int, default=30)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--guided",
        nargs="+",
        default=[],
        metavar="R[:S]",
        help="also the residual network of the first width with a guided output of radius R at scale S "
        "(1 = full resolution, 2 = half), e.g. --guided 3 1:2",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    caps = cpu_capability()
    print(
        f"CPU: {cpu_name()}; torch {torch.__version__}, ISA {caps['isa']}, bf16 {caps['bf16']} "
        f"(oneDNN's, emulated where not native: {caps['bf16_emulated']}), AMX {caps['amx']}; "
        f"{args.threads} torch threads\n"
    )
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    print(f"matmul peak (2048^2): fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s\n")

    # bf16 rows where oneDNN runs bf16 at all, emulated included: they show what emulation costs
    # (the trainer only picks bf16 where it is native).
    variants = {k: v for k, v in VARIANTS.items() if caps["bf16_emulated"] or not v[1]}
    models = [("derain_net", {"width": w}, args.batch) for w in args.widths]
    for spec in args.guided:  # the guided output's cost on top of the residual network
        radius, _, scale = spec.partition(":")
        arch = {"width": args.widths[0], "residual": True, "guided_radius": int(radius)}
        models.append(("derain_net", {**arch, "guided_scale": int(scale or 1)}, args.batch))
    models.append(("pilotnet", {}, args.steering_batch))
    best: dict[tuple[int, str], float] = {}
    steps = {}
    for m, (name, arch, batch) in enumerate(models):
        for variant, (channels_last, bf16) in variants.items():
            steps[(m, variant)] = make_step(name, arch, batch, channels_last, bf16)
    for _ in range(args.rounds):  # interleaved: every row sees the same machine state
        for key, (step, _) in steps.items():
            seconds = time_steps(step, args.steps)
            best[key] = min(best.get(key, float("inf")), seconds)

    print("| model | batch | step | frames/s | x before | GFLOP/s (3x forward) | % of peak |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for m, (name, arch, batch) in enumerate(models):
        label = f"{name} width {arch['width']}" if arch else name
        if arch.get("guided_radius"):
            label += f", guided r={arch['guided_radius']} at 1/{arch['guided_scale']} resolution"
        before = best[(m, "fp32 NCHW (before)")]
        for variant, (_, bf16) in variants.items():
            seconds = best[(m, variant)]
            flops = steps[(m, variant)][1]
            gflops = 3 * flops * batch / seconds / 1e9
            peak = peaks["bf16" if bf16 else "fp32"]
            print(
                f"| {label} | {batch} | {variant} | {batch / seconds:.1f} | {before / seconds:.2f} | "
                f"{gflops:.0f} | {100 * gflops / peak:.0f}% |"
            )

    if args.data:
        towns = open_recording(args.data).split_towns("train")
        data = PairedFrames(args.data, towns)
        print(f"\n| loader ({len(data)} pairs, batch {args.batch}) | pairs/s |\n|---|---:|")
        for workers in args.workers:
            rate = loader_rate(data, args.batch, workers, args.loader_batches)
            print(f"| PNG decode + contract resize, {workers} worker(s) | {rate:.1f} |")
        print(f"| decoded-frame cache (gather + to float) | {cache_rate(len(data), args.batch):.0f} |")


if __name__ == "__main__":
    main()
