"""train.py and eval.py as a user runs them (subprocesses)."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from srl.belief import IMAGINERS
from srl.belief import REGISTRY as BELIEF_HEADS
from srl.config import AGENT_SCHEMAS
from srl.losses import REGISTRY as LOSSES

ROOT = Path(__file__).resolve().parents[1]
# A gridworld at 32x32 keeps every update cheap; the CLI paths are the same as for a full run.
TINY = ["task=gridworld/5", "task.image_size=32", "agent.batch_size=16", "agent.num_seed_frames=100",
        "agent.num_expl_steps=50", "num_eval_episodes=2", "replay.capacity=5000"]


def run(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("run") / "r"
    result = run("train.py", *TINY, "aux=srl", "num_train_frames=300", "eval_every_frames=150",
                 "checkpoint_every_frames=100", "log_every_updates=1", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    (run_dir.parent / "stdout.txt").write_text(result.stdout)
    return run_dir


def test_train_says_where_it_writes_and_how_to_evaluate_it(trained_run):
    lines = (trained_run.parent / "stdout.txt").read_text().splitlines()
    assert lines[0] == f"run {trained_run}: frame 0 of 300"
    assert lines[-1] == f"done: 300 frames in {trained_run}; evaluate it with python eval.py " \
                        f"checkpoint={trained_run / 'checkpoint.pt'}"


def test_train_writes_logs_checkpoint_video_and_replay(trained_run):
    for name in ("config.yaml", "train.csv", "eval.csv", "update.csv", "checkpoint.pt"):
        assert (trained_run / name).is_file(), name
    train_rows = rows(trained_run / "train.csv")
    assert [int(r["episode"]) for r in train_rows] == list(range(1, len(train_rows) + 1))
    assert 250 < int(train_rows[-1]["frame"]) <= 300  # the episode cut off at the frame budget is not logged
    eval_frames = [int(r["frame"]) for r in rows(trained_run / "eval.csv")]
    assert eval_frames[0] == 0 and eval_frames[-1] == 300 and len(eval_frames) >= 3
    update = rows(trained_run / "update.csv")
    assert {"critic_loss", "aux/loss", "latent/effective_rank", "latent/latent_dist_mean"} <= set(update[0])
    # aux=srl's smoke check (test_train_smoke_per_loss runs the other losses): every update logged, none skipped.
    assert all(r["aux_loss"] not in ("", "nan") for r in update) and float(update[-1]["skipped_updates"]) == 0
    assert list((trained_run / "videos").glob("*.mp4"))
    assert len(list((trained_run / "replay").glob("*.npz"))) == len(train_rows)
    assert list((trained_run / "tb").iterdir())


def test_eval_multirun_writes_each_summary_where_out_says_and_nothing_where_it_ran(trained_run, tmp_path):
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir(), tmp.mkdir()
    result = subprocess.run([sys.executable, str(ROOT / "eval.py"), "-m", f"checkpoint={trained_run / 'checkpoint.pt'}",
                             "policy=mean,sample", "episodes=1", f"out={tmp_path}/eval_${{policy}}.json"],
                            capture_output=True, text=True, timeout=300, cwd=work,
                            env={**os.environ, "TMPDIR": str(tmp)})
    assert result.returncode == 0, result.stderr[-3000:]
    assert [json.loads((tmp_path / f"eval_{p}.json").read_text())["policy"] for p in ("mean", "sample")] == \
        ["mean", "sample"]
    assert list(work.iterdir()) == []  # no multirun/ folder beside the user
    assert len(list(tmp.glob("srl-eval-multirun/*/multirun.yaml"))) == 1


def test_eval_prints_and_writes_summary(trained_run, tmp_path):
    result = run("eval.py", f"checkpoint={trained_run / 'checkpoint.pt'}", "episodes=3", "video=true",
                 "policy=sample")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(result.stdout[result.stdout.index("{"):])
    assert summary["episodes"] == 3 and summary["task"] == "gridworld/5" and summary["policy"] == "sample"
    assert {"episode_reward", "episode_reward_std", "episode_reward_min", "episode_reward_max",
            "episode_length", "success_rate"} <= set(summary)
    assert json.loads((trained_run / "eval.json").read_text()) == summary
    assert (trained_run / "eval.mp4").is_file()  # beside the summary
    # `seed` fixes the policy's draws as well as the env: the same command gives the same scores.
    assert summary["seed"] == 0
    again = run("eval.py", f"checkpoint={trained_run / 'checkpoint.pt'}", "episodes=3", "policy=sample",
                f"out={tmp_path / 'again.json'}")
    assert json.loads(again.stdout[again.stdout.index("{"):]) == summary
    assert json.loads((tmp_path / "again.json").read_text()) == summary
    once = run("eval.py", f"checkpoint={trained_run / 'checkpoint.pt'}", "episodes=1", "meta_repeats=3",
               f"out={tmp_path / 'again.json'}")
    assert "meta_repeats=3 does not apply to a plain checkpoint and is ignored" in once.stderr, once.stderr
    assert json.loads((tmp_path / "again.json").read_text())["episodes"] == 1
    assert json.loads((trained_run / "eval.json").read_text()) == summary  # out= leaves eval.json alone


def test_eval_on_another_task_keeps_the_task_settings_the_run_changed(trained_run, tmp_path):
    out = tmp_path / "g7.json"
    result = run("eval.py", f"checkpoint={trained_run / 'checkpoint.pt'}", "task=gridworld/7", "episodes=1",
                 f"out={out}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "task=gridworld/7 keeps the run's task.image_size=32." in result.stderr  # TINY's; 84 in the preset
    assert json.loads(out.read_text())["task"] == "gridworld/7"


def test_another_task_keeps_the_runs_sigma_schedule_and_an_unknown_one_gets_only_its_error(capsys):
    from dataclasses import replace

    from srl.cli import other_task
    from srl.config import TaskConfig
    from srl.envs.registry import UnknownTaskError, task_preset

    run_task = replace(TaskConfig(**task_preset("dmc/cheetah_run")), image_size=32)  # medium: σ over 500k steps
    walker = TaskConfig(**task_preset("dmc/walker_walk"))  # easy: σ over 100k steps
    assert walker.stddev_duration != run_task.stddev_duration
    task = other_task(run_task, "dmc/walker_walk")
    assert (task.stddev_init, task.stddev_final, task.stddev_duration) == \
        (run_task.stddev_init, run_task.stddev_final, run_task.stddev_duration)
    assert task.image_size == 32 and task.episode_frames == walker.episode_frames
    assert f"task.stddev_duration={run_task.stddev_duration}" in capsys.readouterr().err
    with pytest.raises(UnknownTaskError) as error:
        other_task(run_task, "dmc/walker_wakl")
    assert "keeps the settings" not in str(error.value) and "keeps" not in capsys.readouterr().err


def test_rerun_of_complete_run_changes_nothing(trained_run):
    before = (trained_run / "train.csv").read_text()
    result = run("train.py", f"resume={trained_run}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "already complete" in result.stdout + result.stderr
    assert (trained_run / "train.csv").read_text() == before


def train_until(run_dir: Path, ready, frames: int, checkpoint_every: int, eval_every: int) -> subprocess.Popen:
    """A train.py run in the background, returned once ready() holds (within 4 minutes), still running."""
    args = [*TINY, "aux=none", f"num_train_frames={frames}", f"eval_every_frames={eval_every}", "num_eval_episodes=1",
            f"checkpoint_every_frames={checkpoint_every}", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not ready() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert proc.poll() is None, proc.stderr.read()[-3000:]
    return proc


def test_sigterm_saves_a_checkpoint_at_the_current_step_then_resume_finishes(tmp_path):
    run_dir, log = tmp_path / "r", tmp_path / "r" / "train.csv"
    proc = train_until(run_dir, lambda: log.exists() and len(rows(log)) >= 4, frames=600,
                       checkpoint_every=100000, eval_every=100000)  # no periodic checkpoint before the signal
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "stopped by SIGTERM" in err and f"continue with resume={run_dir}" in err, err[-3000:]
    assert "error:" not in err  # a stop asked for is not a failure
    import torch

    saved = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    logged = rows(run_dir / "train.csv")
    assert 0 < int(logged[-1]["frame"]) <= saved["frame"] < 600 and saved["episode"] == len(logged)
    assert len(list((run_dir / "replay").glob("*.npz"))) == len(logged)

    result = run("train.py", f"resume={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"resumed from {run_dir / 'checkpoint.pt'} at frame {saved['frame']}" in result.stdout
    assert [int(r["frame"]) for r in rows(run_dir / "eval.csv")] == [0, 600]


def test_corrupt_checkpoint_is_refused_and_kept(trained_run, tmp_path):
    run_dir = tmp_path / "copy"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text((trained_run / "config.yaml").read_text())
    data = (trained_run / "checkpoint.pt").read_bytes()
    (run_dir / "checkpoint.pt").write_bytes(data[:1000])
    result = run("train.py", f"resume={run_dir}")
    assert result.returncode == 2
    assert "corrupt, truncated or not a checkpoint" in result.stderr and "Nothing was overwritten" in result.stderr
    assert (run_dir / "checkpoint.pt").read_bytes() == data[:1000]
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt", "config.yaml"]


@pytest.mark.parametrize("override, message", [
    ("agent.batch_sise=32", "agent.batch_sise"),
    ("agent.batch_size=abc", "agent.batch_size"),
    ("agent.batch_size=-4", "agent.batch_size=-4 is invalid"),
    ("aux.horizon=-1", "horizon"),
    ("aux.mu_c=0", "mu_c"),
    ("replay.capacity=8", "replay.capacity=8 is invalid"),
    ("task=dmc/walker_wakl", "Did you mean: dmc/walker_walk"),
    ("precision=fp8", "precision"),
    ("belief=gru_schema",
     f"belief=gru_schema is not an option of belief. Its options: {', '.join(sorted(BELIEF_HEADS))}."),
    ("aux.name=dbc", "use aux=dbc"),  # it renamed srl's config and failed on srl's keys
    ("seed=-1", "seed=-1 is invalid"),
    ("task.action_repeat=30", "task.action_repeat=30 is invalid: it must be at most task.episode_frames (20)"),
    ("device=cpu:x", "device=cpu:x is not a device torch knows"),
    ("task.reward_mode=shaped", "task.reward_mode"),
    ("task.image_size=7", "task.image_size=7 is invalid: it must be at least 15"),
    ("task=gym/CartPole-v1", "Discrete action space"),  # refused by the env, after validation: still clean
    *([("device=cuda", "this torch is a CPU build")] if not _cuda_available() else []),
])
def test_bad_input_fails_clearly_and_writes_nothing(tmp_path, override, message):
    run_dir = tmp_path / "existing"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("keep me")
    result = run("train.py", *TINY, override, f"hydra.run.dir={run_dir}", timeout=120)
    assert result.returncode != 0
    assert message in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert [p.name for p in run_dir.iterdir()] == ["notes.txt"]


def test_run_from_an_older_srl_resumes_in_place(trained_run, tmp_path):
    """A run whose config.yaml predates a new key (here `compile`) is the same run when the key is at its default,
    and one from before the gridworld's task.difficulty was emptied (it named `easy`, a schedule it never had)."""
    run_dir = tmp_path / "old"
    shutil.copytree(trained_run, run_dir)
    config = run_dir / "config.yaml"
    old = "".join(line for line in config.read_text().splitlines(True) if not line.startswith("compile:"))
    assert "  difficulty: ''\n" in old
    config.write_text(old.replace("  difficulty: ''\n", "  difficulty: easy\n"))
    result = run("train.py", *TINY, "aux=srl", "num_train_frames=300", "eval_every_frames=150",
                 "checkpoint_every_frames=100", "log_every_updates=1", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resumed from" in result.stdout + result.stderr
    changed = run("train.py", *TINY, "aux=srl", "num_train_frames=300", "eval_every_frames=150",
                  "checkpoint_every_frames=100", "compile=true", f"hydra.run.dir={run_dir}")
    assert changed.returncode == 2 and "compile: False (run) vs True (now)" in changed.stderr, changed.stderr


def test_bf16_where_this_cpu_emulates_it_is_warned_of_at_start(tmp_path):
    import torch

    from srl.agent import emulated_bf16_warning

    result = run("train.py", *TINY, "precision=bf16", "num_train_frames=20", "num_eval_episodes=0",
                 f"hydra.run.dir={tmp_path / 'r'}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert ("bf16 is emulated" in result.stderr) == (emulated_bf16_warning("bf16", torch.device("cpu")) is not None)


def test_help_says_which_groups_are_options():
    train = run("train.py", "aux=dbc", "--help").stdout
    assert f"aux: {', '.join(sorted(LOSSES))}" in train and "schema/* hold each option's dataclass schema" in train
    assert "\naux:\n  name: dbc\n" in train  # the chosen option's keys
    tasks = {line.partition(": ")[0]: line.partition(": ")[2].split(", ") for line in train.splitlines()
             if line.startswith("task/")}
    assert {"cheetah_vel", "reacher_goal", "walker_walk"} <= set(tasks["task/dmc"])  # meta-RL families too
    assert {"ml10", "ml1-reach", "reach"} <= set(tasks["task/metaworld"])
    evaluate = run("eval.py", "--help").stdout
    assert "checkpoint: ???" in evaluate and "aux:" not in evaluate and "takes no config groups" in evaluate


@pytest.mark.parametrize("group,registry", [("agent", {k: (v, None) for k, v in AGENT_SCHEMAS.items()}),
                                            ("aux", LOSSES), ("belief", BELIEF_HEADS), ("imagine", IMAGINERS)])
def test_each_option_yaml_holds_its_schemas_defaults(group, registry):
    """A yaml value that differs from its dataclass default makes the CLI and the Python API build different
    things (the CLI reads the yaml, make_aux/make_belief(name=...) the dataclass)."""
    import dataclasses

    from omegaconf import OmegaConf

    for name, (schema, _) in registry.items():
        option = OmegaConf.to_container(OmegaConf.load(ROOT / "cfgs" / group / f"{name}.yaml"))
        option.pop("defaults")
        defaults = {k: v for k, v in dataclasses.asdict(schema()).items() if k != "name"}
        assert option.pop("name", name) == name
        assert {k: defaults.get(k, "not a key") for k in option} == option, f"{group}={name}"


@pytest.mark.parametrize("args,message", [
    (["agent.lrr=1"], "agent.lrr is not a key of agent=drqv2. Did you mean agent.lr? Its keys: batch_size,"),
    (["agent=drm", "agent.expectle=0.8"], "agent.expectle is not a key of agent=drm. Did you mean agent.expectile?"),
    (["aux=srl,dbc", "aux.coeff=1"], "aux.coeff is not a key of aux=srl,dbc. Did you mean aux.coef?"),
    (["belief=gru", "belief.kl_weigth=1"], "Did you mean belief.kl_weight?"),
    (["replay.capacty=10"], "replay.capacty is not a key of replay. Did you mean replay.capacity?"),
    (["num_train_frame=10"], "num_train_frame is not a key of the training config. Did you mean num_train_frames?"),
    (["seed.x=1"], "seed is a value, not a group of keys"),
    (["task.difficulty=hard"], "setting it changes no schedule. Set num_train_frames=... and task.stddev_init/"),
    (["aux=srll"],
     f"aux=srll is not an option of aux. Did you mean aux=srl? Its options: {', '.join(sorted(LOSSES))}."),
    (["agent=drm,drqv3"], "agent=drqv3 is not an option of agent. Did you mean agent=drqv2?"),
])
def test_a_mistyped_key_names_the_option_and_close_matches(tmp_path, args, message):
    # Hydra alone says "Could not override …, to append use +key=…" (exit 1), and srl refuses the +key next.
    result = run("train.py", *TINY, *args, f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args,message", [
    (["checkpoint=x.pt", "episode=3"], "episode is not a key of eval.py's config. Did you mean episodes or"),
    (["checkpoint=x.pt", "+episode=3"], "episode is not a key of eval.py's config."),  # Hydra would add it, unused
    (["checkpoint=x.pt", "agent.lr=1"], "agent.lr: eval.py takes no config groups or nested keys"),
    (["episodes=3"], "eval.py needs the checkpoint to evaluate: python eval.py checkpoint=<run_dir>/checkpoint.pt"),
])
def test_eval_names_a_mistyped_key_and_a_missing_checkpoint(args, message):
    result = run("eval.py", *args)
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]


def test_a_refused_config_leaves_no_empty_run_folders_behind(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), *TINY, "agent.batch_size=-1"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and "agent.batch_size=-1 is invalid" in result.stderr, result.stderr[-2000:]
    assert list(tmp_path.iterdir()) == []  # not even Hydra's runs/<date>/
    (tmp_path / "runs" / "mine").mkdir(parents=True)
    outside = tmp_path / "elsewhere" / "r"
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), *TINY, "agent.batch_size=-1",
                             f"hydra.run.dir={outside}"], cwd=tmp_path / "runs" / "mine", capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 2 and "agent.batch_size=-1 is invalid" in result.stderr, result.stderr[-2000:]
    # The run's own empty folder goes wherever it is; other folders stay (runs/mine/ is no part of this run).
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == ["elsewhere", "runs", "runs/mine"]


def test_the_values_of_hydras_own_flags_are_not_read_as_keys():
    result = run("train.py", "-sc", "install=bash")  # shell completion: `install` is no config key
    assert result.returncode == 0 and "hydra_bash_completion" in result.stdout, result.stderr[-2000:]


def test_eval_device_is_validated():
    from srl.config import EvalConfig

    with pytest.raises(ValueError, match="device='tpu' is invalid: it must be auto, cpu or cuda"):
        EvalConfig(checkpoint="x", device="tpu")


def test_resume_takes_the_run_directory_and_no_other_overrides(trained_run):
    before = sorted(p.name for p in trained_run.iterdir())
    file = run("train.py", f"resume={trained_run / 'checkpoint.pt'}", timeout=120)
    assert file.returncode == 2 and f"resume takes the run directory, resume={trained_run}." in file.stderr
    extra = run("train.py", f"resume={trained_run}", "seed=3", "aux=dbc", "device=cpu", timeout=120)
    assert extra.returncode == 2 and "seed=3 aux=dbc would be ignored" in extra.stderr, extra.stderr
    elsewhere = run("train.py", f"resume={trained_run}", "hydra.run.dir=/tmp/elsewhere", timeout=120)
    assert elsewhere.returncode == 2 and "drop hydra.run.dir" in elsewhere.stderr
    config = (trained_run / "config.yaml").read_text()
    cut = run("train.py", f"resume={trained_run}", "num_train_frames=100", timeout=120)
    assert cut.returncode == 2 and "num_train_frames=100 is below the 300 frames" in cut.stderr, cut.stderr
    device = run("train.py", f"resume={trained_run}", "device=cpu:x", timeout=120)
    assert device.returncode == 2, device.stderr
    # The value given on the command line is at fault, not the file.
    assert f"{trained_run / 'config.yaml'} with device=cpu:x from the command line: device=cpu:x" in device.stderr
    assert "Traceback" not in file.stderr + extra.stderr + elsewhere.stderr + cut.stderr + device.stderr
    assert sorted(p.name for p in trained_run.iterdir()) == before
    assert (trained_run / "config.yaml").read_text() == config


@pytest.mark.parametrize("args, message", [
    (["~num_eval_episodes"], "so ~num_eval_episodes would be ignored"),  # a deletion has no "="
    (["--cfg", "job"], "which --cfg would not show"),  # Hydra would print its default composition, not the run's
])
def test_resume_refuses_what_it_would_ignore_or_misreport(tmp_path, capsys, args, message):
    from srl import cli

    with pytest.raises(SystemExit):
        cli._check_resume([f"resume={tmp_path}", *args])
    assert message in capsys.readouterr().err


def test_a_task_alias_chooses_its_task(tmp_path):
    # The alias picks dmc/cup_catch's preset, so no "task.name renames" refusal: the run gets as far as validation.
    result = run("train.py", "task=dmc/ball_in_cup_catch", "agent.batch_size=-4", f"hydra.run.dir={tmp_path / 'r'}")
    assert result.returncode == 2 and "agent.batch_size=-4 is invalid" in result.stderr, result.stderr[-2000:]


def test_a_second_trainer_in_a_run_directory_is_refused(trained_run, tmp_path):
    import fcntl

    run_dir = tmp_path / "r"
    shutil.copytree(trained_run, run_dir)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    fd = os.open(run_dir, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as the first trainer holds it
    try:
        result = run("train.py", f"resume={run_dir}", "num_train_frames=400", timeout=120)
    finally:
        os.close(fd)
    assert result.returncode == 2 and f"another train.py is running in {run_dir}" in result.stderr, result.stderr
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before


def test_a_refused_resume_leaves_the_run_directory_as_it_was(trained_run, tmp_path):
    run_dir = tmp_path / "r"
    shutil.copytree(trained_run, run_dir)
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        (run_dir / name).write_bytes((run_dir / name).read_bytes()[:1000])  # both torn
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    result = run("train.py", f"resume={run_dir}", "num_train_frames=400", timeout=120)
    assert result.returncode == 2 and f"no usable checkpoint in {run_dir}" in result.stderr, result.stderr[-2000:]
    assert "now records" not in result.stderr and "Use an earlier checkpoint" not in result.stderr  # none is left
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before  # config.yaml included


def test_a_filesystem_without_flock_runs_unguarded(tmp_path, monkeypatch):
    import errno
    import fcntl

    from srl import cli

    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    os.close(cli.lock_run_dir(tmp_path))  # no error: the run goes on


@pytest.mark.parametrize("edit, message", [("seed: [", "is not valid YAML"),
                                           ("aux:\n  name: srl2", "aux.name='srl2' is unknown: aux is one of none"),
                                           ("aux:\n  name: srl\n  horizn: 3",
                                            "aux.horizn is not a key of aux. Did you mean aux.horizon?")])
def test_a_hand_edited_config_yaml_that_breaks_is_named(trained_run, tmp_path, edit, message):
    run_dir = tmp_path / "r"
    shutil.copytree(trained_run, run_dir)
    config = run_dir / "config.yaml"
    text = config.read_text()
    config.write_text(text.replace("aux:\n  name: srl", edit) if "aux" in edit else text + edit + "\n")
    result = run("train.py", f"resume={run_dir}", timeout=120)
    assert result.returncode == 2 and f"error: {config}: " in result.stderr and message in result.stderr, \
        result.stderr[-2000:]


def test_eval_refuses_an_unwritable_out_before_running_episodes(trained_run, monkeypatch, capsys):
    from omegaconf import OmegaConf

    from srl import checkpoint, cli
    from srl.config import EvalConfig

    monkeypatch.setattr(cli.os, "access", lambda path, mode: False)  # a read-only mount
    monkeypatch.setattr(checkpoint, "load_checkpoint", lambda path: pytest.fail("loaded before the check"))
    cfg = OmegaConf.structured(EvalConfig(checkpoint=str(trained_run / "checkpoint.pt"), device="cpu"))
    with pytest.raises(SystemExit):
        cli.evaluate(cfg)
    assert f"{trained_run} is not writable, so the summary could not be saved there" in capsys.readouterr().err


def test_resume_extends_a_run_and_moves_it_to_another_device(trained_run, tmp_path):
    run_dir = tmp_path / "r"
    shutil.copytree(trained_run, run_dir)
    config = (run_dir / "config.yaml").read_text()
    assert "\ndevice: auto\n" in config and "\nnum_train_frames: 300\n" in config
    (run_dir / "config.yaml").write_text(config.replace("device: auto", "device: cuda:0"))  # a GPU node's run
    result = run("train.py", f"resume={run_dir}", "num_train_frames=400", "device=cpu", "render.backend=osmesa")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "saved under another config" not in result.stderr  # the keys resume= may change
    assert int(float(rows(run_dir / "eval.csv")[-1]["frame"])) == 400
    recorded = (run_dir / "config.yaml").read_text()
    assert recorded == config.replace("device: auto", "device: cpu").replace("frames: 300\n", "frames: 400\n").replace(
        "render:\n  backend: auto", "render:\n  backend: osmesa")


def test_eval_renders_with_its_own_backend_not_the_runs(trained_run, tmp_path):
    """A run trained under render.backend=egl, evaluated where MUJOCO_GL=osmesa: the same pixels, so it goes on."""
    import torch

    payload = torch.load(trained_run / "checkpoint.pt", weights_only=True)
    assert "render:\n  backend: auto" in payload["config"]
    payload["config"] = payload["config"].replace("render:\n  backend: auto", "render:\n  backend: egl")
    torch.save(payload, tmp_path / "egl.pt")
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    for backend in ([], ["backend=osmesa"]):
        result = subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={tmp_path / 'egl.pt'}",
                                 "task=dmc/cartpole_balance", *backend], capture_output=True, text=True, cwd=ROOT,
                                env=env, timeout=300)
        assert result.returncode == 2 and "observations (3, 32, 32)" in result.stderr, result.stderr[-2000:]
        assert "(9, 32, 32)" in result.stderr  # what the checkpoint's encoder takes
    refused = subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={tmp_path / 'egl.pt'}",
                              "task=dmc/cartpole_balance", "backend=egl"], capture_output=True, text=True, cwd=ROOT,
                             env=env, timeout=300)
    assert refused.returncode == 2 and "error: backend=egl asks for egl, but MUJOCO_GL=osmesa" in refused.stderr
    assert "use backend=auto or osmesa" in refused.stderr, refused.stderr[-2000:]  # eval.py's key, not the run's


def test_changed_config_in_existing_run_is_refused(trained_run):
    result = run("train.py", *TINY, "aux=none", f"hydra.run.dir={trained_run}", timeout=120)
    assert result.returncode == 2
    assert "different config" in result.stderr and "aux.name" in result.stderr


@pytest.mark.parametrize("task, frames", [("dmc/cartpole_balance_sparse", 80), ("metaworld/pick-place", 40),
                                          ("adroit/pen", 40), ("gym/InvertedPendulum-v5", 40)])
def test_train_smoke_per_suite(tmp_path, task, frames):
    run_dir = tmp_path / "r"
    result = run("train.py", f"task={task}", f"task.episode_frames={frames}", "task.image_size=32",
                 f"num_train_frames={2 * frames}", "agent.batch_size=8", f"agent.num_seed_frames={frames}",
                 "agent.num_expl_steps=10", "num_eval_episodes=1", f"eval_every_frames={frames}",
                 "save_video=false", "render.fast=true", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    train_rows = rows(run_dir / "train.csv")
    assert len(train_rows) >= 1 and (run_dir / "checkpoint.pt").is_file()
    defines_success = task.split("/")[0] in ("metaworld", "adroit")
    assert ("success" in train_rows[0]) == defines_success
    assert ("success_rate" in rows(run_dir / "eval.csv")[0]) == defines_success
    assert "Traceback" not in result.stderr


# A new loss is run too; aux=srl is the trained_run fixture's.
@pytest.mark.parametrize("aux", [*(name for name in LOSSES if name != "srl"), "srl aux.target=ema aux.rollout=data"])
def test_train_smoke_per_loss(tmp_path, aux):
    run_dir = tmp_path / "r"
    result = run("train.py", *TINY, *f"aux={aux}".split(), "num_train_frames=200", "eval_every_frames=200",
                 "num_eval_episodes=1", "save_video=false", "log_every_updates=1", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    update = rows(run_dir / "update.csv")
    assert update and all(r["aux_loss"] not in ("", "nan") for r in update)
    assert float(update[-1]["skipped_updates"]) == 0
