# The CPU default: a Decision Transformer small enough to train and choose on 2 cores in under 30 minutes.
# Data: 20 AIM episodes per entry combination (20,480) plus 10 % collision episodes (2,048).
# `selection:` chooses the model and its return-to-go among the run's iterations. Its figures: docs/results.md, docs/findings.md.
env:
  network: four_way
scenario:
  n_vehicles: 5
dataset:
  out_dir: datasets/dt_cpu
  collision_free_per_combination: 20
  collision_share: 0.10
  seed: 0
model:
  context_k: 20
  n_layer: 3
  n_head: 8
  n_embd: 128
  dropout: 0.1
  past_actions: false     # see DTConfig.past_actions: with them the model copies and never starts to brake
  action_horizon: 20      # predict 2 s of accelerations; rollouts command the age-weighted mean (README)
  ensemble_age_weight: 0.3
train:
  iterations: 32          # 32 x 125 = 4,000 steps, a kept model every 125
  steps_per_iteration: 125
  batch_size: 32
  sequence_steps: 40      # 2 x context: every position trains with its own sliding window
  change_weight: 10.0     # stress the steps where AIM's acceleration changes (see TrainConfig)
  learning_rate: 0.0003
  warmup_steps: 500
  seed: 0
selection:
  scenarios: 100          # each of models 17-32 drives 100 validation scenarios at each return-to-go,
  first_iteration: 17     # the first half's models collide far more often: never chosen (docs/findings.md)
  target_return_scales: [0.925, 1.0]   # multiples of the mean training return (1: the paper's); lower ones never won
  seed: 0
  finalists: 6            # the best 6 of the 32 pairs drive 400 more; the safest over all 500 is the model
  finalist_scenarios: 400
evaluate:
  collision_shares: [0.10]   # this dataset holds 10 % collision episodes: Table I has one row
