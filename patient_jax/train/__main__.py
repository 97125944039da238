"""`python -m patient_jax.train <task> --config smoke|cpu|paper --workdir DIR [--set k=v ...]`:
a training task from an installed package (`experiment.TASKS`)."""

import sys

from patient_jax.train.experiment import TASKS, main

if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in TASKS:
        print(f"usage: python -m patient_jax.train {{{','.join(TASKS)}}} --config ... --workdir DIR", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1], sys.argv[2:]))
