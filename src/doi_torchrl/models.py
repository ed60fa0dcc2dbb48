"""Networks (value, actor, discriminators, the projection Π) and exported policies: ordinary
``TensorDictModule`` s (keys and shapes: docs/algorithm.md, "Loss API") that standardise their
input inside, so the statistics travel with every saved or exported policy."""

from __future__ import annotations

import copy
import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal

from doi_torchrl.io import ReadBackError, atomic_save_torch, load_torch

__all__ = [
    "load_expert",
    "load_policy",
    "make_actor",
    "make_expert_actor",
    "make_skill_discriminator",
    "make_state_discriminator",
    "make_value_network",
    "save_expert",
]


class Standardize(nn.Module):
    """``(x - mean) / std`` with the statistics stored as buffers (saved in ``state_dict``)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, min_std: float = 1e-6) -> None:
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if mean.shape != std.shape:
            raise ValueError(f"Standardize: mean {tuple(mean.shape)} vs std {tuple(std.shape)}")
        self.register_buffer("mean", mean)
        self.register_buffer("std", std.clamp_min(min_std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def mlp(in_features: int, out_features: int, hidden: Sequence[int] = (256, 256)) -> MLP:
    """A ReLU MLP (TorchRL's ``MLP``) with the given hidden widths."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden),
        activation_class=nn.ReLU,
    )


@functools.cache
def _bernoulli_is_uniform_threshold() -> bool:
    """Whether this torch's CPU ``bernoulli_(q)`` draws ``rand(float64) < q`` (its default
    kernel; the MKL one, used on Intel CPUs, draws its own stream). Probed once, on a private
    generator."""
    gen = torch.Generator().manual_seed(0)
    mask = torch.empty(1024).bernoulli_(0.5, generator=gen)
    gen.manual_seed(0)
    uniform = torch.rand(1024, generator=gen, dtype=torch.float64)
    return torch.equal(mask, (uniform < 0.5).float())


def dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """``nn.functional.dropout(x, p, training=True)``, the same draws and the same result. On
    the CPU, where ``bernoulli_`` is a threshold on uniform doubles, the mask is drawn as those
    doubles (``torch.rand``, cheaper than ``bernoulli_``), then scaled and applied as ``dropout``
    does: ``x * (mask / (1 - p))``."""
    if x.device.type != "cpu" or not _bernoulli_is_uniform_threshold():
        return nn.functional.dropout(x, p, training=True)
    keep = 1.0 - p
    noise = (torch.rand(x.shape, dtype=torch.float64) < keep).to(x.dtype)
    return x * noise.div_(keep)


class SkillEnsembleMLP(nn.Module):
    """One ReLU MLP per skill, run batched: ``(x [B, in], skill one-hot [B, Z]) -> [B, out]``.

    Layers hold ``[Z, in, out]`` weights (``nn.Linear``'s init), no parameter shared. A skill-major
    batch (Z equal one-hot blocks, skill 0 first) runs each block through its own member only
    (``bmm``); any other through every member. ``dropout``: after each hidden ReLU, training only.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden: Sequence[int],
        num_members: int,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:  # NaN fails too
            raise ValueError(f"SkillEnsembleMLP: dropout must lie in [0, 1), got {dropout!r}")
        self.dropout = float(dropout)
        sizes = [int(in_features), *[int(h) for h in hidden], int(out_features)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / fan_in**0.5  # nn.Linear's default initialisation
            weight = torch.empty(num_members, fan_in, fan_out).uniform_(-bound, bound)
            bias = torch.empty(num_members, fan_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))

    def forward(self, x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]  # any leading batch dimensions
        x, skill = x.reshape(-1, x.shape[-1]), skill.reshape(-1, skill.shape[-1])
        if self._skill_major(skill):
            out = self._forward_skill_major(x)
        else:
            out = self._forward_every_member(x, skill)
        return out.reshape(*lead, out.shape[-1])

    def _skill_major(self, skill: torch.Tensor) -> bool:
        """Whether ``skill`` is ``Z`` equal blocks of one-hot rows in member order; never under
        ``torch.compile`` or ``torch.export``, which trace the general path."""
        rows, members = skill.shape
        if torch.compiler.is_compiling() or torch.compiler.is_exporting():
            return False
        if members != self.weights[0].shape[0] or rows == 0 or rows % members:
            return False
        blocks = torch.eye(members, dtype=skill.dtype, device=skill.device)
        return torch.equal(skill, blocks.repeat_interleave(rows // members, dim=0))

    def _forward_skill_major(self, x: torch.Tensor) -> torch.Tensor:
        members = self.weights[0].shape[0]
        h = x.reshape(members, -1, x.shape[-1])
        h = torch.bmm(h, self.weights[0]) + self.biases[0].unsqueeze(1)
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            h = torch.bmm(self.hidden_activation(h), w) + b.unsqueeze(1)
        return h.reshape(-1, h.shape[-1])

    def hidden_activation(self, h: torch.Tensor) -> torch.Tensor:
        """ReLU, then dropout in training mode."""
        h = torch.relu(h)
        if self.dropout and self.training:
            h = dropout(h, self.dropout)
        return h

    def member(self, index: int) -> SkillEnsembleMLP:
        """Member ``index`` alone: a one-member ensemble holding copies of its weights (and its
        dropout rate), what one skill's deployed policy runs (with the one-hot ``[[1.0]]``)."""
        single = copy.deepcopy(self)
        with torch.no_grad():
            for params in (single.weights, single.biases):
                for i, p in enumerate(params):
                    params[i] = nn.Parameter(p[index : index + 1].clone())
        return single

    def _forward_every_member(self, x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """Every row through every member, each keeping its skill's output (also soft skills)."""
        h = torch.einsum("bi,zio->bzo", x, self.weights[0]) + self.biases[0]
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            h = torch.einsum("bzi,zio->bzo", self.hidden_activation(h), w) + b
        return (h * skill.to(h.dtype).unsqueeze(-1)).sum(-2)


def _stats(stats: tuple[torch.Tensor, torch.Tensor] | None, dim: int) -> Standardize:
    mean, std = (torch.zeros(dim), torch.ones(dim)) if stats is None else stats
    if torch.as_tensor(mean).numel() != dim:
        raise ValueError(
            f"normalisation statistics have {torch.as_tensor(mean).numel()} entries, "
            f"the network input has {dim}"
        )
    return Standardize(mean, std)


class AbsorbingInput(nn.Module):
    """``(obs, flag) -> net([standardise(obs) · (1 − flag), flag])``: on the absorbing state
    (``flag`` 1) the flag alone sets the output."""

    def __init__(self, standardize: nn.Module, net: nn.Module) -> None:
        super().__init__()
        self.standardize = standardize
        self.net = net

    def forward(self, obs: torch.Tensor, flag: torch.Tensor) -> torch.Tensor:
        flag = flag.to(obs.dtype)
        return self.net(torch.cat([self.standardize(obs) * (1.0 - flag), flag], dim=-1))


def make_value_network(
    obs_dim: int,
    num_skills: int = 1,
    *,
    stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    obs_key: NestedKey = "observation",
    hidden: Sequence[int] = (256, 256),
    absorbing_key: NestedKey | None = None,
) -> TensorDictModule:
    """V(s): reads ``obs_key`` (and the absorbing flag ``[B, 1]`` at ``absorbing_key``, so that
    V(s_abs) is a value of its own) and writes ``"state_value"`` ``[B, num_skills]``."""
    if absorbing_key is None:
        net = nn.Sequential(_stats(stats, obs_dim), mlp(obs_dim, num_skills, hidden))
        return TensorDictModule(net, in_keys=[obs_key], out_keys=["state_value"])
    net = AbsorbingInput(_stats(stats, obs_dim), mlp(obs_dim + 1, num_skills, hidden))
    return TensorDictModule(net, in_keys=[obs_key, absorbing_key], out_keys=["state_value"])


class _SkillActorNet(nn.Module):
    """``[standardise(obs), skill] -> (loc, scale)`` of a Tanh-Gaussian head."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        num_skills: int,
        stats: tuple[torch.Tensor, torch.Tensor] | None,
        hidden: Sequence[int],
        obs_indices: Sequence[int] | None = None,
        per_skill: bool = False,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        idx = torch.arange(obs_dim) if obs_indices is None else torch.as_tensor(obs_indices)
        if idx.numel() == 0 or int(idx.min()) < 0 or int(idx.max()) >= obs_dim:
            raise ValueError(f"obs_indices must select features of the {obs_dim}-dim observation")
        if dropout and not per_skill:
            raise ValueError("dropout needs per_skill=True")
        self.obs_dim = int(obs_dim)
        self.register_buffer("obs_indices", idx.long())
        if stats is not None:
            stats = (torch.as_tensor(stats[0])[idx], torch.as_tensor(stats[1])[idx])
        self.standardize = _stats(stats, idx.numel())
        self.per_skill = bool(per_skill)
        if self.per_skill:  # one network per skill, run batched
            self.body = SkillEnsembleMLP(
                idx.numel(), 2 * action_dim, hidden, num_skills, dropout=dropout
            )
        else:  # one network reading [s, one-hot z]
            self.body = mlp(idx.numel() + num_skills, 2 * action_dim, hidden)
        self.params = NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-3)

    def forward(self, obs: torch.Tensor, skill: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.standardize(obs.index_select(-1, self.obs_indices))
        if self.per_skill:
            return self.params(self.body(x, skill))
        return self.params(self.body(torch.cat([x, skill.to(x.dtype)], dim=-1)))

    def deterministic_action(self, obs: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """``tanh(loc)``: the actor's deterministic action."""
        loc, _ = self(obs, skill)
        return torch.tanh(loc)


def make_actor(
    obs_dim: int,
    action_dim: int,
    num_skills: int,
    *,
    stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    obs_key: NestedKey = "observation",
    hidden: Sequence[int] = (256, 256),
    obs_indices: Sequence[int] | None = None,
    per_skill: bool = False,
    dropout: float = 0.0,
) -> ProbabilisticActor:
    """π(a | s, z): a Tanh-Gaussian ``ProbabilisticActor`` on ``[-1, 1]`` reading ``obs_key`` and
    ``"skill"`` (one-hot ``[B, Z]``). ``per_skill``: one network per skill
    (:class:`SkillEnsembleMLP`, with ``dropout``); ``obs_indices``: the features it reads."""
    net = _SkillActorNet(
        obs_dim, action_dim, num_skills, stats, hidden, obs_indices, per_skill, dropout
    )
    module = TensorDictModule(net, in_keys=[obs_key, "skill"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=False,
    )


def make_skill_discriminator(
    in_dim: int,
    num_skills: int,
    *,
    in_key: NestedKey = "skill_features",
    hidden: Sequence[int] = (128, 128),
) -> TensorDictModule:
    """q(z | Π(s)): reads ``in_key`` and writes ``"logits"`` ``[B, Z]``."""
    return TensorDictModule(mlp(in_dim, num_skills, hidden), in_keys=[in_key], out_keys=["logits"])


def make_state_discriminator(
    in_dim: int,
    *,
    in_key: NestedKey = "expert_features",
    hidden: Sequence[int] = (128, 128),
) -> TensorDictModule:
    """c(Π(s)): reads ``in_key`` and writes the expert-vs-offline ``"logit"`` ``[B, 1]``."""
    return TensorDictModule(mlp(in_dim, 1, hidden), in_keys=[in_key], out_keys=["logit"])


class FeatureProjection(TensorDictModuleBase):
    """The projection Π: ``spec`` ``[(key, indices or None), ...]`` (``None``: the whole last
    dimension) sliced, concatenated to ``[*, F]`` under ``out_key`` and standardised with
    ``stats`` (mean, std of the projected features) when given."""

    def __init__(
        self,
        spec: Sequence[tuple[NestedKey, Sequence[int] | None]],
        out_key: NestedKey,
        stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        self.spec = [(key, None if idx is None else list(idx)) for key, idx in spec]
        self.in_keys = [key for key, _ in self.spec]
        self.out_keys = [out_key]
        self.standardize = None if stats is None else Standardize(*stats)

    def project(self, td: TensorDictBase) -> torch.Tensor:
        """The raw (not standardised) features ``[*, F]``."""
        parts = []
        for key, idx in self.spec:
            if key not in td.keys(include_nested=True):
                raise KeyError(f"FeatureProjection: key {key!r} missing from the tensordict")
            x = td.get(key)
            parts.append(x if idx is None else x[..., idx])
        return torch.cat(parts, dim=-1).float()

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        x = self.project(td)
        if self.standardize is not None:
            x = self.standardize(x)
        td.set(self.out_keys[0], x)
        return td


class SkillConditionedPolicy(TensorDictModuleBase):
    """Writes a fixed one-hot ``"skill"`` per batch element (``skills``: one index per env of a
    batched env), then runs the actor."""

    def __init__(self, actor: TensorDictModuleBase, skills: torch.Tensor, num_skills: int) -> None:
        super().__init__()
        self.actor = actor
        self.num_skills = int(num_skills)
        self.register_buffer("skills", torch.as_tensor(skills, dtype=torch.long))
        self.in_keys = [k for k in actor.in_keys if k != "skill"]
        self.out_keys = list(actor.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        one_hot = nn.functional.one_hot(self.skills, self.num_skills).to(torch.float32)
        td.set("skill", one_hot.expand(*td.batch_size, self.num_skills).to(td.device))
        return self.actor(td)


def _check_observation(observation: torch.Tensor, obs_dim: int, what: str) -> None:
    """Refuse an observation that is not a real ``[B, obs_dim]`` tensor, naming what came."""
    expected = f"{what}: expected observation [B, {obs_dim}] float32"
    if not isinstance(observation, torch.Tensor):
        raise TypeError(f"{expected} tensor, got {type(observation).__name__}")
    if observation.dim() != 2 or observation.shape[-1] != obs_dim:
        dtype = str(observation.dtype).removeprefix("torch.")
        raise ValueError(f"{expected}, got shape {list(observation.shape)} {dtype}")
    if observation.dtype.is_complex:
        raise TypeError(f"{expected}, got dtype {observation.dtype}")


class DeployablePolicy(nn.Module):
    """``observation [B, obs_dim] -> action``, for ``torch.export``: the actor's deterministic
    action for one fixed skill, normalisation included. With one network per skill it holds and
    runs that skill's network alone (copied out of the batched ensemble: 1/Z of the actor's
    weights and arithmetic). The program casts the observation to float32 and raises
    ``RuntimeError`` on NaN or inf; eagerly a wrong shape is refused too."""

    def __init__(self, actor: ProbabilisticActor, skill: int, num_skills: int) -> None:
        super().__init__()
        try:
            net = actor.module[0].module
        except (AttributeError, IndexError, TypeError):
            net = None
        if not isinstance(net, _SkillActorNet):
            raise TypeError(
                f"DeployablePolicy expects an actor built by make_actor, got {type(actor).__name__}"
            )
        if not 0 <= int(skill) < num_skills:
            raise ValueError(f"DeployablePolicy: skill {skill} outside 0..{num_skills - 1}")
        self.obs_dim = net.obs_dim
        self.skill_index = int(skill)
        self.net = copy.deepcopy(net)
        if net.per_skill:  # this skill's own network alone, a one-member ensemble
            self.net.body = net.body.member(self.skill_index)
            onehot = torch.ones(1)
        else:  # the shared network, reading [s, one-hot z]
            onehot = nn.functional.one_hot(torch.tensor(skill), num_skills).float()
        self.register_buffer("skill", onehot)
        self.eval()

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        what = f"policy of skill {self.skill_index}"
        _check_observation(observation, self.obs_dim, what)  # static under export: no graph op
        # an explicit copy, so that the cast is recorded in the exported program
        observation = torch.ops.aten._to_copy(observation, dtype=torch.float32)
        torch._assert_async(
            torch.isfinite(observation).all(),
            f"{what}: the observation holds NaN or inf; expected finite [B, {self.obs_dim}] "
            "float32 values",
        )
        skill = self.skill.expand(*observation.shape[:-1], self.skill.shape[-1])
        return self.net.deterministic_action(observation, skill)


class ExportedPolicy(nn.Module):
    """An exported policy program whose input is checked first: a wrongly shaped observation
    gets a clear message rather than torch's guard failure."""

    def __init__(self, program: torch.export.ExportedProgram, path: str = "policy") -> None:
        super().__init__()
        self.module_ = program.module()
        user = program.graph_signature.user_inputs
        node = next(n for n in program.graph.nodes if n.op == "placeholder" and n.name == user[0])
        self.obs_dim = int(node.meta["val"].shape[-1])
        self.what = f"policy {path}"

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        _check_observation(observation, self.obs_dim, self.what)
        return self.module_(observation)


def load_policy(path) -> ExportedPolicy:
    """Load ``skill_<z>.pt2`` (:func:`doi_torchrl.pipeline.export_policies`) with its input
    checked; a damaged file raises :class:`~doi_torchrl.io.ReadBackError` naming it."""
    try:
        program = torch.export.load(os.fspath(path))
    except FileNotFoundError:
        raise
    except Exception as err:  # a corrupt or truncated archive: name the file
        raise ReadBackError(f"exported policy {os.fspath(path)!r} cannot be read: {err}") from err
    return ExportedPolicy(program, os.fspath(path))


# --------------------------------------------------------------------- locomotion experts
def make_expert_actor(
    obs_dim: int, low: torch.Tensor, high: torch.Tensor, hidden: Sequence[int] = (256, 256)
) -> ProbabilisticActor:
    """A locomotion expert's actor: ``"observation" -> "action"``, a tanh-Gaussian within
    ``[low, high]`` whose mean and scale an MLP of widths ``hidden`` gives (SAC's actor,
    ``recipes/train_expert.py``; no standardisation: Gymnasium's observations as they are)."""
    act_dim = low.shape[-1]
    net = nn.Sequential(
        mlp(obs_dim, 2 * act_dim, hidden),
        NormalParamExtractor(),  # [loc, scale]: scale by a biased softplus, as TorchRL's SAC
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Bounded(low, high, shape=low.shape),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )


def save_expert(
    actor: ProbabilisticActor, path: str | os.PathLike, info: Mapping[str, Any]
) -> Path:
    """A :func:`make_expert_actor` actor's weights, widths and bounds and ``info`` (its env, its
    return) in one file (:func:`load_expert`), written atomically."""
    space = actor.spec["action"].space
    net = actor.module[0].module  # the MLP and the [loc, scale] split
    linears = [m for m in net[0] if isinstance(m, nn.Linear)]
    state = {
        "hidden": [m.out_features for m in linears[:-1]],
        "obs_dim": linears[0].in_features,
        "low": space.low.cpu(),
        "high": space.high.cpu(),
        "weights": {k: v.cpu() for k, v in net.state_dict().items()},
        "info": dict(info),
    }
    return atomic_save_torch(state, path)


def load_expert(path: str | os.PathLike) -> tuple[ProbabilisticActor, dict]:
    """``(actor, info)`` from :func:`save_expert`'s file, on the CPU; a file of anything else
    is refused, naming it."""
    state = load_torch(path, "expert", map_location="cpu", weights_only=True)
    keys = {"hidden", "obs_dim", "low", "high", "weights", "info"}
    if not isinstance(state, Mapping) or not keys <= set(state):
        raise ReadBackError(
            f"expert {os.fspath(path)!r} lacks {sorted(keys - set(state or {}))}: it is not a "
            "file written by save_expert (recipes/train_expert.py)"
        )
    actor = make_expert_actor(int(state["obs_dim"]), state["low"], state["high"], state["hidden"])
    actor.module[0].module.load_state_dict(state["weights"])
    return actor, dict(state["info"])
