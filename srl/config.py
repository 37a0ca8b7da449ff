"""Dataclass schemas for every Hydra config group; a typo or a wrong type fails at start."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import MISSING, DictConfig

SEED_LIMIT = 2**31  # Gymnasium takes seeds below 2**32; the eval env and the tasks add offsets to the run's seed


def check_value(ok: bool, key: str, value: Any, want: str) -> None:
    """Refuse a config value: 'config value key=value is invalid: it must be <want>.' unless ok."""
    if not ok:
        raise ValueError(f"config value {key}={value!r} is invalid: it must be {want}.")


# The reward modes each suite's envs read; the others (dmc, gym) have dense rewards only (DMC's sparse tasks are tasks).
REWARD_MODES = {"gridworld": ("sparse", "varibad"), "metaworld": ("dense", "sparse"), "adroit": ("dense", "sparse")}


@dataclass
class TaskConfig:
    """One task of a suite, named `suite/task`, with the suite's settings (SPEC §5)."""

    name: str = MISSING
    # easy | medium | hard: the DrQ-v2 group whose schedule the preset holds (DMC, gym); empty where the suite sets
    # its own schedule (Meta-World, Adroit, gridworld)
    difficulty: str = ""
    action_repeat: int = 2
    frame_stack: int = 3
    image_size: int = 84
    episode_frames: int = 1000  # simulator steps per episode (agent steps × action_repeat)
    discount: float = 0.99
    camera: str = ""  # suite default when empty
    reward_mode: str = "dense"  # dense | sparse | varibad: REWARD_MODES lists each suite's
    num_train_frames: int = 3_100_000
    stddev_init: float = 1.0
    stddev_final: float = 0.1
    stddev_duration: int = 500_000  # agent steps of the linear σ decay

    def __post_init__(self) -> None:
        check_value("/" in self.name, "task.name", self.name, "of the form suite/task, e.g. dmc/walker_run")
        check_value(self.difficulty in ("", "easy", "medium", "hard"), "task.difficulty", self.difficulty,
                    "one of easy, medium, hard, or empty")
        for key in ("action_repeat", "frame_stack", "episode_frames", "num_train_frames", "stddev_duration"):
            check_value(getattr(self, key) > 0, f"task.{key}", getattr(self, key), "a positive integer")
        check_value(self.action_repeat <= self.episode_frames, "task.action_repeat", self.action_repeat,
               f"at most task.episode_frames ({self.episode_frames}), so that an episode has a step")
        check_value(self.image_size >= 15, "task.image_size", self.image_size,
               "at least 15 (the encoder's four 3×3 convolutions need it)")
        check_value(0.0 < self.discount <= 1.0, "task.discount", self.discount, "in (0, 1]")
        check_value(not self.camera or self.suite != "gridworld", "task.camera", self.camera,
                    "empty on gridworld (numpy draws it from above: there is no camera to choose)")
        modes = REWARD_MODES.get(self.suite, ("dense",))
        check_value(self.reward_mode in modes, "task.reward_mode", self.reward_mode,
               f"{' or '.join(modes)} on {self.suite} (the modes its envs read)")
        check_value(self.stddev_init >= 0.0, "task.stddev_init", self.stddev_init, "zero or positive")
        check_value(self.stddev_init >= self.stddev_final >= 0.0, "task.stddev_final", self.stddev_final,
                    f"in [0, task.stddev_init] ([0, {self.stddev_init}])")

    @property
    def suite(self) -> str:
        return self.name.split("/", 1)[0]

    @property
    def episode_steps(self) -> int:
        """Agent steps of a whole episode; its last repeat runs the frames left, so it rounds up."""
        return -(-self.episode_frames // self.action_repeat)


@dataclass
class RenderConfig:
    backend: str = "auto"  # auto (EGL, then OSMesa) | egl | osmesa
    fast: bool = False  # no shadows, reflections or MSAA: ~9x the frames/s on CPU, changes the observations

    def __post_init__(self) -> None:
        check_value(self.backend in ("auto", "egl", "osmesa"), "render.backend", self.backend, "auto, egl or osmesa")


@dataclass
class AgentConfig:
    """DrQ-v2 (SPEC §1); `agent=drm` extends it."""

    name: str = "drqv2"
    lr: float = 1e-4
    feature_dim: int = 50
    hidden_dim: int = 1024
    critic_target_tau: float = 0.01
    stddev_clip: float = 0.3
    nstep: int = 3
    batch_size: int = 256
    update_every_steps: int = 2
    num_expl_steps: int = 2000
    num_seed_frames: int = 4000

    def __post_init__(self) -> None:
        check_value(self.lr > 0, "agent.lr", self.lr, "positive")
        for key in ("feature_dim", "hidden_dim", "nstep", "batch_size", "update_every_steps"):
            check_value(getattr(self, key) > 0, f"agent.{key}", getattr(self, key), "a positive integer")
        for key in ("num_expl_steps", "num_seed_frames"):
            check_value(getattr(self, key) >= 0, f"agent.{key}", getattr(self, key), "zero or positive")
        check_value(0.0 < self.critic_target_tau <= 1.0, "agent.critic_target_tau", self.critic_target_tau, "in (0, 1]")
        check_value(self.stddev_clip > 0, "agent.stddev_clip", self.stddev_clip, "positive")


@dataclass
class DrMConfig(AgentConfig):
    """DrM (Xu et al. 2024) on the DrQ-v2 backbone (SPEC §4); `agent=drm`."""

    name: str = "drm"
    dormant_threshold: float = 0.025  # a unit is dormant if its mean |activation| <= this × its layer's mean
    dormant_every: int = 10  # updates between dormant-ratio measurements; σ and λ use the latest one
    target_dormant_ratio: float = 0.2  # β̂: awaken threshold and centre of the σ and λ sigmoids
    dormant_temp: float = 10.0  # σ = dormant_stddev_max · sigmoid(dormant_temp · (β − β̂))
    dormant_stddev_max: float = 1.0
    awaken_stddev_duration: int = 500_000  # agent steps of the linear σ decay that starts at the awaken step
    perturb_every: int = 100_000  # agent steps between perturbations
    perturb_rate: float = 2.0  # α = clip(1 − perturb_rate · β, min_perturb_factor, max_perturb_factor)
    min_perturb_factor: float = 0.2
    max_perturb_factor: float = 0.9
    lambda_mode: str = "dormant"  # dormant: λ = target_lambda · sigmoid(−lambda_temp · (β − β̂)) | constant
    target_lambda: float = 0.6
    lambda_temp: float = 50.0
    expectile: float = 0.9  # τ of the expectile regression of V(s) toward the online min Q(s, a_buffer)

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("dormant_threshold", "target_dormant_ratio", "expectile"):
            check_value(0.0 < getattr(self, key) < 1.0, f"agent.{key}", getattr(self, key), "in (0, 1)")
        for key in ("dormant_every", "perturb_every", "awaken_stddev_duration"):
            check_value(getattr(self, key) > 0, f"agent.{key}", getattr(self, key), "a positive integer")
        for key in ("dormant_temp", "dormant_stddev_max", "lambda_temp"):
            check_value(getattr(self, key) > 0, f"agent.{key}", getattr(self, key), "positive")
        check_value(self.perturb_rate >= 0, "agent.perturb_rate", self.perturb_rate, "zero or positive")
        check_value(0.0 <= self.min_perturb_factor <= self.max_perturb_factor <= 1.0,
               "agent.min_perturb_factor/max_perturb_factor", (self.min_perturb_factor, self.max_perturb_factor),
               "ordered min <= max, both in [0, 1]")
        check_value(self.lambda_mode in ("dormant", "constant"), "agent.lambda_mode", self.lambda_mode,
               "dormant or constant")
        check_value(0.0 <= self.target_lambda <= 1.0, "agent.target_lambda", self.target_lambda, "in [0, 1]")


@dataclass
class ReplayConfig:
    capacity: int = 200_000  # transitions (SRL paper); DrQ-v2 uses 1e6
    prefetch: int = 2  # batches prepared ahead by the background thread
    save: bool = True  # append completed episodes to <run_dir>/replay

    def __post_init__(self) -> None:
        check_value(self.capacity > 0, "replay.capacity", self.capacity, "a positive integer")
        check_value(self.prefetch > 0, "replay.prefetch", self.prefetch, "a positive integer")


@dataclass
class DynamicsConfig:
    """Latent transition model shared by the bisimulation losses (SPEC §2)."""

    hidden_dim: int = 512
    ensemble: int = 1  # 5 for the ensemble variant: one member sampled per call
    sigma_min: float = 1e-4
    sigma_max: float = 10.0
    lr: float = 1e-4
    batch_fraction: float = 0.25  # share of the batch whose next observation is encoded to train it

    def __post_init__(self) -> None:
        check_value(self.hidden_dim > 0 and self.ensemble > 0, "dynamics.hidden_dim/ensemble",
               (self.hidden_dim, self.ensemble), "positive integers")
        check_value(0 < self.sigma_min < self.sigma_max, "dynamics.sigma_min", self.sigma_min, "in (0, sigma_max)")
        check_value(self.lr > 0, "dynamics.lr", self.lr, "positive")
        check_value(0 < self.batch_fraction <= 1, "dynamics.batch_fraction", self.batch_fraction, "in (0, 1]")


@dataclass
class MetaConfig:
    """Meta-episodes (SPEC §6): N rollouts of the task's horizon on one task of the family `task.name`."""

    rollouts: int = 0  # N; 0 = single-task training (belief and imagine need N > 0)
    batch: int = 16  # meta-episodes per update whose prefixes give the beliefs (and the ELBO batch)
    window: int = 0  # transitions of a meta-episode encoded per update; 0 = all of it
    burn_in: int = 0  # of a window that starts mid-meta-episode: steps that only warm the belief up
    eval_tasks: int = 0  # tasks per split at each evaluation (evenly spaced over the pool); 0 = all
    oracle: bool = False  # collect on train ∪ test tasks: the papers' oracle reference, a ceiling for OOD tests
    # Belief agents: n-step targets run on across rollouts, whose ends are resets inside the meta-episode
    # (VariBAD's BA-MDP, so early rollouts are credited with what they reveal); false: each rollout is an episode.
    bamdp: bool = True

    def __post_init__(self) -> None:
        for key in ("rollouts", "window", "burn_in", "eval_tasks"):
            check_value(getattr(self, key) >= 0, f"meta.{key}", getattr(self, key), "zero or positive")
        check_value(self.batch > 0, "meta.batch", self.batch, "a positive integer")
        check_value(self.window == 0 or self.burn_in < self.window, "meta.burn_in", self.burn_in,
               f"smaller than meta.window ({self.window})")


@dataclass
class WandbConfig:
    mode: str = "disabled"  # disabled | offline | online
    project: str = "srl"
    entity: Optional[str] = None
    group: Optional[str] = None

    def __post_init__(self) -> None:
        check_value(self.mode in ("disabled", "offline", "online"), "wandb.mode", self.mode,
               "disabled, offline or online")


@dataclass
class TrainConfig:
    agent: Any = MISSING
    aux: Any = MISSING
    task: Any = MISSING
    belief: Any = MISSING
    imagine: Any = MISSING
    seed: int = 1
    device: str = "auto"  # auto = cuda when available, else cpu
    precision: str = "fp32"  # fp32 | bf16 (autocast for convs and matmuls)
    eval_policy: str = "mean"  # mean | sample: evaluations act with the policy mean or draw at the step's σ
    compile: bool = False  # torch.compile the actor's and critics' MLPs (the encoder's convs stay eager)
    num_train_frames: Optional[int] = None  # None = the task's schedule
    eval_every_frames: int = 10_000
    num_eval_episodes: int = 10  # 0: no evaluation (and no eval.csv, so srl.compare cannot score the run)
    checkpoint_every_frames: int = 10_000
    log_every_updates: int = 100
    save_video: bool = True
    resume: Optional[str] = None  # a run directory to continue
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    meta: MetaConfig = field(default_factory=MetaConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    wandb: WandbConfig = field(default_factory=WandbConfig)

    def __post_init__(self) -> None:
        check_value(self.device == "auto" or self.device.split(":")[0] in ("cpu", "cuda"), "device", self.device,
               "auto, cpu or cuda[:N]")
        check_value(self.precision in ("fp32", "bf16"), "precision", self.precision, "fp32 or bf16")
        check_value(self.eval_policy in ("mean", "sample"), "eval_policy", self.eval_policy, "mean or sample")
        # DrM's dormant-ratio forward hooks come and go every few updates: each would recompile the networks.
        check_value(not self.compile or getattr(self.agent, "name", "") != "drm", "compile", self.compile,
               "false with agent=drm (its dormant-ratio hooks would recompile the networks)")
        check_value(0 <= self.seed < SEED_LIMIT, "seed", self.seed, f"in [0, {SEED_LIMIT})")
        for key in ("eval_every_frames", "checkpoint_every_frames", "log_every_updates"):
            check_value(getattr(self, key) > 0, key, getattr(self, key), "a positive integer")
        check_value(self.num_eval_episodes >= 0, "num_eval_episodes", self.num_eval_episodes, "zero or positive")
        check_value(self.num_train_frames is None or self.num_train_frames > 0, "num_train_frames",
               self.num_train_frames, "a positive integer")
        batch = getattr(self.agent, "batch_size", 0)
        check_value(self.replay.capacity >= batch, "replay.capacity", self.replay.capacity,
               f"at least agent.batch_size ({batch})")
        nstep = getattr(self.agent, "nstep", 1)
        check_value(self.meta.window == 0 or self.meta.window >= self.meta.burn_in + nstep, "meta.window",
               self.meta.window, f"0 or at least meta.burn_in + agent.nstep ({self.meta.burn_in + nstep})")
        # Two: a whole meta-episode stays stored while the next one is collected (sample_meta draws whole ones).
        meta_steps = 2 * self.meta.rollouts * self.task.episode_steps
        check_value(self.replay.capacity >= meta_steps, "replay.capacity", self.replay.capacity,
               f"at least two meta-episodes (2 × meta.rollouts × the task's {self.task.episode_steps} steps = "
               f"{meta_steps})")
        check_value(self.replay.capacity >= self.task.episode_steps, "replay.capacity", self.replay.capacity,
                    f"at least one episode (the task's {self.task.episode_steps} steps): the ring stores whole "
                    f"episodes")
        check_value(not self.meta.oracle or self.meta.rollouts > 0, "meta.oracle", self.meta.oracle,
               "false unless meta-episodes are on (meta.rollouts=N)")
        for group in ("belief", "imagine"):
            name = getattr(getattr(self, group), "name", "none")
            check_value(name == "none" or self.meta.rollouts > 0, group, name,
                   "none unless meta-episodes are on: add meta.rollouts=N (e.g. 4) with a task family such as "
                   "task=gridworld/7")

    @property
    def is_meta(self) -> bool:
        return self.meta.rollouts > 0

    @property
    def frames(self) -> int:
        return self.num_train_frames or self.task.num_train_frames

    @property
    def checkpoint_every_steps(self) -> int:
        # At least one step: an interval shorter than action_repeat frames would be 0 steps.
        return max(self.checkpoint_every_frames // self.task.action_repeat, 1)


AGENT_SCHEMAS: dict[str, type] = {"drqv2": AgentConfig, "drm": DrMConfig}
# Config keys that runs of one method may differ in without changing what they learn (prefixes end in "."): the
# seed, and what only records or paces the run.
BOOKKEEPING = ("seed", "resume", "device", "render.backend", "save_video", "checkpoint_every_frames",
               "log_every_updates", "wandb.", "replay.save", "replay.prefetch")
# What `resume=` may change: where the run goes on (EGL and OSMesa render the same pixels), how long.
RESUME_OVERRIDES = ("device", "render.backend", "num_train_frames")


def register_configs(extra_tasks: tuple[str, ...] = ()) -> None:
    """Store every schema and task preset in Hydra's ConfigStore (task presets come from cfgs/suites/)."""
    from hydra.core.config_store import ConfigStore

    from srl import belief, losses
    from srl.envs.registry import agent_preset, task_names, task_preset

    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    # Each group entry's schema is `schema/<group>/<name>`, the first default of cfgs/<group>/<name>.yaml. Apart
    # from the group, so that no schema is an option of it (`aux=dbc_schema` would run its defaults, name and all).
    schemas = {"agent": {name: (schema, None) for name, schema in AGENT_SCHEMAS.items()}, "aux": losses.REGISTRY,
               "belief": belief.REGISTRY, "imagine": belief.IMAGINERS}
    for group, registry in schemas.items():
        for name, (schema, _) in registry.items():
            cs.store(group=f"schema/{group}", name=name, node=schema)
    for name in dict.fromkeys([*task_names(meta=True), *extra_tasks]):
        suite, task = name.split("/", 1)
        node, agent = TaskConfig(**task_preset(name)), agent_preset(name)
        if agent:  # the task also sets agent defaults; agent.* on the command line still wins (applied last)
            cs.store(group=f"task/{suite}", name=task, node={"task": node, "agent": agent}, package="_global_")
        else:
            cs.store(group=f"task/{suite}", name=task, node=node)


def group_config(cfg: Any, registry: dict[str, tuple[type, Any]], group: str) -> tuple[Any, Any]:
    """cfg (a dataclass, DictConfig or dict) as its validated schema, and what `registry` builds for cfg.name."""
    from dataclasses import is_dataclass

    from omegaconf import OmegaConf

    name = cfg["name"] if isinstance(cfg, dict) else cfg.name
    if name not in registry:
        raise ValueError(f"unknown {group} {name!r}: expected one of {', '.join(registry)}.")
    schema, built = registry[name]
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, schema):
        # Building the dataclass runs __post_init__, which structured DictConfigs skip.
        cfg = schema(**(vars(cfg) if is_dataclass(cfg) else cfg))
    return cfg, built


def config_from_yaml(text: str) -> TrainConfig:
    """Rebuild a validated TrainConfig from the resolved YAML a run directory or checkpoint carries."""
    from omegaconf import OmegaConf

    return OmegaConf.to_object(typed_config(text))


def config_diff(old: str, new: str, labels: tuple[str, str], ignore: tuple[str, ...] = ()) -> list[str]:
    """'key: old (label) vs new (label)' for every dotted key whose value differs between two config YAMLs, the
    `ignore` keys (and those under an entry ending in ".") aside; both typed, so a key an older srl lacks counts at
    its default."""
    from omegaconf import OmegaConf

    a, b = (_flatten(OmegaConf.to_container(typed_config(text))) for text in (old, new))
    prefixes = tuple(k for k in ignore if k.endswith("."))
    return [f"{k}: {a.get(k)!r} ({labels[0]}) vs {b.get(k)!r} ({labels[1]})"
            for k in sorted(set(a) | set(b)) if k not in ignore and not k.startswith(prefixes) and a.get(k) != b.get(k)]


def _flatten(tree: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _drqv2_schedule(task: str) -> bool:
    """Whether the task's suite takes DrQ-v2's difficulty schedules (DMC, gym), so that task.difficulty names one."""
    from srl.envs.registry import SUITES, suite_config

    suite = task.partition("/")[0]
    return suite not in SUITES or "difficulty" in suite_config(suite)


def typed_config(text: str) -> DictConfig:
    """The YAML merged into its schemas (a DictConfig): keys it lacks, e.g. from an older srl, get their defaults."""
    import yaml
    from omegaconf import OmegaConf
    from omegaconf.errors import ConfigKeyError

    from srl import belief, losses

    try:
        raw = OmegaConf.create(text)
    except yaml.YAMLError as e:
        raise ValueError(f"the config is not valid YAML ({' '.join(str(e).split())}): fix the file or start a new "
                         f"run directory") from e
    if not isinstance(raw, DictConfig):
        raise ValueError("the config is not a YAML mapping of settings: fix the file or start a new run directory")

    def registered(group: str, registry: dict, default: str | None = None) -> Any:
        name = raw.get(group, {}).get("name", default)  # None when absent: reported below with the choices
        if name not in registry:
            raise ValueError(f"the config's {group}.name={name!r} is unknown: {group} is one of "
                             f"{', '.join(registry)}.")
        return registry[name]

    agent_schema = registered("agent", AGENT_SCHEMAS)
    aux_schema = registered("aux", losses.REGISTRY)[0]
    # Runs from before meta-RL carry no belief/imagine groups: they are `none`.
    belief_schema = registered("belief", belief.REGISTRY, "none")[0]
    imagine_schema = registered("imagine", belief.IMAGINERS, "none")[0]
    # From the classes, not instances: building a TrainConfig would validate the schemas' defaults together.
    typed = OmegaConf.structured(TrainConfig)
    for key, schema in (("agent", agent_schema), ("aux", aux_schema), ("task", TaskConfig), ("belief", belief_schema),
                        ("imagine", imagine_schema)):
        typed[key] = OmegaConf.structured(schema)
    if "embed_dim" in raw.get("belief", {}) and "embed_dim" not in belief_schema.__dataclass_fields__:
        del raw.belief["embed_dim"]  # runs from before it moved to the recurrent heads' schema carry it
    if "meta" in raw and "bamdp" not in raw.meta:  # runs from before meta.bamdp trained rollouts as episodes
        typed.meta.bamdp = False
    if raw.get("task", {}).get("difficulty") and not _drqv2_schedule(str(raw.task.get("name", ""))):
        del raw.task["difficulty"]  # runs from before it was emptied name `easy`, which chose no schedule there
    try:
        return OmegaConf.merge(typed, raw)
    except ConfigKeyError as e:  # a hand-edited key: OmegaConf's message has no close match
        from srl.overrides import _did_you_mean

        parent, _, name = e.full_key.rpartition(".")
        keys = list(OmegaConf.select(typed, parent) if parent else typed)
        raise ValueError(f"{e.full_key} is not a key of {parent or 'the training config'}. "
                         f"{_did_you_mean(name, keys, f'{parent}.' if parent else '')}Drop or correct it where it is "
                         f"set (a +key on the command line, a hand edit of config.yaml); a checkpoint of a newer srl "
                         f"needs that version.") from e


@dataclass
class EvalConfig:
    checkpoint: str = MISSING
    episodes: int = 10
    video: bool = False
    task: Optional[str] = None
    device: str = "auto"
    backend: str = "auto"  # auto | egl | osmesa, not the run's render.backend: both render the same pixels
    seed: int = 0  # the env and the policy's draws
    meta_tasks: int = 0  # meta-RL checkpoints: tasks per split (0 = every task)
    meta_repeats: int = 1  # meta-RL checkpoints: meta-episodes per task (more than 1 matters with policy=sample)
    policy: str = "mean"  # mean | sample: act with the policy mean or draw at the checkpoint step's σ
    out: Optional[str] = None  # where the JSON summary goes; None = eval.json beside the checkpoint
    viz: bool = False  # also write <run>/viz/: closest latent pairs, saliency, latent PCA (srl/visualize.py)
    viz_episodes: int = 2  # policy-mean episodes whose states the visuals use
    viz_pairs: int = 4  # closest pairs shown
    viz_min_gap: Optional[int] = None  # steps between paired states; None = half an episode (paper: 250 of 500)
    viz_saliency: int = 6  # states (evenly spaced over the rollouts) with a saliency map

    def __post_init__(self) -> None:
        check_value(self.device == "auto" or self.device.split(":")[0] in ("cpu", "cuda"), "device", self.device,
               "auto, cpu or cuda[:N]")
        check_value(self.backend in ("auto", "egl", "osmesa"), "backend", self.backend, "auto, egl or osmesa")
        check_value(self.episodes > 0, "episodes", self.episodes, "a positive integer")
        check_value(0 <= self.seed < SEED_LIMIT, "seed", self.seed, f"in [0, {SEED_LIMIT})")
        check_value(self.meta_tasks >= 0, "meta_tasks", self.meta_tasks, "zero or positive")
        check_value(self.meta_repeats > 0, "meta_repeats", self.meta_repeats, "a positive integer")
        check_value(self.policy in ("mean", "sample"), "policy", self.policy, "mean or sample")
        for key in ("viz_episodes", "viz_pairs", "viz_saliency"):
            check_value(getattr(self, key) > 0, key, getattr(self, key), "a positive integer")
        check_value(self.viz_min_gap is None or self.viz_min_gap > 0, "viz_min_gap", self.viz_min_gap,
               "a positive integer or null")


def register_eval_config() -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="eval_schema", node=EvalConfig)
