# Meta-World v3 (metaworld 3.1.1), one task per run (MT1). SPEC §5.
# reward_mode dense = Meta-World v3's shaped reward as given (the SRL paper uses it) (decision);
# sparse = 1 on a step where info['success'], else 0.
defaults:
  action_repeat: 2
  frame_stack: 3
  image_size: 84
  episode_frames: 500  # = Meta-World max_path_length
  discount: 0.97
  camera: corner2
  reward_mode: dense
  # DrM-style budget for Meta-World (decision): 1M frames, sigma decays over 100k agent steps
  num_train_frames: 1000000
  stddev_duration: 100000
# the SRL paper's tasks: pick-place, coffee-push, stick-pull, box-close, coffee-pull, soccer
tasks:
  assembly: {}
  basketball: {}
  bin-picking: {}
  box-close: {}
  button-press-topdown: {}
  button-press-topdown-wall: {}
  button-press: {}
  button-press-wall: {}
  coffee-button: {}
  coffee-pull: {}
  coffee-push: {}
  dial-turn: {}
  disassemble: {}
  door-close: {}
  door-lock: {}
  door-open: {}
  door-unlock: {}
  hand-insert: {}
  drawer-close: {}
  drawer-open: {}
  faucet-open: {}
  faucet-close: {}
  hammer: {}
  handle-press-side: {}
  handle-press: {}
  handle-pull-side: {}
  handle-pull: {}
  lever-pull: {}
  pick-place-wall: {}
  pick-out-of-hole: {}
  pick-place: {}
  plate-slide: {}
  plate-slide-side: {}
  plate-slide-back: {}
  plate-slide-back-side: {}
  peg-insert-side: {}
  peg-unplug-side: {}
  soccer: {}
  stick-push: {}
  stick-pull: {}
  push: {}
  push-wall: {}
  push-back: {}
  reach: {}
  reach-wall: {}
  shelf-place: {}
  sweep-into: {}
  sweep: {}
  window-open: {}
  window-close: {}
# Meta-RL task envs (srl/tasks.py MetaWorldTasks; env.unwrapped.set_task(task.params) picks env and goal
# variation, from the next reset). "<task>" stands for every name in `tasks` (ml1-pick-place, ...); a pattern
# entry's settings apply over that task's own.
meta_tasks:
  ml1-<task>: {}  # metaworld.ML1(<task>-v3): 50 train / 50 test goal variations
  ml10: {}  # metaworld.ML10: 10 train / 5 test envs, 50 variations each; built as its first train env (reach)
