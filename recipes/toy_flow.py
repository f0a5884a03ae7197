"""Toy end-to-end example: flow matching on a two-mode chunk dataset, then sampling.

    python recipes/toy_flow.py                 # ~1 minute on 2 CPU cores
    python recipes/toy_flow.py train.steps=300 # quicker

1. Draw the dataset (``rfd_torchrl.data.toy``): two modes with known proportions.
2. Train a ``MixerFlowPolicy`` with ``FlowMatchingLoss`` in TorchRL's trainer
   (``rfd_torchrl.training.train_with_trainer``).
3. Sample ``K`` chunks per observation with ``ChunkSampler`` (one encode each) and
   compare the sampled mode proportion with the data's.
Writes ``results.json`` (seed and numbers) and ``samples.png`` to the run folder.
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from rfd_torchrl import keys  # noqa: E402
from rfd_torchrl.data.toy import mode_of, two_mode_chunks  # noqa: E402
from rfd_torchrl.models import MixerFlowPolicy  # noqa: E402
from rfd_torchrl.modules import ChunkSampler  # noqa: E402
from rfd_torchrl.objectives import FlowMatchingLoss  # noqa: E402
from rfd_torchrl.training import OptimConfig, train_with_trainer  # noqa: E402
from rfd_torchrl.utils import atomic_write_json  # noqa: E402


@hydra.main(version_base=None, config_path="config", config_name="toy_flow")
def main(cfg: DictConfig) -> dict:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)

    # 1. Data.
    data = two_mode_chunks(cfg.data.num_examples, cfg.data.horizon, weight=cfg.data.weight, sigma=cfg.data.sigma, generator=gen)
    chunks = data[keys.ACTION_CHUNK]

    # 2. Policy and flow matching.
    policy = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=cfg.data.horizon, **cfg.policy)
    policy.set_action_stats(chunks.flatten(0, 1).mean(0), chunks.flatten(0, 1).std(0))
    policy.set_observation_stats(data[keys.OBSERVATION].mean(0), data[keys.OBSERVATION].std(0))
    loss = FlowMatchingLoss(policy, time_sampler=cfg.train.time_sampler)

    def batch(step: int) -> TensorDict:
        idx = torch.randint(0, len(data), (cfg.train.batch_size,), generator=gen)
        return data[idx]

    start = time.perf_counter()
    config = OptimConfig(lr=cfg.train.lr, warmup_steps=cfg.train.warmup_steps)
    history = train_with_trainer(loss, batch, steps=cfg.train.steps, config=config, desc="flow matching")  # TorchRL's Trainer
    train_s = time.perf_counter() - start

    # 3. Sampling: K chunks per observation share one encode.
    obs = torch.linspace(-0.9, 0.9, cfg.sample.num_observations).unsqueeze(-1)
    sampler = ChunkSampler(policy, num_steps=cfg.sample.num_steps, num_samples=cfg.sample.num_samples, generator=gen)
    samples = sampler(TensorDict({keys.OBSERVATION: obs}, batch_size=[len(obs)]))[keys.ACTION_CHUNK]
    right = float(mode_of(samples).float().mean())
    # Second coordinate at the first position should follow the observation (y_0 = o).
    y0_error = float((samples[..., 0, 1] - obs).abs().mean())

    results = {
        "seed": cfg.seed,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "train_seconds": round(train_s, 1),
        "train_samples_per_second": round(cfg.train.steps * cfg.train.batch_size / train_s),
        "final_loss": history[-1]["loss_flow"],
        "data_right_fraction": cfg.data.weight,
        "sampled_right_fraction": right,
        "mean_abs_error_first_y_vs_observation": y0_error,
    }
    atomic_write_json(out_dir / "results.json", results)

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for i in (0, len(obs) - 1):
        for k in range(min(32, samples.shape[1])):
            c = samples[i, k]
            ax[0].plot(c[:, 0], c[:, 1], color="C0" if i == 0 else "C1", alpha=0.3, lw=0.8)
    ax[0].set(title="sampled chunks at o=-0.9 (blue) and o=+0.9 (orange)", xlabel="action x", ylabel="action y")
    ax[1].hist(samples[..., 0].mean(-1).flatten(), bins=60, color="C2")
    ax[1].axvline(0, color="k", lw=0.5)
    ax[1].set(title=f"mean x per chunk: right mode {right:.2f} (data {cfg.data.weight})", xlabel="mean x-action")
    fig.tight_layout()
    fig.savefig(out_dir / "samples.png", dpi=100)
    plt.close(fig)

    print(f"trained {cfg.train.steps} steps in {train_s:.1f} s; sampled right-mode fraction {right:.3f} (data {cfg.data.weight})")
    print(f"results in {out_dir}")
    return results


if __name__ == "__main__":
    main()
