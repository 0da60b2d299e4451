# The paper's experiment at the paper's sizes, for a GPU (on a CPU, see docs/performance.md).
# 500 AIM episodes for each of the 1,024 entry combinations (512,000); the paper's main model adds 10 % collision episodes (51,200: 563,200 episodes). The dataset holds 20 % (102,400)
# so that Table I can train on 0, 5, 10 and 20 % from it.
env:
  network: four_way
scenario:
  n_vehicles: 5
dataset:
  out_dir: datasets/paper
  collision_free_per_combination: 500
  collision_share: 0.20
  seed: 0
model:
  context_k: 30
  n_layer: 12
  n_head: 8
  n_embd: 128
  dropout: 0.1
train:
  iterations: 50
  steps_per_iteration: 10000
  batch_size: 64
  learning_rate: 0.0001
  warmup_steps: 10000
  seed: 0
