"""Typed configuration of the recipes: Hydra structured configs, one dataclass per stage.

The dataclasses are the schema (every key, type, default and meaning); Hydra checks the types
while composing, :func:`validate_config` the ranges (``__post_init__``) before a recipe writes
anything. A recipe's config inherits the flat stages (``epsilon=``, ``seed=``) and nests
:class:`PresetConfig` (``preset.batch_size=``) and :class:`ExtractionConfig`.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any  # noqa: UP035  (OmegaConf reads typing generics)

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

__all__ = [
    "ConfigError",
    "DOIRecipeConfig",
    "DataConfig",
    "ExpertRecipeConfig",
    "ExtractionConfig",
    "PresetConfig",
    "SACConfig",
    "TaskConfig",
    "note_multirun",
    "ray_runtime_env",
    "validate_config",
]

LOGGERS = ("wandb", "csv", "none")

#: Config keys that do not change a run's results: a run resumes whatever they are, and they
#: leave a multirun's folder name alone.
NON_RESULT_KEYS = (
    "logger",
    "progress",
    "overwrite",
    "out_dir",
    "device",
    "num_threads",
    "wandb_project",
    "evaluate",  # trains the same networks; a finished run without evaluation is evaluated later
)


class ConfigError(ValueError):
    """A configuration value out of its range; the message names every offending key."""


def _refuse(errors: list[str]) -> None:
    if errors:
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(errors))


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _positive_ints(obj: Any, names: tuple[str, ...], low: int, prefix: str = "") -> list[str]:
    return [
        f"{prefix}{n} must be an integer >= {low}, got {getattr(obj, n)!r}"
        for n in names
        if getattr(obj, n) < low
    ]


def _non_negative_numbers(obj: Any, names: tuple[str, ...]) -> list[str]:
    return [
        f"{n} must be a finite number >= 0, got {getattr(obj, n)!r}"
        for n in names
        if not (_is_number(getattr(obj, n)) and getattr(obj, n) >= 0)
    ]


# ------------------------------------------------------------------------------- stages
@dataclass
class RunConfig:
    """Run and outputs: seeds, device, logger and the run folder."""

    seed: int = 0  # seed of the networks, the samplers and the evaluation's initial states
    device: str = "auto"  # auto (cuda if available) | cpu | cuda | cuda:N
    # torch CPU threads (null: the cores free for this run, shared among a parallel launcher's
    # jobs; doi_torchrl.threads)
    num_threads: int | None = None
    logger: str = "csv"  # wandb | csv | none
    wandb_project: str = "doi-torchrl"  # W&B project of logger=wandb
    out_dir: str | None = None  # the run folder (null: a default path from the config)
    overwrite: bool = False  # replace what the project wrote in out_dir by another config's run
    progress: bool = True  # tqdm progress bars
    # torch.compile SMODICE's and the DOI phases' losses (forward and backward; c(s) and BC stay
    # eager): the same updates up to float rounding, after a warm-up that compiles each one
    compile: bool = False

    def errors(self) -> list[str]:
        errors = []
        if self.logger not in LOGGERS:
            errors.append(f"logger must be wandb | csv | none, got {self.logger!r}")
        if self.num_threads is not None and self.num_threads < 1:
            errors.append(f"num_threads must be null or an integer >= 1, got {self.num_threads!r}")
        errors += _positive_ints(self, ("seed",), 0)
        errors += _folder_errors("out_dir", self.out_dir)
        return errors


def _folder_errors(key: str, value: str | None) -> list[str]:
    """A folder key that names an existing file (not a folder) is refused as such."""
    if value is not None and os.path.exists(value) and not os.path.isdir(value):
        return [f"{key} must be a folder, but {value!r} is a file; choose another {key}"]
    return []


@dataclass
class DataConfig:
    """Stage 0: the datasets D_E and D_O and the expert projection Π_E."""

    data_dir: str | None = None  # null: outputs/data/solo12-<preset.data_preset>-s<data_seed>
    data_seed: int = 0  # seed of the collection (and of the expert-ratio stage)
    # what the expert classifier c(s) reads: [observation key, indices | null] pairs, body-frame
    # (v_x, v_y, ω_z), standardised with the expert data's statistics
    expert_features: list[Any] = field(
        default_factory=lambda: [["base_linvel", [0, 1]], ["base_angvel", [2]]]
    )
    # where D_O has terminated transitions (falls, the maze's goal), SMODICE and DOI run on it
    # with absorbing states: each termination enters s_abs, which loops on itself, and V, c(s)
    # and q(z|s) read its flag (doi_torchrl.data.add_absorbing_states); false: terminations
    # bootstrap to value 0 (the KL dual then has no exact minimiser)
    absorbing_states: bool = True

    def errors(self) -> list[str]:
        errors = _positive_ints(self, ("data_seed",), 0)
        errors += _folder_errors("data_dir", self.data_dir)
        errors += _feature_errors("expert_features", self.expert_features)
        return errors


def _feature_errors(key: str, spec: Any) -> list[str]:
    ok = len(spec) > 0 and all(
        isinstance(pair, list | tuple)
        and len(pair) == 2
        and isinstance(pair[0], str)
        and (
            pair[1] is None or all(isinstance(i, int) and not isinstance(i, bool) for i in pair[1])
        )
        for pair in spec
    )
    if not ok:
        return [
            f"{key} must be a non-empty list of [observation key, indices | null], got {spec!r}"
        ]
    return _index_errors(key, [i for pair in spec for i in pair[1] or ()])


def _index_errors(key: str, indices: Any) -> list[str]:
    """Feature indices count from 0 (a negative one would silently read from the end)."""
    negative = [i for i in indices if isinstance(i, int) and i < 0]
    if negative:
        return [f"{key}: feature indices must be >= 0, got {negative}"]
    return []


@dataclass
class ExpertRatioConfig:
    """Stages 1-2: the state discriminator c(s) and SMODICE's expert ratios log η_Ẽ."""

    gamma: float = 0.99  # discount γ of SMODICE's and DOI's duals and of the successor features

    def errors(self) -> list[str]:
        if not 0.0 < self.gamma < 1.0:  # SMODICELoss accepts (0, 1)
            return [f"gamma must lie in (0, 1), got {self.gamma!r}"]
        return []


@dataclass
class DOIConfig:
    """Stage 3: DOI, the alternating phases over V_z, q(z|s) and μ_z."""

    # KL budget ε of every skill to the expert occupancy. Any number: a value given as 2 stays 2,
    # so default run folders (eps2-...) and Hydra's multirun folders keep their names
    epsilon: Any = 1.0
    num_skills: int = 3  # |Z|
    # α, weight of the diversity reward (1 and 3 stay symmetric on SOLO12); any number, like ε
    diversity_scale: Any = 10.0
    info_gain_coef: float = 0.0  # DISDAIN bonus weight (needs ensemble_size > 1)
    ensemble_size: int = 1  # skill-discriminator ensemble members
    fixed_multiplier: float | None = None  # fix σ(μ_z) in [0, 1] (1.0: SMODICE†); null: learn
    # what the skill discriminator q(z|s) reads: the state minus the expert projection (base
    # height, vertical velocity, roll/pitch rates, gravity direction, joint positions),
    # standardised with D_O's statistics
    skill_features: list[Any] = field(
        default_factory=lambda: [
            ["base_height", None],
            ["base_linvel", [2]],
            ["base_angvel", [0, 1]],
            ["gravity", None],
            ["joint_pos", None],
        ]
    )

    def errors(self) -> list[str]:
        errors = _non_negative_numbers(self, ("epsilon", "diversity_scale", "info_gain_coef"))
        errors += _positive_ints(self, ("num_skills", "ensemble_size"), 1)
        fm = self.fixed_multiplier
        if fm is not None and not 0.0 <= fm <= 1.0:  # NaN fails too
            errors.append(f"fixed_multiplier must be null or in [0, 1], got {fm!r}")
        errors += _feature_errors("skill_features", self.skill_features)
        return errors


@dataclass
class ExtractionConfig:
    """Stage 4: skill policies π(a|s, z), one network per skill, by weighted BC on the fixed η_z
    (rows drawn ∝ η_z^τ over D_O)."""

    # dropout on the policy's hidden units while BC fits it, none when it acts: without it skills
    # with the same weights walk up to 10 cm apart (docs/RESULTS.md, "Policy extraction")
    dropout: float = 0.3
    temperature: float = 1.0  # η_z^τ; τ < 1 lowers variance, biased towards D_O (1: unbiased)

    def __post_init__(self) -> None:
        errors = []
        if not (_is_number(self.dropout) and 0 <= self.dropout < 1):
            errors.append(f"extraction.dropout must lie in [0, 1), got {self.dropout!r}")
        if not 0.0 < self.temperature <= 1.0:
            errors.append(f"extraction.temperature must lie in (0, 1], got {self.temperature!r}")
        _refuse(errors)


@dataclass
class PhaseSteps:
    """Gradient steps of each DOI phase per iteration (``preset.steps_per_phase.*``)."""

    value: int = MISSING  # V_z
    discriminator: int = MISSING  # q(z|s)
    multiplier: int = MISSING  # μ_z


@dataclass
class PresetConfig:
    """Sizes of every stage: ``preset=tiny | quick | paper`` (``preset/<name>.yaml``), overridable
    as ``preset.<key>=``."""

    name: str = MISSING  # the preset's name (in metrics.json and the default out_dir)
    # data
    data_preset: str = MISSING  # collection size of doi_torchrl.collect.PRESETS
    # networks and optimisation, shared by the expert ratios, DOI and the extraction
    batch_size: int = MISSING  # transitions per gradient step
    hidden: list[int] = MISSING  # widths of V_E, V_z and π
    disc_hidden: list[int] = MISSING  # widths of c(s) and q(z|s)
    lr: float = MISSING  # Adam learning rate of c(s), V_E, V_z and π
    # expert ratios
    state_disc_steps: int = MISSING  # gradient steps of c(s)
    smodice_steps: int = MISSING  # gradient steps of V_E
    # DOI
    doi_iterations: int = MISSING  # alternating iterations
    steps_per_phase: PhaseSteps = field(default_factory=PhaseSteps)
    skill_disc_lr: float = MISSING  # Adam learning rate of q(z|s)
    multiplier_lr: float = MISSING  # Adam learning rate of μ_z
    checkpoint_every: int = MISSING  # DOI iterations between checkpoints
    # extraction
    bc_steps: int = MISSING  # weighted-BC gradient steps per fit
    # evaluation
    eval_rollouts: int = MISSING  # rollouts per skill (and of the scripted expert)
    eval_steps: int = MISSING  # steps per rollout
    video_steps: int = MISSING  # steps of each skill's video (0: no videos)

    def __post_init__(self) -> None:
        if self.name == MISSING:  # the schema's placeholder, before a preset is merged in
            return
        ones = ("batch_size", "doi_iterations", "eval_rollouts", "eval_steps", "checkpoint_every")
        errors = _positive_ints(self, ones, 1, "preset.")
        zeros = ("state_disc_steps", "smodice_steps", "bc_steps", "video_steps")
        errors += _positive_ints(self, zeros, 0, "preset.")
        phases = ("value", "discriminator", "multiplier")
        errors += _positive_ints(self.steps_per_phase, phases, 0, "preset.steps_per_phase.")
        for key in ("lr", "skill_disc_lr", "multiplier_lr"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                errors.append(f"preset.{key} must be a finite number > 0, got {value!r}")
        for key in ("hidden", "disc_hidden"):
            if not all(w >= 1 for w in getattr(self, key)):
                errors.append(f"preset.{key} must list widths >= 1, got {getattr(self, key)!r}")
        _refuse(errors)


# ----------------------------------------------------------------------------- recipes
@dataclass
class TaskConfig:
    """The task ``recipes/doi.py`` runs (``task=solo12 | minari | pointmaze | locomotion``,
    ``task.<key>=``): ``solo12`` reads the top-level ``data_dir``, ``data_seed``,
    ``expert_features`` and ``skill_features``, ``minari`` the keys below, ``pointmaze``
    ``data_seed`` and ``preset.data_preset``, ``locomotion`` those two, ``env`` and
    ``expert_policy``."""

    name: str = "solo12"  # which task (doi_torchrl.tasks.TASKS)
    offline: str | None = None  # minari: id of D_O in the local Minari store (transitions)
    expert: str | None = None  # minari: id of the expert dataset (only its states are used)
    # minari: Π read by c(s) and by q(z|s): indices into the flat observation ([0, 1]), key
    # names of a dict observation (["achieved_goal"]), or [key, indices | null] pairs
    # (null: the whole flat observation)
    expert_features: list[Any] | None = None
    skill_features: list[Any] | None = None
    # minari: indices into the flat observation the policy reads (null: all of it)
    policy_observation: list[int] | None = None
    success_key: str = "success"  # minari: the env's info entry that says the episode succeeded
    # minari: the Gymnasium env id to evaluate in (null: the env D_O's Minari metadata records;
    # data written without an env spec record none); locomotion: the env (Hopper-v5, ...)
    env: str | None = None
    # locomotion: the expert file (recipes/train_expert.py's expert.pt) that collects the
    # datasets when they are not in the store yet (null: the one shipped for task.env)
    expert_policy: str | None = None

    def errors(self) -> list[str]:  # (the name: doi_torchrl.tasks.task_class)
        errors = []
        if self.name == "minari":
            for key in ("offline", "expert"):
                if not getattr(self, key):
                    errors.append(
                        f"task.{key} must name a dataset of the local Minari store "
                        f"(task.{key}=<namespace/name-v0>), got {getattr(self, key)!r}"
                    )
        for key in ("expert_features", "skill_features"):
            spec = getattr(self, key)
            if spec is not None and len(spec) == 0:
                errors.append(f"task.{key} must be null or a non-empty list")
            elif spec is not None:  # indices, key names or [key, indices | null] pairs
                pairs = [x[1] or () for x in spec if isinstance(x, list | tuple) and len(x) == 2]
                flat = [x for x in spec if isinstance(x, int)] + [i for p in pairs for i in p]
                errors += _index_errors(f"task.{key}", flat)
        if self.policy_observation is not None and any(i < 0 for i in self.policy_observation):
            errors.append(
                f"task.policy_observation must list indices >= 0, got {self.policy_observation!r}"
            )
        return errors


#: What ``recipes/doi.py`` runs: DOI's skills, or the SMODICE baseline (one policy on η_Ẽ).
METHODS = ("doi", "smodice")


@dataclass
class DOIRecipeConfig(RunConfig, DataConfig, ExpertRatioConfig, DOIConfig):
    """``recipes/doi.py``: every stage of DOI (``method=doi``), or the SMODICE baseline
    (``method=smodice``: one policy by weighted BC on η_Ẽ, no DOI stage), on the task ``task``."""

    # doi | smodice (the method/ config group; smodice sets num_skills=1 and skips stage 3)
    method: str = "doi"
    preset: PresetConfig = field(default_factory=PresetConfig)
    # stage 4, the skill policies' weighted BC on η_z (on η_Ẽ for SMODICE)
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    # stage 5, the evaluation in the task's env, and its plots and videos (false: train and write
    # the offline metrics only, for data without an env; rerun with true to evaluate the run)
    evaluate: bool = True

    def __post_init__(self) -> None:
        _refuse(self.errors())

    def errors(self) -> list[str]:
        errors = RunConfig.errors(self) + DataConfig.errors(self) + ExpertRatioConfig.errors(self)
        errors += DOIConfig.errors(self) + self.task.errors()
        if self.method not in METHODS:
            errors.append(f"method must be doi | smodice, got {self.method!r}")
        if self.method == "smodice" and self.num_skills != 1:
            errors.append(
                f"method=smodice fits one policy: num_skills must be 1, got {self.num_skills}"
            )
        if self.preset.batch_size < self.num_skills:  # each skill's BC rows are B // |Z|
            errors.append(
                f"preset.batch_size ({self.preset.batch_size}) must be >= num_skills "
                f"({self.num_skills}): policy extraction draws batch_size // num_skills rows "
                "per skill"
            )
        return errors


# ------------------------------------------------------------------------ experts (SAC)
@dataclass
class SACConfig:
    """``recipes/train_expert.py``'s soft actor-critic (TorchRL's ``SACLoss``, two critics, a
    learnt temperature): what is collected, how often it is updated, the networks. A preset of
    ``recipes/config/train_expert/preset/`` sets them all."""

    name: str = "full"  # the preset's name (in metrics.json and the default out_dir)
    total_frames: int = 300_000  # env steps collected in all
    init_random_frames: int = 10_000  # the first env steps act uniformly at random, no update
    frames_per_batch: int = 1_000  # env steps collected between two rounds of updates
    utd_ratio: float = 1.0  # updates per collected env step
    batch_size: int = 256  # transitions per update
    buffer_size: int = 1_000_000  # replay buffer capacity in transitions (the oldest go first)
    hidden: list[int] = field(default_factory=lambda: [256, 256])  # actor's and critics' widths
    lr: float = 3.0e-4  # Adam's, for the actor, the critics and the temperature
    gamma: float = 0.99  # discount of the critics' targets
    target_update: float = 0.995  # Polyak coefficient of the target critics (SoftUpdate's eps)
    eval_every: int = 10_000  # env steps between two evaluations (and one at the end)
    eval_episodes: int = 5  # deterministic episodes per evaluation
    checkpoint_every: int = 25_000  # env steps between two checkpoints (and one at the end)

    def errors(self) -> list[str]:
        counts = ("total_frames", "frames_per_batch", "batch_size", "buffer_size")
        counts += ("eval_every", "eval_episodes", "checkpoint_every")
        errors = _positive_ints(self, counts, 1, "sac.")
        errors += _positive_ints(self, ("init_random_frames",), 0, "sac.")
        if not (_is_number(self.utd_ratio) and self.utd_ratio > 0):
            errors.append(f"sac.utd_ratio must be a number > 0, got {self.utd_ratio!r}")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            errors.append(f"sac.hidden must list widths >= 1, got {list(self.hidden)!r}")
        for name, low, high in (("lr", 0, 1), ("gamma", 0, 1), ("target_update", 0, 1)):
            value = getattr(self, name)
            if not (_is_number(value) and low < value < high):
                errors.append(f"sac.{name} must lie in ({low}, {high}), got {value!r}")
        if self.total_frames % self.frames_per_batch:
            errors.append(
                f"sac.total_frames ({self.total_frames}) must be a multiple of "
                f"sac.frames_per_batch ({self.frames_per_batch})"
            )
        return errors


@dataclass
class ExpertRecipeConfig(RunConfig):
    """``recipes/train_expert.py``: a state-based expert for a locomotion env, trained by SAC."""

    env: str = "Hopper-v5"  # a Gymnasium locomotion env of doi_torchrl.envs.locomotion
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        _refuse(self.errors())

    def errors(self) -> list[str]:
        return RunConfig.errors(self) + self.sac.errors()  # env: checked by the recipe's env table


#: Carry a multirun's folder name and its swept keys (comma-separated) from the sweeper, which
#: computes them first, to its jobs (same process, or launcher workers inheriting the environment).
SWEEP_NAME_ENV = "DOI_TORCHRL_SWEEP_NAME"
SWEEP_KEYS_ENV = "DOI_TORCHRL_SWEEP_KEYS"
_NAME_MAX = 96


def _parsed(overrides: Any) -> list:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides([str(o) for o in overrides or ()])
    return [o for o in parsed if o.key_or_group not in NON_RESULT_KEYS]


def _name(parsed: list) -> str:
    name = re.sub(r"[/\\\s]+", "_", "-".join(sorted(o.input_line for o in parsed))) or "default"
    if len(name) > _NAME_MAX:
        digest = hashlib.sha256(name.encode()).hexdigest()[:12]
        name = f"{name[: _NAME_MAX - 13]}-{digest}"
    return name


def _note_sweep(parsed: list) -> str:
    name = os.environ[SWEEP_NAME_ENV] = _name(parsed)
    os.environ[SWEEP_KEYS_ENV] = ",".join(o.key_or_group for o in parsed if o.is_sweep_override())
    return name


def sweep_name(overrides: Any) -> str:
    """A multirun's folder name from its overrides (``hydra.overrides.task``): those of result
    keys (not :data:`NON_RESULT_KEYS`) sorted and joined by ``-``, ``/`` replaced
    (``epsilon=0,1-preset=tiny-seed=0,1``); ``default`` without any; past 96 characters the first
    ones and a hash. The first name computed in a process is kept in :data:`SWEEP_NAME_ENV` (the
    swept keys in :data:`SWEEP_KEYS_ENV`) and returned from then on (Hydra resolves it again in
    each job, with the job's own overrides)."""
    return os.environ.get(SWEEP_NAME_ENV) or _note_sweep(_parsed(overrides))


def note_multirun(argv: list[str]) -> None:
    """Before Hydra starts (a recipe's ``__main__``): for a multirun (``-m``), set
    :data:`SWEEP_NAME_ENV` and :data:`SWEEP_KEYS_ENV` from the command line's overrides, so every
    folder is named from the sweep's overrides even when ``hydra.sweep.dir`` is given, in launcher
    workers too (Ray's get them from :func:`ray_runtime_env`)."""
    if not any(a in ("-m", "--multirun") for a in argv):
        return
    skip = ("-", "hydra.", "hydra/", "+hydra")
    _note_sweep(_parsed([a for a in argv if "=" in a and not a.startswith(skip)]))
    # Ray's workers are started by its raylets, not from this process: ray.init calls this hook
    os.environ.setdefault("RAY_RUNTIME_ENV_HOOK", f"{__name__}.ray_runtime_env")


def ray_runtime_env(runtime_env: dict | None) -> dict:
    """``runtime_env`` (of ``ray.init``) with :data:`SWEEP_NAME_ENV` and :data:`SWEEP_KEYS_ENV`
    added to its ``env_vars`` (those already set are kept): the ``RAY_RUNTIME_ENV_HOOK`` of
    :func:`note_multirun`, so jobs on a Ray cluster name their folders as in this process."""
    runtime_env = dict(runtime_env or {})
    env_vars = dict(runtime_env.get("env_vars") or {})
    for key in (SWEEP_NAME_ENV, SWEEP_KEYS_ENV):
        if key in os.environ:
            env_vars.setdefault(key, os.environ[key])
    runtime_env["env_vars"] = env_vars
    return runtime_env


def job_dirname(overrides: Any) -> str:
    """A multirun job's folder name from its own overrides: the swept keys' values
    (``epsilon=0-seed=1``) where :data:`SWEEP_KEYS_ENV` names them, else every result key's
    override, formed as in :func:`sweep_name`."""
    swept = os.environ.get(SWEEP_KEYS_ENV)
    parsed = _parsed(overrides)
    if swept:
        parsed = [o for o in parsed if o.key_or_group in swept.split(",")]
    return _name(parsed)


# OmegaConf 2.4 names it register_resolver (with replace=); 2.1-2.3, which Hydra 1.3 installs,
# register_new_resolver (their register_resolver is an older API without replace=)
_register = (
    OmegaConf.register_resolver
    if "replace" in inspect.signature(OmegaConf.register_resolver).parameters
    else OmegaConf.register_new_resolver
)
_register("doi_sweep_name", sweep_name, replace=True)
_register("doi_job_dirname", job_dirname, replace=True)

_store = ConfigStore.instance()
_store.store(name="doi_schema", node=DOIRecipeConfig)
_store.store(name="train_expert_schema", node=ExpertRecipeConfig)


def validate_config(cfg: Any, schema: type | None = None) -> Any:
    """The typed config of ``cfg`` (a Hydra ``DictConfig``, or a plain dict such as a run's
    ``config.json`` with its ``schema``); a value out of range raises :class:`ConfigError`."""
    if isinstance(cfg, DictConfig) and schema is None:
        return OmegaConf.to_object(cfg)
    if schema is None:
        raise TypeError("validate_config: pass the schema of a plain mapping")
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), cfg))
