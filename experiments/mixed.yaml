# The Decision Transformer trained on mixed traffic: the quick model's data, size and training, with each
# vehicle human-driven with probability 0.2 (SUMO's drivers, sigma 0.5) in the dataset and the test
# scenarios. Table VI measures it with 0, 0.2, 0.5 and all drivers human; the quick run's Table VI is the
# same for a model that saw no human driver.
env:
  network: four_way
scenario:
  n_vehicles: 5
  human_share: 0.2
  human_sigma: 0.5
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
  tables: [VI]
  scenarios: 100
