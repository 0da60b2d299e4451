# The CPU default: a Decision Transformer small enough to train and choose on 2 cores in about 20-25 minutes.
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
  iterations: 40          # 40 x 125 steps: the same 5,000 steps as 10 x 500, a kept model every 125
  steps_per_iteration: 125
  batch_size: 32
  sequence_steps: 40      # 2 x context: every position trains with its own sliding window
  change_weight: 10.0     # stress the steps where AIM's acceleration changes (see TrainConfig)
  learning_rate: 0.0003
  warmup_steps: 500
  seed: 0
selection:
  scenarios: 100          # each of the 40 models drives 100 validation scenarios at each return-to-go,
  target_return_scales: [0.7, 0.775, 0.85, 0.925, 1.0]   # multiples of the mean training return (1: the paper's),
  seed: 0
  finalists: 8            # the best 8 of the 200 pairs 400 more; the safest over all 500 is the model
  finalist_scenarios: 400
evaluate:
  collision_shares: [0.10]   # this dataset holds 10 % collision episodes: Table I has one row
