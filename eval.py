"""Evaluate a checkpoint: python eval.py checkpoint=<path> [episodes=10] [video=true] [task=...]"""
import sys

import hydra
from omegaconf import DictConfig

from srl import cli
from srl.config import register_eval_config
from srl.overrides import check_eval_keys


@hydra.main(config_path="cfgs", config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    cli.evaluate(cfg)


if __name__ == "__main__":
    check_eval_keys(sys.argv[1:])
    register_eval_config()
    main()
