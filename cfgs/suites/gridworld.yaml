# Gridworld (srl/envs/gridworld.py): N x N, no GL. One frame, no repeat; reward 1 at the hidden goal.
defaults:
  action_repeat: 1
  frame_stack: 1
  image_size: 84
  discount: 0.95
  reward_mode: sparse
  num_train_frames: 100000
  stddev_duration: 10000
# episode length 4N: a little over twice the longest shortest path (2N - 2 moves) (decision)
tasks:
  "3": {episode_frames: 12}
  "4": {episode_frames: 16}
  "5": {episode_frames: 20}
  "6": {episode_frames: 24}
  "7": {episode_frames: 28}
  "8": {episode_frames: 32}
  "9": {episode_frames: 36}
  "10": {episode_frames: 40}
  "11": {episode_frames: 44}
  "12": {episode_frames: 48}
  "13": {episode_frames: 52}
  "14": {episode_frames: 56}
  "15": {episode_frames: 60}
