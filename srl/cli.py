"""What train.py and eval.py do: validate before writing anything, then train or evaluate; clear errors."""
from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

if TYPE_CHECKING:  # annotations only: at run time the functions that need them import these modules
    import gymnasium as gym

    from srl.agent import DrQV2Agent
    from srl.config import EvalConfig, TaskConfig, TrainConfig


class UserError(Exception):
    """A problem with the user's input: printed as one paragraph, exit code 2, nothing written."""


def _slug(text: str) -> str:
    return str(text).replace("/", "-")


def _digest(text: str) -> str:
    """6 hex digits naming a sweep job by its overrides: the same job gets the same folder in a grid extended later."""
    return hashlib.sha1(str(text).encode()).hexdigest()[:6]


def prepare_hydra(argv: list[str]) -> None:
    """Check task names on the command line (with close matches) and register every config before Hydra runs."""
    from srl.config import register_configs
    from srl.envs.registry import UnknownTaskError, canonical, task_names
    from srl.overrides import check_keys

    _check_resume(argv[1:])
    listed = set(task_names(meta=True))
    extra = []
    for name in _task_choices(argv[1:]):
        try:
            canonical(name)
        except UnknownTaskError as e:
            fail(str(e))
        if name not in listed:  # an alias or an unlisted Gymnasium id: give it a preset too
            extra.append(name)
    OmegaConf.register_new_resolver("run_dir", lambda resume, default: resume or default, replace=True)
    OmegaConf.register_new_resolver("slug", _slug, replace=True)
    OmegaConf.register_new_resolver("digest", _digest, replace=True)
    register_configs(tuple(extra))
    _share_config_store()
    check_keys(argv[1:])


def _share_config_store() -> None:
    """Let Hydra's per-lookup deep copies of its config repository share the ConfigStore singleton."""
    from hydra.core.config_store import ConfigStore

    # Hydra deep-copies the repository, and with it the store of ~200 preset nodes, for every group it lists: --help
    # lists ~130 (19.5 s). Composing never writes to the store, so one shared instance is the same config.
    ConfigStore.__deepcopy__ = lambda self, memo: self


def _check_resume(args: list[str]) -> None:
    """resume= names a run directory and continues it with its own config.yaml; only RESUME_OVERRIDES may change."""
    from srl.config import RESUME_OVERRIDES

    resume = [a.partition("=")[2] for a in args if a.partition("=")[0] == "resume"]
    if not resume or resume[0] in ("", "null"):
        return
    if Path(resume[0]).is_file():
        fail(f"resume={resume[0]} is a file: resume takes the run directory, resume={Path(resume[0]).parent}.")
    if any(a.partition("=")[0] == "hydra.run.dir" for a in args):
        fail(f"resume={resume[0]} continues the run in that directory: drop hydra.run.dir.")
    if any(a in ("--cfg", "-c") or a.startswith("--cfg=") for a in args):
        fail(f"resume={resume[0]} takes its config from {Path(resume[0]) / 'config.yaml'}, which --cfg would not "
             f"show (it prints what Hydra composes): read that file instead.")
    ignored = [a for a in args if a.startswith("~") or "=" in a and a.partition("=")[0] not in
               ("resume", *RESUME_OVERRIDES) and not a.startswith("hydra.")]
    if ignored:
        fail(f"resume={resume[0]} continues that run with its own config.yaml, so {' '.join(ignored)} would be "
             f"ignored. Drop them to resume (only {', '.join(k + '=' for k in RESUME_OVERRIDES)} may change), or "
             f"start a new run with them.")


def _with_resume_overrides(text: str, cfg: DictConfig) -> str:
    """The stored config YAML with the RESUME_OVERRIDES given beside resume= (unchanged text without any)."""
    from hydra.core.hydra_config import HydraConfig

    from srl.config import RESUME_OVERRIDES, typed_config

    if not HydraConfig.initialized():
        return text
    overridden = {o.partition("=")[0] for o in HydraConfig.get().overrides.task}
    given = [key for key in RESUME_OVERRIDES if key in overridden]
    if not given:
        return text
    stored = typed_config(text)  # parses it (a hand-edited file may not); config_from_yaml validates it later
    changes = {key: OmegaConf.select(cfg, key) for key in given
               if OmegaConf.select(stored, key) != OmegaConf.select(cfg, key)}
    if not changes:
        return text
    merged = OmegaConf.create(text)
    for key, value in changes.items():
        OmegaConf.update(merged, key, value)
    return OmegaConf.to_yaml(merged)


def _task_choices(args: list[str]) -> list[str]:
    """Task names in `task=...` overrides, sweeps included (a,b / choice(a,b) / range); glob() is left to Hydra."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import Glob

    task_args = [a for a in args if a.lstrip("+~").partition("=")[0] == "task" and "=" in a]
    names = []
    for override in OverridesParser.create().parse_overrides(task_args):
        value = override.value()
        if isinstance(value, Glob) or value is None:
            continue
        names += list(override.sweep_string_iterator()) if override.is_sweep_override() else [str(value)]
    return names


def fail(message: str, code: int = 2, prefix: str = "error: ") -> NoReturn:
    """Print `error: message` (one paragraph naming the problem and the fix) and exit with `code`; a stop the user
    asked for has no prefix."""
    print(f"{prefix}{message}", file=sys.stderr)
    raise SystemExit(code)


def resolve_run(cfg: DictConfig, run_dir: Path) -> tuple[TrainConfig, str]:
    """The validated config and its YAML: a new run's, or the stored one of the run being resumed."""
    from srl.config import RESUME_OVERRIDES, config_diff, config_from_yaml

    stored = run_dir / "config.yaml"
    composed = OmegaConf.to_yaml(cfg, resolve=True)
    if cfg.resume is not None and not stored.is_file():
        raise UserError(f"resume={cfg.resume}: no config.yaml there, so it is not an srl run directory.")
    text = stored.read_text() if stored.is_file() else composed
    try:
        if not stored.is_file():
            _check_chosen_names(cfg)
        elif cfg.resume is not None:
            text = _with_resume_overrides(text, cfg)
        else:
            changed = config_diff(text, composed, ("run", "now"), ignore=("resume",))
            if changed:
                raise UserError(f"{run_dir} already holds a run with a different config ({'; '.join(changed)}). "
                                f"Choose a new run directory, or resume it unchanged with resume={run_dir} (which "
                                f"may also set {', '.join(key + '=' for key in RESUME_OVERRIDES)}).")
        config = config_from_yaml(text)
        check_device(config.device)
        if config.is_meta:
            from srl.belief import make_learner
            from srl.tasks import make_family

            # Fail before anything runs: meta-RL needs a task family, and the imaginer must suit the head.
            make_family(config.task.name, config.seed)
            make_learner(config.belief, config.imagine, config.agent.feature_dim, 1, config.task.suite)
            if getattr(config.belief, "input", "latent") == "state":
                from srl.envs import STATE_SUITES

                if config.task.suite not in STATE_SUITES:
                    raise ValueError(f"belief.input=state: task {config.task.name} has no low-dimensional state "
                                     f"(suites with one: {', '.join(STATE_SUITES)}); use belief.input=latent")
        return config, text
    except (ValueError, OmegaConfBaseException) as e:
        source = f"{stored}: " if stored.is_file() else ""
        if stored.is_file() and text != (old := stored.read_text()):  # the fault may be in a value given with resume=
            source = f"{stored} with {_resume_changes(old, text)} from the command line: "
        raise UserError(source + str(e).strip()) from e


def _resume_changes(old: str, new: str) -> str:
    """`key=value, ...` of the RESUME_OVERRIDES whose values differ from the config YAML `old` to `new`."""
    from srl.config import RESUME_OVERRIDES

    was, now = OmegaConf.create(old), OmegaConf.create(new)
    return ", ".join(f"{key}={OmegaConf.select(now, key)}" for key in RESUME_OVERRIDES
                     if OmegaConf.select(was, key) != OmegaConf.select(now, key))


def _check_chosen_names(cfg: DictConfig) -> None:
    """Refuse `aux.name=dbc` (and the like): it renames the chosen option, whose other keys stay, instead of
    choosing another; only `aux=dbc` does that."""
    from hydra.core.hydra_config import HydraConfig

    from srl.envs.registry import canonical

    if not HydraConfig.initialized():
        return
    choices = dict(HydraConfig.get().runtime.choices)
    if choices.get("task"):
        choices["task"] = canonical(choices["task"])  # an alias (dmc/ball_in_cup_catch) names its task's preset
    for group in ("agent", "aux", "belief", "imagine", "task"):
        name = cfg[group].name
        if choices.get(group) not in (None, name):
            raise ValueError(f"{group}.name={name} renames {group}={choices[group]} (its other keys stay) but does not "
                             f"choose another {group}: use {group}={name}.")


def check_device(name: str) -> None:
    """Refuse, before anything runs, a device torch does not parse or a CUDA device this torch cannot use."""
    import torch

    if name == "auto":
        return
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device={name} is not a device torch knows: use auto, cpu, cuda or cuda:N.") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        why = "this torch is a CPU build" if torch.version.cuda is None else "no CUDA device is visible"
        raise ValueError(f"device={name}, but {why} (torch {torch.__version__}). Use device=auto or cpu, or install "
                         f"a CUDA build of torch on a machine with a GPU.")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"device={name}, but only {torch.cuda.device_count()} CUDA device(s) are visible: use "
                         f"cuda:0 to cuda:{torch.cuda.device_count() - 1}, or device=cuda.")


def _remove_empty(run_dir: Path) -> None:
    """Remove a refused new run's directory if it is empty, and the empty folders of Hydra's default runs/ tree
    above it (runs/<date>/), so that a refused config leaves nothing behind."""
    from hydra.core.hydra_config import HydraConfig

    if run_dir.is_symlink() or not run_dir.is_dir() or any(run_dir.iterdir()):
        return
    run_dir.rmdir()
    start = Path(HydraConfig.get().runtime.cwd) if HydraConfig.initialized() else Path.cwd()
    runs = start.absolute() / "runs"  # cfgs/train.yaml's hydra.run.dir and hydra.sweep.dir
    for parent in run_dir.absolute().parents:
        if not (parent == runs or runs in parent.parents) or parent.is_symlink() or any(parent.iterdir()):
            return
        parent.rmdir()


def _is_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def lock_run_dir(run_dir: Path) -> int:
    """Hold an exclusive lock on the run directory for this process: a second trainer there (a double launch, a
    requeue while the job still runs) would interleave its logs, replay and checkpoints with this one's."""
    import fcntl

    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UserError(f"another train.py is running in {run_dir} (it holds the directory's lock). Wait for it to "
                        f"end or stop it, then resume with resume={run_dir}.") from None
    except OSError:  # a filesystem without flock (some network mounts): the run goes on unguarded
        pass
    return fd


def train(cfg: DictConfig, run_dir: Path) -> None:
    """Train in run_dir (a new run, a rerun or a resume); every failure exits with one paragraph and the fix."""
    from srl.agent import NonFiniteError, emulated_bf16_warning, resolve_device
    from srl.atomic import atomic_write_text
    from srl.checkpoint import CheckpointError
    from srl.envs.registry import needs_gl
    from srl.envs.rendering import RenderBackendError, setup_gl
    from srl.signals import Stopped
    from srl.trainer import CHECKPOINT, PREVIOUS_CHECKPOINT, EnvironmentFault, Trainer  # mujoco: later, by the suites

    existed = (run_dir / "config.yaml").exists()
    trainer = lock = None
    try:
        config, text = resolve_run(cfg, run_dir)
        if slow := emulated_bf16_warning(config.precision, resolve_device(config.device)):
            print(f"warning: {slow}", file=sys.stderr)
        lock = lock_run_dir(run_dir)
        if needs_gl(config.task.suite):
            setup_gl(config.render.backend)
        if not existed:
            atomic_write_text(run_dir / "config.yaml", text)
        try:
            trainer = Trainer(config, run_dir, text, tag=f"[{run_dir.name}] " if _is_multirun() else "")
        except BaseException as e:
            if not existed:  # a rerun with the fix must not meet a config.yaml that nothing ran under
                (run_dir / "config.yaml").unlink(missing_ok=True)
            if isinstance(e, ValueError):  # settings the envs or networks refuse (e.g. a discrete action space)
                raise UserError(str(e).strip()) from e
            if isinstance(e, MemoryError):
                capacity = config.replay.capacity
                raise UserError(f"out of memory building the run ({e}). The replay holds replay.capacity="
                                f"{capacity} transitions of frames in memory: lower replay.capacity.") from e
            raise
        # Only once the checkpoint has loaded: a resume refused above leaves config.yaml as it was.
        if existed and text != (old := (run_dir / "config.yaml").read_text()):  # resume= with RESUME_OVERRIDES
            changed = _resume_changes(old, text)
            if trainer.frame > config.frames:
                trainer.close()
                raise UserError(f"num_train_frames={config.frames} is below the {trainer.frame} frames {run_dir} "
                                f"has trained, and resume= does not undo training. Resume with num_train_frames="
                                f"{trainer.frame} or more (or none), or evaluate an earlier checkpoint; config.yaml "
                                f"is unchanged.")
            atomic_write_text(run_dir / "config.yaml", text)
            print(f"note: {run_dir / 'config.yaml'} now records {changed}, given with resume=.", file=sys.stderr)
        trainer.train()
    except (UserError, CheckpointError, RenderBackendError) as e:
        if not existed:
            _remove_empty(run_dir)
        fail(str(e), code=2)
    except Stopped as e:
        fail(f"stopped by {e} at frame {trainer.frame}, after saving {run_dir / 'checkpoint.pt'} there (the "
             f"unfinished episode is dropped): continue with resume={run_dir}.", code=128 + e.signum, prefix="")
    except KeyboardInterrupt:
        done = f"at frame {trainer.frame}" if trainer is not None else "before training started"
        if not any((run_dir / name).exists() for name in (CHECKPOINT, PREVIOUS_CHECKPOINT)):
            again = f" (or resume={run_dir})" if (run_dir / "config.yaml").exists() else ""
            fail(f"interrupted {done}, before the first checkpoint: rerun the command{again} to start again.",
                 code=130, prefix="")
        fail(f"interrupted {done}. The last checkpoint in {run_dir} is intact: continue with resume={run_dir}.",
             code=130, prefix="")
    except (NonFiniteError, EnvironmentFault) as e:
        fail(str(e), code=1)
    except OSError as e:
        fail(f"could not write to {run_dir} ({e}). The run stopped; its last checkpoint "
             f"({run_dir / 'checkpoint.pt'}) was written atomically and is intact. Free space or fix the "
             f"directory, then resume with resume={run_dir}.", code=1)
    finally:
        if lock is not None:
            os.close(lock)


def other_task(trained: TaskConfig, name: str) -> TaskConfig:
    """eval.py task=name: its preset, with the task settings the run changed from its own task's preset (image size,
    reward mode, action repeat, ...) and the run's σ schedule kept, and named on stderr."""
    from dataclasses import asdict

    from srl.config import TaskConfig
    from srl.envs.registry import task_preset

    preset = task_preset(name)  # an unknown name fails here, with close matches and nothing added
    own, new = asdict(TaskConfig(**task_preset(trained.name))), asdict(TaskConfig(**preset))
    # σ is the agent's schedule, not the task's: policy=sample draws at the σ the run had at the checkpoint's step.
    schedule = ("stddev_init", "stddev_final", "stddev_duration")
    kept = {key: value for key, value in asdict(trained).items()
            if key != "name" and (own[key] != value or key in schedule and new[key] != value)}
    if kept:
        print(f"note: task={name} keeps the run's {', '.join(f'task.{k}={v}' for k, v in kept.items())}.",
              file=sys.stderr)
    try:
        return TaskConfig(**{**preset, **kept})
    except ValueError as e:
        raise ValueError(f"{e} (task={name} keeps the settings the run changed from {trained.name}'s preset; "
                         f"evaluate on a task that takes them)") from e


def evaluate(cfg: DictConfig) -> dict:
    """Run episodes from a checkpoint; print a JSON summary and write it to `out` (eval.json beside the checkpoint)."""
    import torch

    from srl.atomic import atomic_write_text
    from srl.checkpoint import CheckpointError, check_payload, load_checkpoint
    from srl.config import EvalConfig, config_from_yaml
    from srl.envs.registry import needs_gl
    from srl.envs.rendering import RenderBackendError, setup_gl

    try:
        cfg = OmegaConf.to_object(cfg)
    except (ValueError, OmegaConfBaseException) as e:
        fail(str(e).strip())
    path = Path(cfg.checkpoint)
    out = Path(cfg.out) if cfg.out is not None else path.parent / "eval.json"
    # Before any episode runs, so that no evaluation is lost to where its results go (a missing checkpoint's own
    # directory is load_checkpoint's to report).
    if out.is_dir() or (cfg.out is not None and not out.parent.is_dir()):
        fail(f"out={out} is a directory or in one that does not exist: pass out=<existing dir>/<name>.json.")
    if out.parent.is_dir() and not os.access(out.parent, os.W_OK):
        fail(f"{out.parent} is not writable, so the summary{' and video' if cfg.video else ''} could not be saved "
             f"there: pass out=<writable dir>/<name>.json.")
    try:
        payload = load_checkpoint(path)
        check_payload(payload, path)
        train_cfg = config_from_yaml(payload["config"])
        if cfg.task is not None and cfg.task != train_cfg.task.name:
            train_cfg.task = other_task(train_cfg.task, cfg.task)
        train_cfg.device, train_cfg.render.backend = cfg.device, cfg.backend  # where it runs now, same pixels
        applies = ("meta_tasks", "meta_repeats") if train_cfg.is_meta else ("episodes",)
        ignored = [f"{k}={getattr(cfg, k)}" for k in ("episodes", "meta_tasks", "meta_repeats")
                   if k not in applies and getattr(cfg, k) != getattr(EvalConfig, k)]
        if ignored:
            print(f"warning: {' '.join(ignored)} does not apply to a {'meta-RL' if train_cfg.is_meta else 'plain'} "
                  f"checkpoint and is ignored; {' and '.join(applies)} set how much is evaluated.", file=sys.stderr)
        if cfg.viz and train_cfg.is_meta:
            raise ValueError("viz=true draws a single-task agent's latents (closest pairs, saliency, PCA) and acts "
                             "without a belief, so it does not take a meta-RL checkpoint: drop viz=true (for a "
                             "meta-RL run, scripts/imaginary_reward_maps.py draws the decoder's reward maps).")
        check_device(cfg.device)
        if needs_gl(train_cfg.task.suite):
            setup_gl(train_cfg.render.backend, key="backend")  # eval.py's own key (the run's is not used)
        from srl.envs import make_env
        from srl.evaluate import run_episodes
        from srl.trainer import agent_from_checkpoint

        env = make_env(train_cfg.task, train_cfg.render, cfg.seed)
        torch.manual_seed(cfg.seed)  # the policy's draws (policy=sample) repeat as the env's do
        agent = agent_from_checkpoint(payload, train_cfg, env, path)
        video = out.with_suffix(".mp4") if cfg.video else None  # beside the summary: evaluations keep their own
        if train_cfg.is_meta:
            summary = evaluate_meta(env, agent, train_cfg, cfg, payload["step"], video)
        else:
            summary = run_episodes(env, agent, cfg.episodes, payload["step"], video, cfg.policy == "sample")
        if cfg.viz:
            from srl.visualize import visualize

            task = train_cfg.task
            visualize(env, agent, path.parent / "viz", payload["step"], task.discount, cfg.viz_episodes,
                      cfg.viz_pairs, cfg.viz_min_gap or max(task.episode_steps // 2, 1), cfg.viz_saliency,
                      {"checkpoint": str(path), "task": task.name, "frame": payload["frame"]})
            summary["viz"] = str(path.parent / "viz")
        env.close()
    except (CheckpointError, ValueError, RenderBackendError) as e:
        fail(str(e))
    except OSError as e:  # e.g. the disk filled while the video was written
        fail(f"evaluation stopped: {e}. Files written before it are intact; free space, or pass "
             f"out=<dir with space>/<name>.json.", code=1)
    summary = {"checkpoint": str(path), "task": train_cfg.task.name, "frame": payload["frame"], "policy": cfg.policy,
               "seed": cfg.seed, **summary}
    text = json.dumps(summary, indent=2)
    print(text)
    try:
        atomic_write_text(out, text + "\n")
    except OSError as e:
        fail(f"could not write the summary to {out} ({e}); it is printed above. Pass out=<file> to write it elsewhere.")
    return summary


def evaluate_meta(env: gym.Env, agent: DrQV2Agent, train_cfg: TrainConfig, cfg: EvalConfig, step: int,
                  video: Path | None) -> dict:
    """Meta-RL checkpoint: per split, the return/success of each rollout index and the tasks never solved."""
    from srl.evaluate import run_meta_splits
    from srl.tasks import make_family

    family = make_family(train_cfg.task.name, train_cfg.seed)
    return {"rollouts": train_cfg.meta.rollouts, "repeats": cfg.meta_repeats,
            **run_meta_splits(env, agent, family, train_cfg.meta.rollouts, cfg.meta_tasks, step, video,
                              cfg.policy == "sample", cfg.meta_repeats)}
