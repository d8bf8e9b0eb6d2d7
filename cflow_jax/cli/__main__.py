"""``python -m cflow_jax.cli``: the ``cflow-jax`` command."""

import sys

from cflow_jax.cli import main

sys.exit(main())
