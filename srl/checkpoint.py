"""Checkpoints hold plain data only (SPEC §7), loaded with weights_only=True, written atomically."""
from __future__ import annotations

import pickle
import random
import re
import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
import torch

from srl.atomic import atomic_write
from srl.config import config_diff

if TYPE_CHECKING:
    from srl.agent import DrQV2Agent

FORMAT_VERSION = 1
EARLIER = "Use an earlier checkpoint (checkpoint.prev.pt beside it, if there is one) or start a new run directory."


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, truncated, not plain data, or made for another setup."""


def save_checkpoint(path: Path, payload: dict) -> None:
    """The payload, with the format version, written atomically."""
    def write(f: BinaryIO) -> None:
        try:
            torch.save({"format_version": FORMAT_VERSION, **payload}, f)
        except RuntimeError as e:
            # A full disk's OSError is replaced by the zip writer's own error as it closes: raise what happened.
            if isinstance(e.__context__, OSError):
                raise e.__context__ from None
            raise

    atomic_write(path, write)


def load_checkpoint(path: Path) -> dict:
    """Load plain data; anything else (pickled objects, torn files) raises CheckpointError naming the file."""
    path = Path(path)
    if path.is_dir():
        inside = f": pass {path / 'checkpoint.pt'}" if (path / "checkpoint.pt").is_file() else ", not a file"
        raise CheckpointError(f"checkpoint {path} is a directory{inside}.")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist.")
    try:
        with warnings.catch_warnings():  # a pickle protocol torch does not expect: refused below all the same
            warnings.simplefilter("ignore", UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message is long, colours its advice and suggests weights_only=False; the refused global, if any,
        # is what names the problem.
        lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in str(e).splitlines()]
        refused = next((line for line in lines if "GLOBAL" in line), None)
        if refused is None:
            why = next((line for line in lines if line.startswith("Unsupported")), "not a pickle torch reads")
            raise CheckpointError(f"checkpoint {path} is corrupt, truncated or not a checkpoint ({why}). "
                                  f"{EARLIER}") from e
        raise CheckpointError(
            f"checkpoint {path} holds objects other than plain tensors and containers, so it was refused "
            f"(loading it could execute code). Only load checkpoints written by srl. Details: "
            f"{refused.split('. Please')[0]}") from e
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, KeyError, ValueError, IndexError) as e:
        # torch's own text can be a paragraph (the zip reader's advice) or empty (a file of one pickle opcode)
        first = str(e).strip().split(". ")[0].splitlines()
        why = "an empty file" if path.stat().st_size == 0 else type(e).__name__ + (f": {first[0]}" if first else "")
        raise CheckpointError(f"checkpoint {path} is corrupt, truncated or not a checkpoint ({why}). "
                              f"{EARLIER}") from e
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} is not an srl checkpoint of format {FORMAT_VERSION}.")
    return payload


def rng_state(device: torch.device) -> dict:
    """Python, numpy and torch CPU RNG states, and on a CUDA device its generator's, as tensors and lists (no pickled
    objects)."""
    py_version, py_state, py_gauss = random.getstate()
    _, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    # A GPU run draws its action noise and augmentation shifts from its device's generator. That one alone: the list
    # of every visible GPU's would be restored by position, onto another GPU (or none) after a move.
    cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    return {"python": [py_version, list(py_state), py_gauss],
            "numpy": {"keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                      "has_gauss": int(np_has_gauss), "gauss": float(np_gauss)},
            "torch": torch.get_rng_state(), "cuda": cuda}


def set_rng_state(state: dict, device: torch.device) -> None:
    """Restore rng_state(); a saved CUDA generator goes to `device`, the one the run goes on with, if it is CUDA."""
    py_version, py_state, py_gauss = state["python"]
    random.setstate((py_version, tuple(py_state), py_gauss))
    np_state = state["numpy"]
    np.random.set_state(("MT19937", np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["gauss"]))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")  # None (or [] from older versions) for CPU runs
    if isinstance(cuda, list):  # older versions saved every visible GPU's: take the one at this device's index
        index = device.index or 0
        cuda = cuda[index] if device.type == "cuda" and index < len(cuda) else None
    if cuda is not None and device.type == "cuda":
        torch.cuda.set_rng_state(cuda, device)


PAYLOAD_KEYS = ("agent", "step", "episode", "frame", "elapsed", "rng", "config", "obs_shape", "action_dim", "task")


def check_payload(payload: dict, path: Path) -> None:
    """Refuse a plain-data file that lacks what srl's checkpoints hold (before any key of it is read)."""
    missing = [key for key in PAYLOAD_KEYS if key not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}: it was not written by srl, or it is "
                              f"damaged. Use an earlier checkpoint or start a new run directory.")


def check_compatible(payload: dict, obs_shape: tuple[int, ...], action_dim: int, path: Path,
                     resuming: bool = False) -> None:
    """Refuse a checkpoint made for another observation or action shape, naming the mismatch and the fix."""
    saved_obs, saved_act = tuple(payload["obs_shape"]), int(payload["action_dim"])
    if saved_obs != tuple(obs_shape) or saved_act != action_dim:
        fix = (f"It was not made by this run (task={payload['task']}): restore this run's own checkpoint or start a "
               f"new run directory." if resuming else
               f"Evaluate it on the task it was trained on (task={payload['task']}).")
        raise CheckpointError(f"checkpoint {path} was made for observations {saved_obs} and {saved_act}-d actions, "
                              f"but this task has observations {tuple(obs_shape)} and {action_dim}-d actions. {fix}")


def config_changes(checkpoint_yaml: str, run_yaml: str, ignore: tuple[str, ...] = ("resume",)) -> list[str]:
    """'key: value (checkpoint) vs value (run)' for every setting that differs, the `ignore` keys aside; a key one of
    them lacks (written by an older srl) counts at its default."""
    return config_diff(checkpoint_yaml, run_yaml, ("checkpoint", "run"), ignore)


def load_agent_state(agent: DrQV2Agent, payload: dict, config_yaml: str, path: Path) -> None:
    """Load a checkpoint's weights; one of another architecture (e.g. another agent.hidden_dim) is refused by a
    CheckpointError naming the differing tensors, not torch's raw size-mismatch RuntimeError and a traceback."""
    state = payload["agent"]
    mine = {name: module.state_dict() for name, module in agent.modules().items()}
    theirs = state.get("modules", {})
    problems = [f"networks {sorted(theirs)} vs {sorted(mine)}"] if set(theirs) != set(mine) else []
    for name in sorted(set(theirs) & set(mine)):
        for key in sorted(set(theirs[name]) | set(mine[name])):
            a, b = theirs[name].get(key), mine[name].get(key)
            if a is None or b is None:
                problems.append(f"{name}.{key} {'missing from the checkpoint' if a is None else 'unexpected'}")
            elif tuple(a.shape) != tuple(b.shape):
                problems.append(f"{name}.{key} {tuple(a.shape)} vs {tuple(b.shape)}")
    if not problems:
        try:
            agent.load_state_dict(state)
            return
        except (RuntimeError, ValueError, KeyError) as e:  # e.g. optimizer state of another layout
            problems.append(str(e).strip().splitlines()[0])
    # The configs say why the shapes differ (e.g. agent.hidden_dim); the tensors say what differs.
    changed = config_changes(payload.get("config", "{}"), config_yaml)
    shown = "; ".join(problems[:6]) + (f"; and {len(problems) - 6} more" if len(problems) > 6 else "")
    raise CheckpointError(f"checkpoint {path} was made for another architecture: {shown} (checkpoint vs this "
                          f"run). Config differences: {'; '.join(changed) or 'none recorded'}. Resume it with the "
                          f"config it was trained with, or start a new run directory.")
