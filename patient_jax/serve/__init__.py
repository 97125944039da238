"""Serving: `predict` over whole datasets (`serve.batch`: resumable, sharded over devices and
processes), where the frames come from (`serve.sources`), and `predict` exported with
`jax.export` (`serve.export`; run it with `patient_jax.load_exported`)."""
