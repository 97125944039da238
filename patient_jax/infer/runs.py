"""Training runs as weights: a run folder's checkpoint read back without its training code.

A run folder is what `patient_jax.train` writes (`config.json`, `checkpoints/{last,best}`).
Reading one needs no model: the variables come back as numpy trees, and the networks are
rebuilt from the run's config (`models.hrnet`, `models.regressor`).

- `load_checkpoint(workdir, which)`, `read_run(run_dir, what, script)`: variables and config.
- `load_keypoint_run`, `load_fusion_run`, `load_regressor`: a run's network, ready to apply.
- `bundle_runs(rgb, depth, fusion, regressor, out)`: four runs -> one predict bundle.
- `rebundle(base, out, regressor, settings)`: a bundle's detectors and fusion with another
  regressor run, or other `predict` settings (the detectors' runs need not exist any more).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

import smpl
from patient_jax import models as M
from patient_jax.data.pipeline import pair_config, read_residuals
from patient_jax.infer.bundles import bundle_meta, load_bundle, load_pretrained, save_bundle
from patient_jax.infer.types import PredictConfig, PredictParams
from patient_jax.xla import jit

__all__ = ["load_checkpoint", "read_run", "load_keypoint_run", "load_fusion_run", "load_regressor", "regressor_conf_ref", "detector_runs", "bundle_runs", "rebundle", "SETTINGS",
           "bundle_folder", "warn"]


def warn(msg: str):
    """A `RuntimeWarning` that also reaches stderr (the runs' logs)."""
    warnings.warn(msg, RuntimeWarning, stacklevel=3)
    print(f"warning: {msg}", file=sys.stderr)


def load_checkpoint(workdir, which: str = "best") -> tuple[dict, dict]:
    """`(variables, meta)` of a run's checkpoint, read as plain numpy trees (no model needed).
    `which`: "best" (falls back to "last" when the run had no evaluator) or "last"."""
    import orbax.checkpoint as ocp  # heavy: loaded when a checkpoint is read

    workdir = Path(workdir)
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    order = ["best", "last"] if which == "best" else ["last"]
    for name in order:
        root = workdir / "checkpoints" / name
        if not root.is_dir():
            continue
        mngr = ocp.CheckpointManager(root.absolute(), options=ocp.CheckpointManagerOptions(create=False))
        for step in sorted(mngr.all_steps(), reverse=True):
            try:
                r = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                               meta=ocp.args.JsonRestore()))
            except Exception as e:  # noqa: BLE001
                warn(f"skipping unreadable checkpoint {root / str(step)}: {type(e).__name__}: {e}")
                continue
            st = r["state"]
            v = {"params": jax.tree.map(np.asarray, st["params"])}
            if st.get("batch_stats"):
                v["batch_stats"] = jax.tree.map(np.asarray, st["batch_stats"])
            return v, r["meta"]
    raise FileNotFoundError(f"no checkpoint under {workdir / 'checkpoints'} (train a run there first)")


def read_run(run_dir, what: str, script: str, hint: str = "", which: str = "last") -> tuple[dict, dict]:
    """A training run's `(config dict, variables of its last checkpoint)`; a clear
    FileNotFoundError ("no <what> run at ..."), naming `experiments/<script> [hint]` to make
    one, when `run_dir` holds no run. `which`: "last" (the default) or "best" (the keypoint and
    fusion runs pick it on the validation split)."""
    p = Path(run_dir)
    if not (p / "config.json").is_file():
        raise FileNotFoundError(f"no {what} run at {p} (config.json missing); train one with "
                                f"experiments/{script} {hint}--workdir {p}")
    rc = json.loads((p / "config.json").read_text())
    variables, _ = load_checkpoint(p, which)
    return rc, variables


def load_keypoint_run(run_dir, modality: str):
    """A `train_keypoints.py` run's detector: `(model, variables, config dict)` from its last
    checkpoint; a clear error when the folder holds no run or another modality's."""
    rc, variables = read_run(run_dir, "keypoint", "train_keypoints.py", f"--set modality={modality} ")
    if rc.get("modality") != modality:
        raise ValueError(f"{run_dir} is a {rc.get('modality')!r} detector, expected {modality!r}")
    head = "softmax" if rc.get("loss") == "softmax" else "linear"
    return M.hrnet(rc["arch"], num_joints=14, head=head), variables, rc


def load_fusion_run(run_dir):
    """A `train_fusion.py` run's classifier: `(model, variables, config dict)`."""
    rc, variables = read_run(run_dir, "fusion", "train_fusion.py")
    return M.AttentiveFusion(dim=rc["dim"], heads=rc["heads"], grid=rc["grid"], hidden=rc["hidden"]), variables, rc


@functools.lru_cache(maxsize=4)
def load_regressor(run_dir: Path):
    """A `train_regressor.py` run: `(config dict, body model, clean pair config, predict)`,
    where `predict({"heatmaps": [B, h, h, 14]})` gives the mesh's `keypoints3d [B, 14, 3]`,
    `vertices [B, V, 3]` and `joints [B, 24, 3]` (pelvis-relative, the crop camera's axes),
    `betas [B, S]` and the weak-perspective `cam [B, 3]`."""
    rc, variables = read_run(run_dir, "regressor", "train_regressor.py")
    body, net = smpl.load(rc.get("body_model", "open")), M.regressor(rc.get("arch", "resnet18"))

    @jit
    def predict(b):
        out, _ = net.apply(variables, b["heatmaps"])
        o = smpl.forward(body, out["betas"], out["rotmat"])
        root = o.joints[:, :1]
        return {"keypoints3d": smpl.keypoints(body, o), "vertices": o.vertices - root, "joints": o.joints - root,
                "betas": out["betas"], "cam": out["cam"]}

    return rc, body, pair_config(int(rc.get("heatmap_size", 64)), clean=True), predict


def regressor_conf_ref(rc: dict) -> float:
    """The confidence a regressor run's pairs mapped to a full-strength Gaussian (`conf_ref` of
    its `noise_from` file, `data_synth.confidence_amplitude`); 0 (amplitude 1) for a run
    trained without measured noise or without augmentation. `rc`: the run's config.json."""
    if rc.get("noise_from") and rc.get("augment", True):
        return float(read_residuals(rc["noise_from"])["conf_ref"])
    return 0.0


def _regressor_fields(rc_g: dict, given: bool = True) -> dict:
    """The `PredictConfig` fields that a regressor run's config `rc_g` decides."""
    h = int(rc_g.get("heatmap_size", 64))
    return dict(regressor_arch=rc_g.get("arch", "resnet18" if given else PredictConfig.regressor_arch),
                regressor_heatmap_size=h,
                regressor_sigma=pair_config(h).sigma,  # the width the regressor trained on
                regressor_conf_ref=regressor_conf_ref(rc_g),
                body_model=rc_g.get("body_model", "open"))


def detector_runs(rgb_run, depth_run, fusion_run, regressor_rc: dict | None = None, passes: int = 2):
    """The RGB and depth detectors' and the fusion score's runs -> `(PredictConfig, (v_rgb, v_depth,
    v_fusion))`: the config of a bundle of them (with `regressor_rc`, a regressor run's config,
    its part too; without, the default regressor's). Checks that they belong together."""
    rc_r, v_r = read_run(rgb_run, "keypoint", "train_keypoints.py", "--set modality=rgb ")
    rc_d, v_d = read_run(depth_run, "keypoint", "train_keypoints.py", "--set modality=depth ")
    rc_f, v_f = read_run(fusion_run, "fusion", "train_fusion.py")
    rc_g = regressor_rc or {}
    for rc, mod, run in ((rc_r, "rgb", rgb_run), (rc_d, "depth", depth_run)):
        if rc.get("modality") != mod:
            raise ValueError(f"{run} is a {rc.get('modality')!r} detector, expected {mod!r}")
    if rc_r["input_size"] != rc_d["input_size"]:
        raise ValueError(f"the detectors' input sizes differ: rgb {rc_r['input_size']}, depth {rc_d['input_size']}")
    heads = {rc.get("loss", "mse") for rc in (rc_r, rc_d)}
    if len(heads) > 1:
        raise ValueError(f"the detectors were trained with different losses {sorted(heads)}; bundle a matching pair")
    cfg = PredictConfig(input_size=int(rc_r["input_size"]), rgb_arch=rc_r["arch"], depth_arch=rc_d["arch"],
                        depth_input=rc_d.get("depth_input", "median"),
                        head="softmax" if heads == {"softmax"} else "linear", fusion_dim=int(rc_f["dim"]),
                        fusion_heads=int(rc_f["heads"]), fusion_grid=int(rc_f["grid"]),
                        fusion_hidden=int(rc_f["hidden"]),
                        **_regressor_fields(rc_g, given=regressor_rc is not None), passes=passes)
    v_f = {k: v for k, v in v_f.items() if k == "params"} if "params" in v_f else v_f
    return cfg, (v_r, v_d, v_f)


def bundle_runs(rgb_run, depth_run, fusion_run, regressor_run, out, dtype: str = "float16",
                passes: int = 2) -> Path:
    """The last checkpoints of `train_keypoints.py` (RGB and depth), `train_fusion.py` and
    `train_regressor.py` runs -> one bundle at `out` (`load_pretrained(out)` reads it)."""
    rc_g, v_g = read_run(regressor_run, "regressor", "train_regressor.py")
    cfg, (v_r, v_d, v_f) = detector_runs(rgb_run, depth_run, fusion_run, rc_g, passes)
    body = smpl.load(cfg.body_model)
    params = PredictParams(rgb=v_r, depth=v_d, fusion=v_f, regressor=v_g, body=body, config=cfg)
    meta = {"runs": {k: str(Path(r).resolve()) for k, r in
                     (("rgb", rgb_run), ("depth", depth_run), ("fusion", fusion_run), ("regressor", regressor_run))}}
    save_bundle(params, out, dtype, meta)
    load_bundle(out, body)  # the written file checks out against the config's networks
    return Path(out)


SETTINGS = ("passes", "plane_below", "plane_stride", "fg_height", "fg_box_scale", "fg_min_fraction", "crop_padding",
            "regressor_padding", "depth_window")  # the PredictConfig fields a bundle may change: not the networks'


def rebundle(base, out, regressor_run=None, settings: dict | None = None, dtype: str = "float16") -> Path:
    """The bundle `base` (a shipped name or a bundle path) -> a bundle at `out` with the last
    checkpoint of the regressor run `regressor_run` in place of its regressor (the config's
    regressor fields, architecture, heatmap size and width, confidence scale and body model,
    from the run), and/or `settings` (`SETTINGS` fields, e.g. the validation sweeps' choices)
    in its config. The detectors and the fusion score are `base`'s; re-saving float16 weights
    as float16 is exact. `meta` keeps `base`'s runs and adds what changed."""
    old = load_pretrained(base)
    settings = dict(settings or {})
    bad = sorted(set(settings) - set(SETTINGS))
    if bad:
        raise ValueError(f"rebundle: {bad} cannot be changed in a bundle (they shape its networks); settable: "
                         f"{list(SETTINGS)}")
    fields = {}
    for k, v in settings.items():
        kind = type(getattr(old.config, k))
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ValueError(f"rebundle: {k} must be a finite number, got {v!r}")
        if kind is int and float(v) != int(v):
            raise ValueError(f"rebundle: {k} takes a whole number, got {v!r}")
        fields[k] = kind(v)
    if "passes" in fields and fields["passes"] not in (1, 2):
        raise ValueError(f"rebundle: passes must be 1 or 2, got {fields['passes']}")
    meta = bundle_meta(base)
    runs = dict(meta.get("runs", {})) if isinstance(meta.get("runs"), dict) else {}
    regressor, body = old.regressor, old.body
    if regressor_run is not None:
        rc_g, regressor = read_run(regressor_run, "regressor", "train_regressor.py")
        fields.update(_regressor_fields(rc_g))
        runs["regressor"] = str(Path(regressor_run).resolve())
    cfg = dataclasses.replace(old.config, **fields)
    if cfg.body_model != old.config.body_model:
        body = smpl.load(cfg.body_model)
    params = PredictParams(rgb=old.rgb, depth=old.depth, fusion=old.fusion, regressor=regressor, body=body, config=cfg)
    save_bundle(params, out, dtype, {**meta, "runs": runs, "from": str(base),
                                     "settings": {**meta.get("settings", {}), **{k: fields[k] for k in settings}}})
    load_bundle(out, body)  # the written file checks out against the config's networks
    return Path(out)


def bundle_folder(out, runs=None, rgb=None, depth=None, fusion=None, regressor=None, dtype: str = "float16",
                  passes: int | None = None, from_bundle=None, settings: dict | None = None
                  ) -> tuple[Path, PredictParams]:
    """`patient-jax bundle`: the four runs (each given, else `runs/<name>`) -> a bundle at `out`;
    or, with `from_bundle`, that bundle's detectors and fusion, with the `regressor` run if given
    and `settings` (`rebundle`). Returns the path and what `load_bundle` reads back from it."""
    settings = dict(settings or {})
    if passes is not None:
        settings["passes"] = passes
    if from_bundle is not None:
        clash = [k for k, v in (("runs", runs), ("rgb", rgb), ("depth", depth), ("fusion", fusion)) if v]
        if clash:
            raise ValueError(f"bundle: --from takes the detectors and the fusion score from {from_bundle}; "
                             f"--{' --'.join(clash)} cannot be given with it (only --regressor, --tuned, --passes)")
        path = rebundle(from_bundle, out, regressor, settings, dtype)
        return path, load_bundle(path)
    if set(settings) - {"passes"}:
        raise ValueError("bundle: --tuned needs --from BUNDLE (the sweeps were made with a bundle's weights)")
    given = {"rgb": rgb, "depth": depth, "fusion": fusion, "regressor": regressor}
    paths = {k: v or (str(Path(runs) / k) if runs else None) for k, v in given.items()}
    missing = [k for k, v in paths.items() if not v]
    if missing:
        raise ValueError(f"bundle: no run given for {missing}; pass --runs DIR (with rgb/, depth/, fusion/, "
                         f"regressor/) or --{' --'.join(missing)}")
    path = bundle_runs(paths["rgb"], paths["depth"], paths["fusion"], paths["regressor"], out, dtype,
                       int(settings.get("passes", 2)))
    return path, load_bundle(path)
