"""The Decision Transformer: model, dataset reader, training and rollout policy (to come)."""
