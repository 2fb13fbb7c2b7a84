# Fine-tuning an agent from its own rollouts (`edar-rl finetune`): self-imitation or AWR.
defaults:
  - logger: default
  - _self_
seed: 0
device: auto                     # auto | cpu | cuda | cuda:N: the fine-tuning, the rollouts' policy and the evaluation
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
method: self_imitation           # self_imitation | awr | latent_sac (online SAC, see latent_sac:)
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
latent_sac:                      # method=latent_sac: SAC steering the frozen flow policy (DSRL), one actor per task
  tasks: ${rollouts.tasks}       # trained in turn, each in out_dir/<task>/ (data.dir and rollouts are not used)
  action_space: noise            # noise: SAC picks the flow's z_0 (DSRL) | latent: a residual on Z | raw: SAC on env actions
  env_steps: 50000               # simulator steps per task (a chunk of n executed actions counts n)
  noise_bound: 1.5               # DSRL's action_magnitude: z_0 in [-1.5, 1.5]
  residual_scale: 0.5            # latent: Z = Z_det + 0.5 * sigma_Z * a, a in [-1, 1]
  episode_offset: ${rollouts.episode_offset}  # training goals; evaluation on goals 0.. (eval:)
  eval_every: 5000               # env steps between evaluations (and at 0: the starting policy)
  checkpoint_every: 5000         # env steps between checkpoints (at episode ends: exact resume)
  gamma_env: 0.99                # per env step; per chunk 0.99 ** n_exec (DSRL's convention)
  reward_scale: 1.0              # Meta-World rewards (<= 10 per env step) summed over the chunk
  success_bonus: null            # null: absorbing, max_step_reward * n / (1 - gamma_env ** n) (success ends episodes)
  max_step_reward: 10.0          # Meta-World v3's largest reward per env step
  hidden: 256                    # actor and critics: 3 x (Linear, LayerNorm, Tanh), DSRL's layout
  depth: 3
  num_qvalue_nets: 2
  lr: 3.0e-4
  batch_size: 256
  utd_ratio: 4                   # SAC updates per collected chunk
  tau: 0.005
  alpha_init: 1.0
  target_entropy: auto           # -(K * d_latent)
  buffer_size: 100000
  learning_starts: 256           # chunks collected before the first update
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
