"""Train a state-based expert for a MuJoCo locomotion env with TorchRL's SAC.

    python recipes/train_expert.py env=Hopper-v5                # preset=full: 300k env steps
    python recipes/train_expert.py env=Walker2d-v5 seed=1
    python recipes/train_expert.py env=Hopper-v5 preset=tiny out_dir=/tmp/hopper logger=none

TorchRL's pieces throughout: ``GymEnv`` (doi_torchrl.envs.locomotion), a ``Collector`` writing
``frames_per_batch`` env steps at a time, a ``TensorDictReplayBuffer``, ``SACLoss`` with two
critics and their ``SoftUpdate`` (doi_torchrl.trainers.sac). After ``init_random_frames`` random
steps, each collected batch is followed by ``utd_ratio`` updates per step (the closure
``update`` below); every ``eval_every`` steps the actor's mode plays ``eval_episodes`` episodes.

Writes into out_dir (default ``outputs/experts/<env>/<preset>-s<seed>``): ``expert.pt`` (the
evaluated actor of the highest evaluation return, :func:`doi_torchrl.models.load_expert`),
``medium.pt`` (the actor evaluated nearest half the expert's return, for D4RL-style "medium"
data), ``metrics.json`` (the expert's evaluation and D4RL-normalised score, the last
evaluation, the time), ``checkpoints/actors/<env steps>.pt`` (every evaluated actor),
``history.json`` and ``plots/training.png`` (the learning curve), ``checkpoints/sac.pt``. One
run works in an out_dir at a time; the same config again resumes from the last checkpoint
(networks, optimiser, temperature, replay buffer, RNGs; the episode that was running starts
afresh), a finished run is kept as it is.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from doi_torchrl import threads
from doi_torchrl.config import NON_RESULT_KEYS, ConfigError, ExpertRecipeConfig, validate_config
from doi_torchrl.envs.locomotion import LOCOMOTION_ENVS, make_locomotion_env
from doi_torchrl.io import atomic_write_json, read_json
from doi_torchrl.models import load_expert, save_expert
from doi_torchrl.pipeline.runs import (
    close_logger,
    flush_denormals,
    make_logger,
    open_run_dir,
    resolve_device,
)
from doi_torchrl.plotting import pyplot, save_figure
from doi_torchrl.progress import progress_bar, setup_console
from doi_torchrl.threads import apply_thread_policy
from doi_torchrl.trainers import Checkpoint, optimize
from doi_torchrl.trainers.sac import evaluate_returns, make_sac_agent, make_sac_loss

setup_console()  # in a log file: one line per warning (before @hydra.main, which may warn)

#: The evaluation env's seed: the run's plus this (the training env has the run's own).
EVAL_SEED_OFFSET = 10_000
#: ``medium.pt`` is the evaluated actor whose return is nearest this share of the final one.
MEDIUM_SHARE = 0.5


def default_out_dir(cfg: ExpertRecipeConfig) -> Path:
    return Path("outputs") / "experts" / cfg.env / f"{cfg.sac.name}-s{cfg.seed}"


def run(dict_cfg: DictConfig) -> dict:
    cfg: ExpertRecipeConfig = validate_config(dict_cfg)  # ranges checked before any write
    if cfg.env not in LOCOMOTION_ENVS:
        raise ConfigError(f"invalid configuration:\n  env must be one of {sorted(LOCOMOTION_ENVS)}")
    device = resolve_device(cfg.device)
    flush_denormals()  # subnormal weights and moments would slow the CPU's arithmetic many times
    print(f"torch CPU threads: {apply_thread_policy(cfg.num_threads)}")
    resolved = OmegaConf.to_container(dict_cfg, resolve=True)
    signature = {k: v for k, v in resolved.items() if k not in NON_RESULT_KEYS}
    out_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg)
    lock, resumed = open_run_dir(out_dir, signature, cfg.overwrite)
    with lock:  # this process alone works in out_dir until the run ends, however it ends
        if resumed and (out_dir / "metrics.json").is_file():
            print(f"the run in {out_dir} is finished: its expert and metrics.json are kept")
            return read_json(out_dir / "metrics.json", "metrics")
        return train(cfg, out_dir, resumed, device, make_logger(cfg, out_dir, signature))


def train(cfg: ExpertRecipeConfig, out_dir: Path, resumed: bool, device, logger) -> dict:
    S = cfg.sac
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    env = make_locomotion_env(cfg.env, seed=cfg.seed, device=device)
    eval_env = make_locomotion_env(cfg.env, seed=cfg.seed + EVAL_SEED_OFFSET, device=device)
    actor, qvalue = make_sac_agent(env, S.hidden, device)
    loss, target_update = make_sac_loss(actor, qvalue, S)
    optimizer = torch.optim.Adam(loss.parameters(), lr=S.lr)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(S.buffer_size, device=device), batch_size=S.batch_size
    )
    checkpoint = Checkpoint(
        out_dir / "checkpoints" / "sac.pt",
        modules={"loss": loss, "replay_buffer": buffer},
        optimizers={"sac": optimizer},
    )
    frames = checkpoint.step if resumed and checkpoint.load() else 0
    history = checkpoint.history
    for key in ("frames", "train_return", "eval_frames", "eval_return"):
        history.setdefault(key, [])
    if frames:
        print(f"SAC resumed at {frames}/{S.total_frames} env steps")
        env.set_seed(cfg.seed + frames)  # the interrupted episode starts afresh

    def update(step: int):
        out = loss(buffer.sample())
        optimize(out, [optimizer], who="SAC", where=f"update {step}")
        target_update.step()
        return out

    collector = Collector(
        env,
        actor,
        frames_per_batch=S.frames_per_batch,
        total_frames=max(S.total_frames - frames, S.frames_per_batch),  # (none left: not run)
        init_random_frames=max(0, S.init_random_frames - frames),
        device=device,
    )
    bar = progress_bar(
        total=S.total_frames, initial=frames, desc=f"SAC {cfg.env}", disable=not cfg.progress
    )
    updates = 0
    try:
        for batch in collector if frames < S.total_frames else ():
            buffer.extend(batch.reshape(-1))
            before, frames = frames, frames + batch.numel()
            out = None
            if frames >= S.init_random_frames:
                for _ in range(round(batch.numel() * S.utd_ratio)):
                    out = update(updates)
                    updates += 1
            ended = batch["next", "done"].squeeze(-1)
            for value in batch["next", "episode_reward"][ended].flatten().tolist():
                history["frames"].append(frames)
                history["train_return"].append(value)
            if frames // S.eval_every > before // S.eval_every or frames >= S.total_frames:
                returns = evaluate_returns(eval_env, actor, S.eval_episodes)
                mean = sum(returns) / len(returns)
                history["eval_frames"].append(frames)
                history["eval_return"].append(mean)
                info = {"env": cfg.env, "frames": frames, "eval_return": mean}
                save_expert(actor, snapshot(out_dir, frames), info)  # medium.pt picks one
                bar.set_postfix({"eval return": f"{mean:.0f}"}, refresh=False)
                if logger is not None:
                    logger.log_scalar("eval/return", mean, step=frames)
                    if out is not None:
                        for key in ("loss_actor", "loss_qvalue", "alpha", "entropy"):
                            logger.log_scalar(f"train/{key}", float(out[key].detach()), step=frames)
            if frames // S.checkpoint_every > before // S.checkpoint_every:
                checkpoint.history = history
                checkpoint.save(frames)
            bar.update(batch.numel())
            threads.tick()
    finally:
        bar.close()
        collector.shutdown()
    checkpoint.history = history
    checkpoint.save(frames)
    return write_outputs(cfg, out_dir, history, time.perf_counter() - t0, logger)


def snapshot(out_dir: Path, frames: int) -> Path:
    """The actor as evaluated after ``frames`` env steps."""
    return out_dir / "checkpoints" / "actors" / f"{frames}.pt"


def write_outputs(cfg, out_dir: Path, history: dict, seconds: float, logger) -> dict:
    reference = LOCOMOTION_ENVS[cfg.env]
    final = history["eval_return"][-1]
    # the expert: the evaluated actor of the highest evaluation return, the first of equals
    # (SAC's evaluations on these envs swing by half the return from one to the next, so the
    # last actor is often not the best one the run found)
    evals = list(zip(history["eval_frames"], history["eval_return"], strict=True))
    expert_frames, expert_return = max(evals, key=lambda e: e[1])
    # the medium policy (D4RL's "medium" data): the evaluated actor whose return is nearest
    # MEDIUM_SHARE of the expert's
    frames, medium_return = min(evals, key=lambda e: abs(e[1] - MEDIUM_SHARE * expert_return))
    for name, at in (("expert.pt", expert_frames), ("medium.pt", frames)):
        chosen, info = load_expert(snapshot(out_dir, at))
        save_expert(chosen, out_dir / name, info)
    atomic_write_json(history, out_dir / "history.json")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(history["frames"], history["train_return"], ".", ms=2, alpha=0.4, label="training")
    ax.plot(history["eval_frames"], history["eval_return"], "-o", ms=3, label="evaluation (mode)")
    ax.plot([expert_frames], [expert_return], "*", ms=12, color="C3", label="expert.pt")
    for value, name in ((reference.expert, "D4RL expert"), (reference.random, "D4RL random")):
        ax.axhline(value, color="k", lw=0.8, ls="--" if name.endswith("expert") else ":")
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return")
    ax.set_title(f"SAC on {cfg.env} (seed {cfg.seed})")
    ax.legend(fontsize=8)
    save_figure(fig, out_dir / "plots" / "training.png")
    metrics = {
        "env": cfg.env,
        "seed": cfg.seed,
        "preset": cfg.sac.name,
        "frames": cfg.sac.total_frames,
        "expert_frames": expert_frames,  # expert.pt is the actor after these env steps
        "eval_return": expert_return,  # expert.pt's evaluation return
        "eval_episodes": cfg.sac.eval_episodes,
        "normalised_score": reference.normalised(expert_return),
        "reference_returns": {"random": reference.random, "expert": reference.expert},
        "final_eval_return": final,  # the last actor's
        "medium": {"frames": frames, "eval_return": medium_return},
        "time_s": round(seconds, 1),
    }
    atomic_write_json(metrics, out_dir / "metrics.json")
    close_logger(logger)
    print(
        f"\nSAC on {cfg.env}: expert.pt (after {expert_frames} env steps) returns "
        f"{expert_return:.1f} ({metrics['normalised_score']:.1f} normalised, D4RL's random "
        f"{reference.random:.0f} / expert {reference.expert:.0f})  ->  {out_dir}\n"
        f"  the last evaluation {final:.1f}; {cfg.sac.total_frames} env steps in "
        f"{seconds / 60:.1f} min"
    )
    return metrics


@hydra.main(config_path="config/train_expert", config_name="train_expert", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return run(cfg)["eval_return"]


if __name__ == "__main__":
    main()
