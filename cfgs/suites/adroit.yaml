# Adroit hand (gymnasium-robotics AdroitHand*-v1; reward_mode sparse -> the *Sparse-v1 id). SPEC §5.
defaults:
  action_repeat: 2
  frame_stack: 1
  image_size: 84
  discount: 0.99
  camera: vil_camera
  reward_mode: dense
  # 1M frames, sigma decays over 100k agent steps (decision, as for Meta-World)
  num_train_frames: 1000000
  stddev_duration: 100000
tasks:
  pen: {episode_frames: 400}  # 200 agent steps (the paper)
  hammer: {episode_frames: 200}  # 100 agent steps (the paper)
  door: {episode_frames: 400}  # 200 agent steps, as pen (gymnasium-robotics' own limit: 200 frames)
  relocate: {episode_frames: 400}  # the same
