"""A Markdown table of training runs: `python experiments/summarize_runs.py out/runs [--json OUT]`
(`patient_jax.evaluate.run_summary`)."""

import sys

from patient_jax.evaluate.run_summary import main

if __name__ == "__main__":
    sys.exit(main())
