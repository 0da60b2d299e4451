# The main job: every table of the paper on a small budget, end to end on 2 cores, the DT alone and behind the safety filter,
# and Table VI, mixed traffic: the same model with 0, 0.2, 0.5 and all drivers human (it saw none in training).
# Data: 4 AIM episodes per entry combination (4,096) plus 20 % collision episodes, a small model
# (K=10, 2 layers, dim 64) per collision share, every table on 100 scenarios.
env:
  network: four_way
scenario:
  n_vehicles: 5
dataset:
  collision_free_per_combination: 4
  collision_share: 0.20
  seed: 0
model:
  context_k: 10
  n_layer: 2
  n_head: 4
  n_embd: 64
  dropout: 0.1
  past_actions: false
train:
  iterations: 4
  steps_per_iteration: 400
  batch_size: 32
  sequence_steps: 20
  learning_rate: 0.0005
  warmup_steps: 200
  seed: 0
evaluate:
  scenarios: 100
