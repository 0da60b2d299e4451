# A small dataset for the CPU pipeline: 2 AIM episodes per entry combination (2,048) plus 10 % collisions.
env:
  network: four_way
scenario:
  n_vehicles: 5
dataset:
  out_dir: datasets/quick
  collision_free_per_combination: 2
  collision_share: 0.10
  seed: 0
