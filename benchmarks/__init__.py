"""Benchmarks for reddeform_jax.

``python -m benchmarks run [--quick] [--suite NAME] [--device cpu|gpu]``.

Scripts, not timed unit tests: each suite module has ``run(ctx) -> (rows, targets, notes)`` and
compares reddeform_jax with a reference implementation in one process on the same inputs.
"""
