"""The paper's four training stages as tasks for the loop: `simsiam`, `keypoints`, `fusion`,
`regressor`. Each module holds its config dataclass, `get_config(variant)` (smoke, cpu,
shipped where it ships, paper), `build_task(cfg, workdir)` and `DESCRIPTION`; run one with
`experiments/<script>.py` or `python -m patient_jax.train <name>`."""
