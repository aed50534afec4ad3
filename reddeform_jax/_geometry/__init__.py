"""Foundations: rigid transforms, batched products, neighbour search, surface distances,
graphs, sampling, input checks, the library's `jit` and compile options."""
