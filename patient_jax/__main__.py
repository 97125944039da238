"""`python -m patient_jax ...`: the `patient-jax` command line."""

import sys

from patient_jax.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
