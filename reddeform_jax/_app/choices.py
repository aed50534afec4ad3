"""The command line's choices, by name. Its parser runs before any of the library is
loaded, and a run that finds its program stored never loads it, so the names cannot come
from the registries themselves; ``tests/app/test_cli.py`` holds each to the library's."""

WEIGHTS = ("gaussian", "wendland", "embedded", "cells")  # `reddeform_jax.WEIGHT_FAMILIES`
ENERGIES = ("sumner", "botsch", "generalized", "generalized_neighbor")  # `ENERGIES`
METHODS = ("analytic", "quadrature")  # the ``method`` of `reddeform_jax.energy_moments`
SOLVERS = ("gauss_newton", "levenberg_marquardt", "linearize_project", "jaxopt_lm")
DATA_TERMS = ("point_to_plane", "point_to_point", "symmetric")  # ``data`` of `fit`
KERNELS = ("quadratic", "huber", "welsch", "geman_mcclure", "tukey")  # ``robust`` of `fit`
