"""Composes the layers: controller registry, batch simulation, the `intersect` CLI. Nothing imports it."""
