"""DOI on any pair of local Minari datasets (``recipes/doi.py task=minari``).

D_O is ``task.offline``, D_E ``task.expert`` (only its states, and its rewards for the reference
return); Π of c(s) and q(z|s) are ``task.expert_features`` / ``task.skill_features``
(:func:`~doi_torchrl.data.task_data.feature_spec`; default: the whole flat observation). The
evaluation runs in the env Minari recovers from D_O, or in ``task.env`` (a Gymnasium id,
``module:Id`` imports the module registering it), ``num_skills × preset.eval_rollouts`` episodes
in lockstep, the deterministic action clipped to the action space; it reports
``return_pct_expert``, ``success_rate`` where the env's ``info`` holds ``task.success_key``, and
``sf_l2_distance`` on the standardised skill projection; pictures: ``plots/skill_features.png``
and ``videos/skill_<z>.mp4`` where the env renders.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from doi_torchrl.config import DataConfig, PresetConfig, TaskConfig
from doi_torchrl.data import DatasetError, OfflineDataset, from_minari
from doi_torchrl.data.layout import ACTION, EPISODE, OBSERVATION, REWARD
from doi_torchrl.data.minari import _flat_names, _is_local, _leaf, minari_dataset_path
from doi_torchrl.data.stamp import dataset_files
from doi_torchrl.data.task_data import TaskData, feature_spec
from doi_torchrl.io import DirLock, atomic_write, remove_stale_staging_tree
from doi_torchrl.metrics import successor_feature_distance, successor_features
from doi_torchrl.models import FeatureProjection, SkillConditionedPolicy
from doi_torchrl.plotting import pyplot, save_figure
from doi_torchrl.tasks.base import EXPERT_CACHE, Evaluation, Task, TaskEvaluation, register

__all__ = ["MinariTask"]


def minari_cache_dir(*dataset_ids: str) -> Path:
    """A folder under ``EXPERT_CACHE`` (the Minari store is only read) named after the datasets'
    resolved paths and their (non-hidden) files' sizes and modification times."""
    stamp = []
    for dataset_id in dataset_ids:
        root = minari_dataset_path(dataset_id).resolve()
        stamp.append(str(root))
        for f in sorted(dataset_files(root)):
            st = f.stat()
            stamp.append(f"{f.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}")
    return EXPERT_CACHE / ("minari-" + hashlib.sha256("|".join(stamp).encode()).hexdigest()[:16])


def _expert_mean_return(expert: OfflineDataset, dataset_id: str) -> float:
    """Mean episode return of a dataset (``("next", "reward")`` summed per episode)."""
    td = expert.td
    if REWARD not in td.keys(include_nested=True):
        raise DatasetError(
            "expert dataset holds no rewards: return % of the expert is undefined",
            key=REWARD,
            path=dataset_id,
        )
    episode = td[EPISODE].reshape(-1).long()
    _, index = torch.unique(episode, return_inverse=True)
    sums = torch.zeros(int(index.max()) + 1, dtype=torch.float64)
    sums.index_add_(0, index, td[REWARD].reshape(-1).double())
    value = float(sums.mean())
    if not np.isfinite(value) or abs(value) < 1e-8:
        raise DatasetError(
            "the expert dataset's mean episode return is 0 (or not finite): return % of the "
            "expert is undefined",
            key=REWARD,
            found=f"mean episode return {value}",
            path=dataset_id,
        )
    return value


class _GymBatch:
    """``num_envs`` gymnasium envs stepped in lockstep, observations as ``[N, D]`` tensors laid
    out as :func:`~doi_torchrl.data.from_minari` does; an env that ended is no longer stepped (it
    repeats its last observation, zero reward, ``alive = False``)."""

    def __init__(self, make_one, num_envs: int, observation_keys: list[str]) -> None:
        self.envs = [make_one() for _ in range(num_envs)]
        space = self.envs[0].observation_space
        self.paths = dict((name, path) for path, name in _flat_names(space))
        self.keys = list(observation_keys) or [OBSERVATION]
        self.is_dict = bool(observation_keys)
        act = self.envs[0].action_space
        self.low = torch.as_tensor(act.low, dtype=torch.float32)
        self.high = torch.as_tensor(act.high, dtype=torch.float32)
        self.alive = torch.ones(num_envs, dtype=torch.bool)
        self._last: list[Any] = []

    def _td(self, observations: list[Any]) -> TensorDict:
        n = len(observations)
        td = TensorDict({}, batch_size=[n])
        if self.is_dict:
            for name in self.keys:
                path = self.paths[name]
                value = [
                    np.asarray(_leaf(o, path), dtype=np.float32).reshape(-1) for o in observations
                ]
                td.set(name, torch.as_tensor(np.stack(value)))
            td.set(OBSERVATION, torch.cat([td[k] for k in self.keys], -1))
        else:
            value = [np.asarray(o, dtype=np.float32).reshape(-1) for o in observations]
            td.set(OBSERVATION, torch.as_tensor(np.stack(value)))
        return td

    def reset(self, seed: int) -> TensorDict:
        self.alive[:] = True
        self._last = [env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)]
        return self._td(self._last)

    def step(self, action: torch.Tensor, success_key: str):
        action = torch.maximum(torch.minimum(action.detach().cpu().float(), self.high), self.low)
        n = len(self.envs)
        reward = torch.zeros(n)
        success = torch.zeros(n, dtype=torch.bool)
        has_success = False
        for i, env in enumerate(self.envs):
            if not self.alive[i]:
                continue
            obs, r, term, trunc, info = env.step(action[i].numpy())
            self._last[i] = obs
            reward[i] = float(r)
            if success_key in info:
                has_success = True
                success[i] = bool(info[success_key])
            if term or trunc:
                self.alive[i] = False
        return self._td(self._last), reward, success, has_success

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _features(td: TensorDict, spec, stats) -> torch.Tensor:
    """The standardised skill projection of ``td``; ``[N, 0]`` without one (a single policy)."""
    if not spec:
        return torch.zeros(td.shape[0], 0)
    raw = FeatureProjection(spec, "_").project(td)
    return raw if stats is None else (raw - stats[0]) / stats[1]


@torch.no_grad()
def _rollouts(e: Evaluation, data: TaskData, actor, num_skills: int, make_env, success_key: str):
    episodes = e.rollouts
    n = num_skills * episodes
    skills = torch.arange(num_skills).repeat_interleave(episodes)
    env = make_env(n, e.env_seed)
    policy = SkillConditionedPolicy(actor, skills, num_skills).cpu()
    td = env.reset(e.env_seed)
    returns = torch.zeros(n)
    lengths = torch.zeros(n)
    succeeded = torch.zeros(n, dtype=torch.bool)
    reported = False
    feats, valid = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(e.steps):
            if not env.alive.any():
                break
            alive = env.alive.clone()
            feats.append(_features(td, data.skill_projection, data.skill_feature_stats))
            valid.append(alive)
            action = policy(td.clone())[ACTION]
            td, reward, success, has_success = env.step(action, success_key)
            reported |= has_success
            returns += reward * alive
            lengths += alive.float()
            succeeded |= success & alive
    env.close()
    feats, valid = torch.stack(feats, 1), torch.stack(valid, 1)
    return skills, returns, lengths, succeeded, reported, feats, valid


def _evaluate(task: MinariTask, data: TaskData, actor, num_skills: int) -> TaskEvaluation:
    ev, expert_return = task.evaluation, task.expert_return
    skills, returns, lengths, succeeded, reported, feats, valid = _rollouts(
        ev, data, actor, num_skills, task.make_env, task.success_key
    )
    e = ev.rollouts
    per_skill, per_z = [], {}
    for z in range(num_skills):
        rows = skills == z
        entry = {
            "skill": z,
            "return_pct_expert": float(100.0 * returns[rows].mean() / expert_return),
            "return": float(returns[rows].mean()),
            "episode_length": float(lengths[rows].mean()),
        }
        if reported:
            entry["success_rate"] = float(succeeded[rows].float().mean())
        per_skill.append(entry)
        for key in ("return_pct_expert", "success_rate"):
            if key in entry:
                per_z[f"{key}/{z}"] = entry[key]
    metrics: dict[str, Any] = {
        "return_pct_expert": float(np.mean([s["return_pct_expert"] for s in per_skill])),
        "expert_return": expert_return,
        "per_skill": per_skill,
    }
    if data.skill_projection:
        f = feats.reshape(num_skills, e, *feats.shape[1:])
        psi = successor_features(f, ev.gamma, valid.reshape(num_skills, e, -1))
        metrics["sf_l2_distance"] = float(successor_feature_distance(psi))
    if reported:
        metrics["success_rate"] = float(np.mean([s["success_rate"] for s in per_skill]))
    keys = ("return_pct_expert", "sf_l2_distance", "success_rate")
    scalars = {k: metrics[k] for k in keys if k in metrics} | per_z
    return TaskEvaluation(
        metrics=metrics, scalars=scalars, extra={"rollout_features": (skills, feats, valid)}
    )


def _pictures(e: Evaluation, actor, num_skills: int, out_dir: Path, evaluation, make_env):
    """``plots/skill_features.png`` (each skill's visited states in the first two skill
    features) and one video per skill where the env renders."""
    plots: dict[str, Path] = {}
    skills, feats, valid = evaluation.extra["rollout_features"]
    if feats.shape[-1] >= 1:
        plt = pyplot()
        fig, ax = plt.subplots(figsize=(5, 5))
        for z in range(num_skills):
            rows = skills == z
            pts = feats[rows][valid[rows]]
            y = pts[:, 1] if pts.shape[-1] > 1 else torch.zeros(len(pts))
            ax.scatter(pts[:, 0], y, s=3, alpha=0.5, label=f"skill {z}")
        ax.set_xlabel("skill feature 0 (standardised)")
        ax.set_ylabel("skill feature 1 (standardised)")
        ax.legend(markerscale=4)
        ax.set_title(f"visited states per skill (ε = {e.epsilon})")
        path = out_dir / "plots" / "skill_features.png"
        save_figure(fig, path)
        plots["skill_features"] = path
    videos: dict[str, Path] = {}
    if e.video_steps > 0:
        videos = _videos(e, actor, num_skills, out_dir / "videos", make_env)
    return plots, videos


def _videos(e: Evaluation, actor, num_skills: int, out_dir: Path, make_env) -> dict[str, Path]:
    try:
        import imageio.v2 as imageio
    except ImportError:  # videos are optional
        return {}
    out_dir.mkdir(parents=True, exist_ok=True)
    videos = {}
    for z in range(num_skills):
        env = make_env(1, e.video_seed, render=True)
        policy = SkillConditionedPolicy(actor, torch.tensor([z]), num_skills).cpu()
        td = env.reset(e.video_seed + z)
        frames = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(e.video_steps):
                frame = env.envs[0].render()
                if frame is None:
                    break
                frames.append(np.asarray(frame))
                if not env.alive.any():
                    break
                td, *_ = env.step(policy(td.clone())[ACTION], "success")
        env.close()
        if not frames:
            return {}
        path = out_dir / f"skill_{z}.mp4"
        atomic_write(
            path, lambda tmp, frames=frames: imageio.mimwrite(tmp, frames, fps=30, format="mp4")
        )
        videos[f"video/skill_{z}"] = path
    return videos


def _env_factory(offline_id: str, env_id: str | None, evaluate: bool):
    """``make_one(**kwargs)``: a gymnasium env of ``env_id`` if given, else D_O's recorded one;
    with ``evaluate``, one is made and closed here, so a missing env is refused before training."""
    import gymnasium as gym
    import minari

    if env_id:
        make_one = lambda **kwargs: gym.make(env_id, **kwargs)  # noqa: E731
        what = f"task.env={env_id}"
    else:
        dataset = minari.load_dataset(offline_id)
        if dataset.spec.env_spec is None and evaluate:
            raise DatasetError(
                "D_O records no environment to evaluate the skill policies in (its Minari "
                "metadata has env_spec None, as for data written from buffers); give one with "
                "task.env=<Gymnasium env id>, or pass evaluate=false to train and write the "
                "offline metrics only",
                path=f"minari:{offline_id}",
            )
        make_one = dataset.recover_environment
        what = f"the env recorded in minari:{offline_id}"
    if evaluate:
        try:
            make_one().close()
        except Exception as err:
            raise DatasetError(
                f"cannot make {what} to evaluate in ({type(err).__name__}: {err}); install what "
                "it needs, give another with task.env=<Gymnasium env id>, or pass evaluate=false",
                path=f"minari:{offline_id}",
            ) from err
    return make_one


#: The Minari store datasets a task collects go to when ``MINARI_DATASETS_PATH`` is unset.
TASK_STORE = Path("outputs") / "minari"


def task_store() -> Path:
    """``$MINARI_DATASETS_PATH``, else :data:`TASK_STORE` (then set as ``MINARI_DATASETS_PATH``)."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    if root:
        return Path(root)
    root = TASK_STORE.resolve()
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
    return root


def ensure_collected(
    ids: tuple[str, str], collect: Callable[[], Any], what: str
) -> tuple[str, str]:
    """The datasets ``ids`` (D_E, D_O) of a task's own collection in the local Minari store
    (:func:`task_store`). When both are complete the store is only read (it may be read-only);
    else ``collect()`` writes them under the namespace folder's lock (a second job waits), after
    removing what a killed collection left there."""
    root = task_store()
    if all(_is_local(i) for i in ids):
        return ids
    namespace = minari_dataset_path(ids[0]).parent
    lock = DirLock(namespace, what="data cache")
    lock.acquire(wait=True)
    try:
        if not all(_is_local(i) for i in ids):
            print(f"collecting the {what} into {root}")
            remove_stale_staging_tree(namespace)
            collect()
    finally:
        lock.release()
    return ids


@register
class MinariTask(Task):
    """DOI on ``task``'s Minari datasets (:class:`~doi_torchrl.config.TaskConfig`). A task on
    Minari data with its own metrics subclasses it, passing its own ``task``."""

    name = "minari"

    def __init__(
        self,
        task: TaskConfig,
        data: DataConfig | None,
        preset: PresetConfig,
        evaluation: Evaluation,
        *,
        skill_features: Any = (),
        device: Any = "cpu",
        progress: bool = True,
        evaluate: bool = True,
    ) -> None:
        t = task
        offline = from_minari(t.offline, expert=False)
        expert = from_minari(t.expert, expert=True)
        action = offline.td[ACTION]
        if action.abs().max() > 1.0 + 1e-6:
            raise DatasetError(
                "actions outside [-1, 1]: the skill policies are tanh-squashed to [-1, 1] "
                "(rescale the dataset's actions to [-1, 1])",
                key=ACTION,
                found=f"range [{float(action.min()):.3g}, {float(action.max()):.3g}]",
                path=t.offline,
            )
        keys = list(offline.card.observation_keys)  # a dict observation's entries, in order
        expert_features, skill_features = (
            feature_spec(getattr(t, k), f"task.{k}", [OBSERVATION, *keys])
            if getattr(t, k)
            else [(OBSERVATION, None)]
            for k in ("expert_features", "skill_features")
        )
        obs_dim = offline.td[OBSERVATION].shape[-1]
        if t.policy_observation is not None and any(i >= obs_dim for i in t.policy_observation):
            raise ValueError(
                f"task.policy_observation {list(t.policy_observation)} indexes beyond the flat "
                f"observation of {t.offline} ({obs_dim} features)"
            )
        self.expert_return = _expert_mean_return(expert, t.expert) if evaluate else None
        self._make_one = _env_factory(t.offline, getattr(t, "env", None), evaluate)
        self._observation_keys = keys
        self.success_key = t.success_key
        super().__init__(
            expert,
            offline,
            expert_features,
            skill_features,
            evaluation,
            policy_observation=t.policy_observation,
            cache_dir=minari_cache_dir(t.offline, t.expert),
            env_options={"minari": {"offline": t.offline, "expert": t.expert}},
            export_info={
                "action": "the env's action, clipped to its action space; policy output in [-1, 1]",
            },
            expert_path=t.expert,
            offline_path=t.offline,
        )

    def make_env(self, num_envs: int, seed: int, device: Any = "cpu", render: bool = False):
        """``num_envs`` of the dataset's env in lockstep."""
        kwargs = {"render_mode": "rgb_array"} if render else {}
        return _GymBatch(lambda: self._make_one(**kwargs), num_envs, self._observation_keys)

    def evaluate(self, data: TaskData, actor, num_skills: int, device: Any) -> TaskEvaluation:
        return _evaluate(self, data, actor, num_skills)

    def pictures(self, data, actor, num_skills: int, out_dir: Path, evaluation):
        return _pictures(self.evaluation, actor, num_skills, out_dir, evaluation, self.make_env)
