# Fine-tuning an agent from its own rollouts (`edar-rl finetune`): self-imitation or AWR.
defaults:
  - logger: default
  - _self_
seed: 0
agent_dir: runs/policy/agent     # the `agent` folder of train-policy (or of an earlier finetune)
out_dir: runs/finetune
data:
  dir: data/metaworld            # the demonstrations the agent was trained on (mixed in)
rollouts:
  dir: null                      # default out_dir/rollouts; an existing buffer is resumed / reused
  collect: true                  # false: only load rollouts.dir
  tasks: [button-press-topdown-v3, drawer-close-v3, reach-v3, window-open-v3]
  episodes_per_task: 20
  max_episode_steps: 500
  episode_offset: 100            # goals 100, 101, ...: apart from the evaluation goals 0, 1, ...
  exploration: random            # random: Z_0 ~ N(0, I) in the flow policy | deterministic
  seed: 0
method: self_imitation           # self_imitation | awr
demo_ratio: 0.5                  # share of each batch drawn from the demonstrations
optim:
  steps: 500
  batch_size: 64
  lr: 1.0e-4                     # below stage 2's 1e-3: a fine-tune, not a retrain
  final_lr: 1.0e-5
  critic_lr: 1.0e-3
  betas: [0.9, 0.99]
  weight_decay: 0.0
awr:
  beta: 1.0                      # temperature of exp(A / beta), in scaled-reward units
  max_weight: 20.0
  gamma: 0.95                    # per policy step (one executed chunk): ~20 chunks of horizon
  reward_scale: 0.01             # Meta-World rewards are <= 10 per env step, summed over the chunk
  target_tau: 0.01               # Polyak rate of the target critic the TD targets bootstrap from
  value_hidden: 128
  value_estimator: td0           # td0 works on shuffled transitions (td1 / td_lambda / gae need trajectories)
  critic_warmup: 200             # critic-only steps before the actor is weighted
eval:
  enabled: true                  # evaluate the starting and the fine-tuned agent on the same episodes
  tasks: ${rollouts.tasks}
  episodes_per_task: 10
  seed: 1000
  max_episode_steps: 500
  num_workers: 2
  progress: true
logger:
  tensorboard: false
