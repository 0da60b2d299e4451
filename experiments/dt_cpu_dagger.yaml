# For learning from the model's own mistakes: the CPU default's model (without its action chunks) and
# offline budget (dt_cpu.yaml) on data from an expert a model can recover with, then DAgger rounds
# (experiments/dagger.py; not in the paper). Costs: docs/performance.md.
# Expert: aim-replan (AIM rebuilt from the state every step) whose vehicles without a reservation plan
# their stop at 0.75 m/s^2, half the limit, so a vehicle that brakes late can still stop.
# Offline: 20 episodes per entry combination (20,480) plus 10 % collision episodes, as dt_cpu.yaml.
# Then 4 rounds: the model drives 1,000 new scenarios, the expert labels every state it met, and the
# model trains 600 more steps on batches half from those rollouts, half from the offline data.
# Its figures against dt_cpu.yaml's: docs/findings.md.
env:
  network: four_way
scenario:
  n_vehicles: 5
aim:
  approach_decel_mps2: 0.75
dataset:
  out_dir: datasets/dt_cpu_dagger
  expert: aim-replan
  collision_free_per_combination: 20
  collision_share: 0.10
  seed: 0
model:
  context_k: 20
  n_layer: 3
  n_head: 8
  n_embd: 128
  dropout: 0.1
  past_actions: false
train:
  iterations: 10
  steps_per_iteration: 500
  batch_size: 32
  sequence_steps: 40
  change_weight: 10.0
  learning_rate: 0.0003
  warmup_steps: 500
  seed: 0
dagger:
  rounds: 4
  episodes: 1000
  steps: 600
  learning_rate: 0.0001
  rollout_share: 0.5
evaluate:
  collision_shares: [0.10]
