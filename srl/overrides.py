"""Checks of train.py's and eval.py's command-line overrides that run before Hydra composes them: a mistyped key or
group option is named with its close matches (Hydra's own error suggests adding a key with `+`)."""
from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path
from typing import NoReturn

from hydra._internal.utils import get_args_parser
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException, OverrideParseException
from omegaconf import DictConfig, OmegaConf

from srl import belief, losses
from srl.cli import fail
from srl.config import AGENT_SCHEMAS, EvalConfig, TaskConfig, TrainConfig

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs"


def _option_schemas() -> dict[str, dict[str, type]]:
    """The schema of every option of the groups that have options: agent, aux, belief, imagine."""
    return {"agent": AGENT_SCHEMAS, "aux": {k: v[0] for k, v in losses.REGISTRY.items()},
            "belief": {k: v[0] for k, v in belief.REGISTRY.items()},
            "imagine": {k: v[0] for k, v in belief.IMAGINERS.items()}}


def _chosen(overrides: list[Override], groups: list[str]) -> dict[str, list[str]]:
    """Each group's chosen options: cfgs/train.yaml's default, or those the command line names (all of a sweep)."""
    chosen = {k: [str(v)] for entry in OmegaConf.load(CFG_DIR / "train.yaml").defaults
              if isinstance(entry, DictConfig) for k, v in entry.items() if k in groups}
    for o in overrides:
        if o.key_or_group in groups:  # additions and deletions are not among check_keys' overrides
            try:
                values = o.sweep_string_iterator() if o.is_sweep_override() else [o.value()]
                chosen[o.key_or_group] = ["null" if v is None else str(v) for v in values]
            except HydraException:  # glob(): Hydra expands it, so this group's keys go unchecked
                chosen[o.key_or_group] = []
    return chosen


def _did_you_mean(name: str, names: list[str], prefix: str) -> str:
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.6)
    return f"Did you mean {' or '.join(prefix + c for c in close)}? " if close else ""


def _refuse_option(group: str, name: str, names: list[str]) -> NoReturn:
    fail(f"{group}={name} is not an option of {group}. {_did_you_mean(name, names, f'{group}=')}Its options: "
         f"{', '.join(names)}.")


def _refuse(key: str, prefix: str, name: str, where: str, names: list[str]) -> NoReturn:
    fail(f"{key} is not a key of {where}. {_did_you_mean(name, names, prefix)}Its keys: {', '.join(sorted(names))}.")


def _overrides(args: list[str], additions: bool = False) -> list[Override]:
    """The command line's overrides that srl checks: not hydra.* or a package's, nor +, ++ or ~ unless `additions`;
    [] for shell completion or a syntax error (Hydra's to report)."""
    # Hydra's own parser, so that its flags' values (`-sc install=bash`) are not read as overrides.
    parsed = get_args_parser().parse_known_args(args)[0]
    if parsed.shell_completion:
        return []
    try:
        overrides = OverridesParser.create().parse_overrides(parsed.overrides)
    except OverrideParseException:
        return []
    return [o for o in overrides if not (o.key_or_group.startswith("hydra") or o.package is not None or
                                         (not additions and (o.is_add() or o.is_delete() or o.is_force_add())))]


def check_keys(args: list[str]) -> None:
    """Refuse (exit 2) a group option that does not exist, or a key that the chosen option's schema lacks, naming the
    close matches. A sweep's key passes if any of its options has it; wrong types are left to Hydra."""
    overrides = _overrides(args)
    options = _option_schemas()
    chosen = _chosen(overrides, list(options))
    for group, names in chosen.items():
        for name in names:
            if name not in options[group]:
                _refuse_option(group, name, sorted(options[group]))
    top = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for o in overrides:
        key = o.key_or_group
        if key == "task.difficulty":  # the schedule was read from the suite yaml when the task preset was made
            fail("task.difficulty names the DrQ-v2 group whose schedule the task's preset holds; setting it changes "
                 "no schedule. Set num_train_frames=... and task.stddev_init/stddev_final/stddev_duration=... instead.")
        head, _, rest = key.partition(".")
        if head not in top:
            _refuse(key, "", head, "the training config", list(top))
        if not rest:
            continue
        if head in options:
            schemas, where = [options[head].get(name) for name in chosen[head]], f"{head}={','.join(chosen[head])}"
        elif head == "task":
            schemas, where = [TaskConfig], "task"
        elif dataclasses.is_dataclass(top[head].default_factory):  # replay, dynamics, meta, render, wandb
            schemas, where = [top[head].default_factory], head
        else:
            fail(f"{key}: {head} is a value, not a group of keys; set it with {head}=...")
        fields = [{f.name for f in dataclasses.fields(s)} for s in schemas if s is not None]
        name = rest.partition(".")[0]
        if fields and all(name not in names for names in fields):
            _refuse(key, f"{head}.", name, where, sorted(set().union(*fields)))


def check_eval_keys(args: list[str]) -> None:
    """eval.py: refuse (exit 2) a key EvalConfig lacks, added (+key) or not, naming the close matches, and a missing
    checkpoint=."""
    overrides = _overrides(args, additions=True)
    fields = sorted(f.name for f in dataclasses.fields(EvalConfig))
    for o in overrides:
        key = o.key_or_group
        if "." in key:
            fail(f"{key}: eval.py takes no config groups or nested keys; the agent, loss and belief come from the "
                 f"checkpoint. Its keys: {', '.join(fields)}.")
        if key not in fields:
            _refuse(key, "", key, "eval.py's config", fields)
    parsed = get_args_parser().parse_known_args(args)[0]
    if not (parsed.help or parsed.hydra_help or parsed.cfg or parsed.shell_completion or parsed.info) and \
            not any(o.key_or_group == "checkpoint" for o in overrides):
        fail("eval.py needs the checkpoint to evaluate: python eval.py checkpoint=<run_dir>/checkpoint.pt")
