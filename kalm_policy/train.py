"""Training the keypoint-conditioned Diffuser (`DiffusionPolicy.train`): augmentation on the fly, AdamW with cosine
decay, EMA weights; the skill-directory outputs of any policy's training (`write_training_outputs`).

Sized for 2 CPU cores (see docs/benchmarks.md, Policy): with the default config one skill trains in a few
minutes. Reproducible: the seed fixes the network initialisation, batches, augmentation and diffusion noise.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kalm_policy.base import TrainResult
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import DemoRecord, SkillDataset, augment_batch, build_dataset
from kalm_policy.diffuser import DiffusionPolicy, model_shape
from kalm_runtime.files import atomic_write, atomic_write_text


def prepare_dataset(demos: Sequence[DemoRecord], config: PolicyConfig) -> SkillDataset:
    try:
        dataset = build_dataset(demos, config.frame_mode, config.split_distance, config.horizon)
    except ValueError as exc:
        raise PolicyError(str(exc)) from None
    if not config.use_features:  # keep xyz and the found flag only
        for sample in dataset.samples:
            sample.keypoints = sample.keypoints[:, [0, 1, 2, -1]]
    return dataset


def train_policy(demos: Sequence[DemoRecord], config: PolicyConfig, seed: int = 0, progress: bool = True,
                 metadata: dict | None = None, device: str | None = None) -> TrainResult:
    import torch
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    from kalm_policy.diffusion import Normaliser, diffusion_loss, make_schedulers
    from kalm_policy.model import KeypointUNet
    from kalm_runtime.compute import configure_torch, torch_device

    configure_torch()
    device = torch_device(device)
    started, cpu_started = time.monotonic(), time.process_time()
    dataset = prepare_dataset(demos, config)
    trajectories, keypoints = dataset.arrays()
    normaliser = Normaliser.fit(trajectories, keypoints)
    torch.manual_seed(seed)
    rng, generator = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    model = KeypointUNet(model_shape(config, dataset.keypoint_count, dataset.feature_dim)).to(device)
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay))
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay,
                                  foreach=True)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: learning_rate_factor(step, config.train_steps))
    training_scheduler, _ = make_schedulers(config.diffusion_steps)
    weights = torch.tensor([config.loss_weights[0]] * 3 + [config.loss_weights[1]] * 6 + [config.loss_weights[2]],
                           dtype=torch.float32, device=device) / sum(config.loss_weights) * 3.0
    losses = np.zeros(config.train_steps)
    model.train()
    steps = range(config.train_steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="train", unit="step", dynamic_ncols=True)
    for step in steps:
        batch = rng.integers(0, len(trajectories), config.batch_size)
        trajectory_batch, keypoint_batch = augment_batch(trajectories[batch], keypoints[batch], rng,
                                                         config.augmentation)
        loss = diffusion_loss(model, training_scheduler,
                              normaliser.trajectory_in(torch.from_numpy(trajectory_batch)).to(device),
                              normaliser.keypoints_in(torch.from_numpy(keypoint_batch)).to(device), weights, generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        ema.update_parameters(model)
        losses[step] = loss.item()
        if progress and step % 50 == 0:
            steps.set_postfix(loss=f"{losses[max(0, step - 49):step + 1].mean():.4f}")
    info = {"seed": seed, "train_steps": config.train_steps, "demos": len(demos), "final_loss":
            float(losses[-min(100, len(losses)):].mean()), "train_seconds": time.monotonic() - started,
            "train_cpu_seconds": time.process_time() - cpu_started, "torch_threads": torch.get_num_threads(),
            "device": str(device)}
    policy = DiffusionPolicy(ema.module, config, normaliser, dataset.reference, dataset.feature_dim,
                             (metadata or {}) | info)
    return TrainResult(policy, losses, time.monotonic() - started, dataset)


def learning_rate_factor(step: int, total: int) -> float:
    """Linear warm-up over the first 5% of the steps, then cosine decay to 0."""
    warmup = max(1, total // 20)
    return min(1.0, (step + 1) / warmup) * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))


def write_training_outputs(result: TrainResult, out_dir: Path) -> dict[str, Path]:
    """checkpoint.pt, loss.json and loss_curve.png (for a policy that learns) and train_log.json in `out_dir`, each
    written atomically with the previous version kept as <name>.bak (kalm_runtime.files)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"checkpoint": out_dir / "checkpoint.pt"}
    result.policy.save(paths["checkpoint"])
    if len(result.losses):
        paths["loss"] = atomic_write_text(out_dir / "loss.json", json.dumps(loss_history(result.losses)))
        paths["loss_curve"] = atomic_write(out_dir / "loss_curve.png",
                                           lambda temporary: plot_losses(result.losses, temporary))
    log = result.policy.metadata | {"policy": result.policy.name, "config": result.policy.config.to_dict(),
                                    "demos_used": result.dataset.names}
    paths["log"] = atomic_write_text(out_dir / "train_log.json", json.dumps(log, indent=2, default=float))
    return paths


def smoothing_window(steps: int) -> int:
    return max(1, steps // 100)


def loss_history(losses: np.ndarray) -> dict:
    """What loss.json holds: the loss of every step, its running mean (the curve loss_curve.png draws) and the
    final loss (the mean of the last 100 steps, as the checkpoint's metadata)."""
    losses = np.asarray(losses, dtype=float)
    window = smoothing_window(len(losses))
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    return {"steps": len(losses), "loss": [round(float(v), 6) for v in losses], "window": window,
            "mean": [round(float(v), 6) for v in smooth], "first_step_of_mean": window - 1,
            "final_loss": float(losses[-min(100, len(losses)):].mean())}


def plot_losses(losses: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    window = smoothing_window(len(losses))
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    figure, axis = plt.subplots(figsize=(6, 3.5), dpi=100)
    axis.plot(losses, color="0.8", linewidth=0.5, label="per step")
    axis.plot(np.arange(len(smooth)) + window - 1, smooth, color="C0", label=f"mean of {window}")
    axis.set_yscale("log")
    axis.set_xlabel("training step")
    axis.set_ylabel("weighted L1 (normalised)")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
