"""`python -m patient_jax.cli`, the name the README and RESULTS.md use: the command line
(`patient_jax.app.cli`). An alias for users; nothing inside the package imports it."""

import sys

from patient_jax.app.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
