# DeepMind Control Suite (SPEC §5). Data read by srl/envs/registry.py, not a Hydra group.
# preset = defaults <- difficulty[task difficulty] <- tasks[name] (a task's `agent:` entry sets agent defaults)
defaults:
  action_repeat: 2
  frame_stack: 3
  image_size: 84
  episode_frames: 1000
  discount: 0.99
  camera: "0"
  reward_mode: dense
  difficulty: medium
# DrQ-v2 schedules (Yarats et al. 2021, appendix): frames and the sigma 1.0 -> 0.1 decay length.
difficulty:
  easy: {num_train_frames: 1100000, stddev_init: 1.0, stddev_final: 0.1, stddev_duration: 100000}
  medium: {num_train_frames: 3100000, stddev_init: 1.0, stddev_final: 0.1, stddev_duration: 500000}
  hard: {num_train_frames: 30100000, stddev_init: 1.0, stddev_final: 0.1, stddev_duration: 2000000}
# other spellings of a task name
aliases:
  ball_in_cup_catch: cup_catch
# every dm_control suite task but lqr's two, whose ±1e10 action bounds a [-1, 1] policy cannot be rescaled to (a
# step of 0.3 gives 3e9); DrQ-v2 difficulty where the paper gives one (medium otherwise)
tasks:
  acrobot_swingup: {difficulty: medium}
  acrobot_swingup_sparse: {difficulty: medium}
  cup_catch: {difficulty: easy}
  cartpole_balance: {difficulty: easy}
  cartpole_balance_sparse: {difficulty: easy}
  cartpole_swingup: {difficulty: easy}
  cartpole_swingup_sparse: {difficulty: medium}
  cartpole_two_poles: {}
  cartpole_three_poles: {}
  cheetah_run: {difficulty: medium}
  dog_stand: {}
  dog_walk: {}
  dog_trot: {}
  dog_run: {}
  dog_fetch: {}
  finger_spin: {difficulty: easy}
  finger_turn_easy: {difficulty: medium}
  finger_turn_hard: {difficulty: medium}
  fish_upright: {}
  fish_swim: {}
  hopper_stand: {difficulty: easy}
  hopper_hop: {difficulty: medium}
  humanoid_stand: {difficulty: hard}
  humanoid_walk: {difficulty: hard}
  humanoid_run: {difficulty: hard}
  humanoid_run_pure_state: {}
  humanoid_CMU_stand: {}
  humanoid_CMU_walk: {}
  humanoid_CMU_run: {}
  manipulator_bring_ball: {}
  manipulator_bring_peg: {}
  manipulator_insert_ball: {}
  manipulator_insert_peg: {}
  pendulum_swingup: {difficulty: easy}
  point_mass_easy: {}
  point_mass_hard: {}
  quadruped_walk: {difficulty: medium, camera: "2"}
  quadruped_run: {difficulty: medium, camera: "2"}
  quadruped_escape: {camera: "2"}
  quadruped_fetch: {camera: "2"}
  reacher_easy: {difficulty: medium}
  reacher_hard: {difficulty: medium}
  stacker_stack_2: {}
  stacker_stack_4: {}
  swimmer_swimmer6: {}
  swimmer_swimmer15: {}
  # DrQ-v2 (SPEC §1): batch 512 and 1-step returns on walker (`agent:` sets agent defaults for a task)
  walker_stand: {difficulty: easy, agent: {batch_size: 512, nstep: 1}}
  walker_walk: {difficulty: easy, agent: {batch_size: 512, nstep: 1}}
  walker_run: {difficulty: medium, agent: {batch_size: 512, nstep: 1}}
# Meta-RL task envs (srl/tasks.py families; env.unwrapped.set_task(task.params) picks the task, from the next
# reset). Valid task names, listed apart from `tasks` (which is exactly dm_control's task list).
meta_tasks:
  cheetah_vel: {difficulty: medium}  # cheetah body (the run task's physics), reward -|v - v*| per sim step
  reacher_goal: {difficulty: easy}  # reacher_easy's target size, the target at the task's hidden (x, y)
