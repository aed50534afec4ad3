"""``python -m reddeform_jax`` runs the ``reddeform`` command line."""

import sys

from .cli import main

sys.exit(main())
