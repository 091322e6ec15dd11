"""Policy compute on this machine: training one Meta-World task with the default config, and sampling.

    KALM_TORCH_THREADS=1 python -m benchmarks.policy_speed [--task drawer-open] [--steps N] [--repeats 20]
    KALM_TORCH_THREADS=1 python -m benchmarks.policy_speed --checkpoint RUN/checkpoints/drawer-open_seed0_demos10.pt
                                                       (sampling only, with a trained checkpoint)
    python -m benchmarks.policy_speed --device cuda    (a GPU: training and sampling there, and the samples'
                                                       largest difference from the CPU's for the same seeds)

Prints one markdown block for docs/benchmarks.md (Policy section): torch threads, load average, training seconds
(total and per step), and the time to sample 16 candidates (median and 90th percentile over `repeats` calls) for
the default DDIM step count and for fewer/more steps. Wall time, with the process CPU time in brackets (on shared
cores the wall time also holds the other processes' share).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--steps", type=int, help="training steps (default: PolicyConfig's)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--checkpoint", help="skip training: time sampling with this checkpoint")
    parser.add_argument("--device", help="auto (the default: CUDA when present), cpu, cuda or cuda:N")
    args = parser.parse_args(argv)

    from kalm_cell.metaworld_benchmark import collect_demos
    from kalm_envs.metaworld.world import MetaWorldWorld
    from kalm_policy.config import PolicyConfig
    from kalm_policy.train import train_policy
    from kalm_runtime.compute import torch_threads

    world = MetaWorldWorld(args.task, render=False)
    load_before = os.getloadavg()[0]
    print(f"\n### policy_speed ({time.strftime('%Y-%m-%d')}, task {args.task})\n")
    if args.checkpoint:
        from kalm_policy.registry import load_policy
        from kalm_runtime.compute import configure_torch

        configure_torch()
        policy = load_policy(args.checkpoint).to_device(args.device)
        config = policy.config
    else:
        config = PolicyConfig() if args.steps is None else dataclasses.replace(PolicyConfig(), train_steps=args.steps)
        demos, _ = collect_demos(world, 0, args.demos)
        cpu_started = time.process_time()
        result = train_policy(demos, config, seed=0, progress=True, device=args.device)
        train_cpu = time.process_time() - cpu_started
        policy = result.policy
        per_step = 1000 * result.seconds / config.train_steps
        print(f"- training ({args.demos} demos): {config.train_steps} steps in {result.seconds:.0f} s "
              f"({train_cpu:.0f} s CPU), {per_step:.0f} ms/step, final loss {policy.metadata['final_loss']:.4f}")
    parameters = sum(p.numel() for p in policy.model.parameters())
    print(f"- torch threads: {torch_threads()}; load average (1 min) at start / now: {load_before:.1f} / "
          f"{os.getloadavg()[0]:.1f} (the 2 cores are shared)")
    print(f"- model: widths {config.widths}, {parameters / 1e6:.2f} M parameters; batch {config.batch_size}; "
          f"device {policy.device}")
    world.reset(12345)
    keypoints = world.keypoints()
    for steps in sorted({4, config.sampling_steps, 16}):
        policy.sample(keypoints, count=16, seed=0, steps=steps)  # warm-up
        times, cpu_times = [], []
        for repeat in range(args.repeats):
            started, cpu_started = time.perf_counter(), time.process_time()
            policy.sample(keypoints, count=16, seed=repeat, steps=steps)
            times.append(time.perf_counter() - started)
            cpu_times.append(time.process_time() - cpu_started)
        marker = " (default)" if steps == config.sampling_steps else ""
        print(f"- sampling 16 candidates, {steps} DDIM steps{marker}: median {1000 * np.median(times):.0f} ms "
              f"({1000 * np.median(cpu_times):.0f} ms CPU), p90 {1000 * np.percentile(times, 90):.0f} ms")
    if policy.device.type != "cpu":
        difference = 1000 * _cpu_difference(policy, keypoints)
        print(f"- the same seeds on the CPU: largest position difference {difference:.3f} mm (16 candidates x 8 seeds)")
    world.close()
    return 0


def _cpu_difference(policy, keypoints: np.ndarray) -> float:
    """Largest distance (m) between the policy's candidates on its device and on the CPU, same seeds (the same
    initial noise: it is drawn on the CPU), as a check that the device computes the same policy."""
    device = policy.device
    here = [policy.sample(keypoints, count=16, seed=seed).poses[..., :3, 3] for seed in range(8)]
    policy.to_device("cpu")
    there = [policy.sample(keypoints, count=16, seed=seed).poses[..., :3, 3] for seed in range(8)]
    policy.to_device(str(device))
    return float(max(np.linalg.norm(a - b, axis=-1).max() for a, b in zip(here, there, strict=True)))


if __name__ == "__main__":
    raise SystemExit(main())
