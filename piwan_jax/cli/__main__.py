"""``python -m piwan_jax.cli``: the ``piwan`` command without its console script."""

import sys

from piwan_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
