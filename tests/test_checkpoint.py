import errno
import io
import random
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from srl.checkpoint import CheckpointError, check_compatible, load_checkpoint, rng_state, save_checkpoint, set_rng_state


def test_round_trip_plain_data(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"weights": {"w": torch.ones(3)}, "step": 7, "config": "a: 1\n",
                           "rng": rng_state(torch.device("cpu"))})
    payload = load_checkpoint(path)
    assert payload["step"] == 7 and torch.equal(payload["weights"]["w"], torch.ones(3))
    assert not (tmp_path / ".ckpt.pt.tmp").exists()


def test_rng_states_restore_all_generators(tmp_path):
    random.seed(3), np.random.seed(3), torch.manual_seed(3)
    random.gauss(), np.random.randn()  # each leaves a cached second normal draw, which is state too
    path = tmp_path / "rng.pt"
    save_checkpoint(path, {"rng": rng_state(torch.device("cpu"))})
    expected = (random.random(), random.gauss(), np.random.rand(), np.random.randn(), torch.rand(1).item())
    random.seed(0), np.random.seed(0), torch.manual_seed(0)
    random.gauss(), np.random.randn()
    set_rng_state(load_checkpoint(path)["rng"], torch.device("cpu"))
    assert (random.random(), random.gauss(), np.random.rand(), np.random.randn(), torch.rand(1).item()) == expected



def test_a_cuda_generator_is_saved_from_the_runs_device_and_restored_onto_the_one_it_goes_on_with(monkeypatch):
    # Stand-ins for torch.cuda's per-device generator calls (no GPU here): what each was asked, and of which device.
    calls = []
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device: calls.append(("get", device)) or torch.ones(4))
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: calls.append(("set", state, device)))
    state = rng_state(torch.device("cuda", 1))
    assert calls == [("get", torch.device("cuda", 1))] and torch.equal(state["cuda"], torch.ones(4))
    calls.clear()
    set_rng_state(state, torch.device("cuda", 0))  # moved from GPU 1 to GPU 0: the state follows the run
    assert len(calls) == 1 and calls[0][2] == torch.device("cuda", 0) and torch.equal(calls[0][1], torch.ones(4))
    calls.clear()
    set_rng_state(state, torch.device("cpu"))  # a GPU run resumed on the CPU: its CUDA state has nowhere to go
    cpu_state = rng_state(torch.device("cpu"))
    assert calls == [] and cpu_state["cuda"] is None
    # Older versions saved one state per visible GPU: the one at the device's index, none past the list's end.
    old = {**cpu_state, "cuda": [torch.zeros(4), torch.full((4,), 2.0)]}
    set_rng_state(old, torch.device("cuda", 1))
    assert calls[0][2] == torch.device("cuda", 1) and torch.equal(calls[0][1], torch.full((4,), 2.0))
    calls.clear()
    set_rng_state(old, torch.device("cuda", 3))
    set_rng_state({**cpu_state, "cuda": []}, torch.device("cuda"))  # a CPU run's checkpoint of an older version
    assert calls == []

def test_truncated_checkpoint_is_refused(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"weights": torch.randn(1000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt, truncated or not a checkpoint"):
        load_checkpoint(path)


@pytest.mark.parametrize("text,why", [("hello\n", "KeyError: 101"), ("aux: srl\n", "IndexError: pop from empty list"),
                                      ("", "an empty file")])
def test_a_text_file_or_a_run_directory_is_named_as_such(tmp_path, text, why):
    # A config.yaml passed for the checkpoint: torch's legacy loader reads its first byte as a pickle opcode.
    (tmp_path / "notes.txt").write_text(text)
    with pytest.raises(CheckpointError, match=rf"not a checkpoint \({why}\)\. Use an earlier checkpoint"):
        load_checkpoint(tmp_path / "notes.txt")
    save_checkpoint(tmp_path / "checkpoint.pt", {"step": 1})
    with pytest.raises(CheckpointError, match=f"is a directory: pass {tmp_path / 'checkpoint.pt'}"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("key", ["agent", "step", "frame", "elapsed", "rng", "config", "obs_shape"])
def test_a_plain_data_file_lacking_what_a_resume_reads_is_named_not_a_key_error(tmp_path, key):
    from srl.checkpoint import check_payload

    # What Trainer.save writes and Trainer._resume or eval.py read without a default.
    payload = {"agent": {}, "step": 1, "episode": 1, "frame": 2, "elapsed": 0.5, "rng": rng_state(torch.device("cpu")),
               "config": "", "task": "gridworld/5", "obs_shape": [3, 8, 8], "action_dim": 2}
    check_payload(payload, tmp_path / "checkpoint.pt")
    del payload[key]
    with pytest.raises(CheckpointError, match=f"checkpoint.pt lacks {key}: it was not written by srl"):
        check_payload(payload, tmp_path / "checkpoint.pt")


def test_a_full_disk_raises_its_oserror_and_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"step": 1})

    class FillsUp(io.FileIO):  # a disk with 4 KB left
        def write(self, data):
            if self.tell() + len(data) > 4096:
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(data)

    # torch's zip writer replaces the OSError with its own RuntimeError as it closes; the OSError is what happened.
    monkeypatch.setattr("srl.atomic.open", FillsUp, raising=False)
    with pytest.raises(OSError, match="No space left on device"):
        save_checkpoint(path, {"step": 2, "weights": torch.zeros(10_000)})
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_random_bytes_are_corrupt_and_never_invite_an_unsafe_load(tmp_path):
    path = tmp_path / "noise.pt"
    path.write_bytes(np.random.default_rng(0).bytes(100_000))
    with pytest.raises(CheckpointError, match="corrupt, truncated or not a checkpoint") as error:
        load_checkpoint(path)
    assert "weights_only" not in str(error.value)


PAYLOAD = """
import os, sys, torch
class Evil:
    def __reduce__(self):
        return (os.system, ("touch " + sys.argv[2],))
torch.save({"format_version": 1, "agent": Evil()}, sys.argv[1])
"""


def test_pickled_object_is_refused_and_never_runs(tmp_path):
    ckpt, marker = tmp_path / "evil.pt", tmp_path / "pwned"
    subprocess.run([sys.executable, "-c", PAYLOAD, str(ckpt), str(marker)], check=True)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="objects other than plain tensors"):
        load_checkpoint(ckpt)
    assert not marker.exists()


def test_a_failed_video_or_plot_leaves_the_old_file_and_no_temporary(tmp_path):
    from matplotlib.figure import Figure

    from srl.atomic import atomic_write
    from srl.evaluate import write_video

    video, plot = tmp_path / "eval.mp4", tmp_path / "curves.png"
    frames = [np.zeros((3, 8, 8), np.uint8), np.full((3, 8, 8), 255, np.uint8)]
    write_video(video, frames)
    old = video.read_bytes()
    assert old and not list(tmp_path.glob(".*"))
    with pytest.raises(ValueError):  # the second frame's size differs from the first's: ffmpeg stops mid-file
        write_video(video, [frames[0], np.zeros((3, 16, 8), np.uint8)])
    assert video.read_bytes() == old and not list(tmp_path.glob(".*"))

    fig = Figure()
    fig.subplots().plot([0, 1])
    atomic_write(plot, lambda f: fig.savefig(f, format="png"))
    old = plot.read_bytes()

    def half_then_fail(f):
        f.write(old[:100])
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError):
        atomic_write(plot, half_then_fail)
    assert plot.read_bytes() == old and old.startswith(b"\x89PNG") and not list(tmp_path.glob(".*"))


@pytest.mark.parametrize("obs_shape,action_dim,names", [((9, 84, 84), 2, "has observations (9, 84, 84) and 2-d"),
                                                        ((3, 84, 84), 6, "has observations (3, 84, 84) and 6-d")])
def test_a_checkpoint_of_another_observation_or_action_shape_is_refused(obs_shape, action_dim, names):
    payload = {"obs_shape": [9, 84, 84], "action_dim": 6, "task": "dmc/walker_walk"}
    check_compatible(payload, (9, 84, 84), 6, Path("c.pt"))
    fix = r".*Evaluate it on the task it was trained on \(task=dmc/walker_walk\)"
    with pytest.raises(CheckpointError, match=re.escape(names) + ".*" + fix):
        check_compatible(payload, obs_shape, action_dim, Path("c.pt"))
