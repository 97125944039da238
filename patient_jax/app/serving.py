"""`patient-jax predict-all` and `patient-jax export`: the serving commands' library calls."""

from __future__ import annotations

from pathlib import Path

from data_synth.slp_layout import COVERS, parse_subjects
from patient_jax.devices import initialize_distributed

__all__ = ["predict_all_command", "export_command"]


def predict_all_command(out, slp=None, folder=None, lab: str = "danaLab", subjects=None, covers=None,
                        intrinsics=None, weights: str = "synthetic-small", batch: int = 8, refine: bool = False,
                        refine_steps: int | None = None, calibration=None, meshes: bool = False, merge: bool = False,
                        progress: bool = True, coordinator=None, num_processes=None, process_id=None) -> dict:
    """Open the source, join the `jax.distributed` processes if asked, run (or merge) and print
    the summary's line (`serve.batch`)."""
    # before anything touches JAX's backend: jax.distributed must come first
    initialize_distributed(coordinator, num_processes, process_id)
    from patient_jax.geometry.table import load_calibration  # after the distributed set-up: these import JAX
    from patient_jax.infer.fitting import RefineConfig
    from patient_jax.serve.batch import merge_parts, run_dataset
    from patient_jax.serve.sources import open_source

    subj = parse_subjects(subjects) if subjects else None
    covs = tuple(covers.split(",")) if covers else COVERS
    bad = [c for c in covs if c not in COVERS]
    if bad:
        raise ValueError(f"--covers: {bad} not among {COVERS}")
    source = open_source(slp, folder, lab, subj, covs, intrinsics)
    if merge:
        s = merge_parts(out, source)
        print(f"predict-all --merge: {s['predicted']} records from {s['processes']} processes -> "
              f"{Path(out) / 'predictions.jsonl'}; {len(s['failed'])} failed")
        return s
    cfg = None
    if refine:
        cfg = RefineConfig(**({} if refine_steps is None else {"steps": refine_steps}))
    table = load_calibration(calibration) if calibration else None
    s = run_dataset(source, weights, out, batch, cfg, table, meshes, progress)
    where = Path(out)
    print(f"predict-all: {s['predicted']} of {s['this_process_frames']} frames predicted ({s['new']} this run, "
          f"{s['skipped_done']} done before), {len(s['failed'])} failed; {s['frames_per_s']:.2f} frames/s on "
          f"{s['devices']} device(s); {where}")
    for f in s["failed"][:10]:
        print(f"  failed: {f['frame']}: {f['reason']}")
    return s


def export_command(weights: str, out, batch: int = 1, height: int | None = None, width: int | None = None,
                   platforms: str | None = None) -> dict:
    """`serve.export.export_predict`, and its file's line."""
    from patient_jax.serve.export import export_predict  # at the call: it imports the model code

    if (height is None) != (width is None):
        raise ValueError("--height and --width go together (the depth frame's size, px)")
    size = None if height is None else (height, width)
    meta = export_predict(weights, out, batch, size, tuple(platforms.split(",")) if platforms else None)
    shp = meta["inputs"]["rgbd"]["shape"]
    print(f"export: {out} ({meta['bytes'] / 1e6:.1f} MB): predict for rgbd {shp} and K {meta['inputs']['K']['shape']} "
          f"on {', '.join(meta['platforms'])}, weights {meta['weights']}, patient-jax {meta['version']}; run it with "
          f"patient_jax.load_exported")
    return meta
