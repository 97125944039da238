"""Every experiment behind RESULTS.md, from nothing, in order; run it again to go on.

    python experiments/reproduce.py --out out/repro                  # about 3 h on a 2-core CPU
    python experiments/reproduce.py --out out/repro --list           # the plan, and what is done
    python experiments/reproduce.py --out out/shipped --plan shipped # the shipped weights

The plans and the driver are `patient_jax.app.reproduce` (its docstring lists the steps).
"""

import sys

from patient_jax.app.reproduce import main

if __name__ == "__main__":
    sys.exit(main())
