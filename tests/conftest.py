"""Test-session setup: GL backend before mujoco is imported (it reads MUJOCO_GL at import), one CPU thread."""
import os
from pathlib import Path
from typing import Callable

import pytest
import torch

from srl.envs.rendering import setup_gl

setup_gl()

# Test networks are tiny: one thread avoids OpenMP spin-waiting on a shared 2-core machine; subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def head_run(tmp_path_factory) -> Callable[[str], Path]:
    """The run directory of test_meta.HEAD_RUNS[name] on its TINY task: trained once per session, then shared."""
    from test_meta import HEAD_RUNS, ROOT, TINY, run

    trained: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in trained:
            run_dir = tmp_path_factory.mktemp(name) / "run"
            keys = {arg.partition("=")[0] for arg in HEAD_RUNS[name]}
            tiny = [arg for arg in TINY if arg.partition("=")[0] not in keys]  # a run's own aux= replaces aux=none
            result = run(str(ROOT / "train.py"), *tiny, *HEAD_RUNS[name], f"hydra.run.dir={run_dir}",
                         cwd=run_dir.parent)
            assert result.returncode == 0, result.stderr[-2000:]
            trained[name] = run_dir
        return trained[name]

    return get
