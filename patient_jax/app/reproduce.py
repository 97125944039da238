"""Every experiment behind RESULTS.md, from nothing, in order; run it again to go on.

    python experiments/reproduce.py --out out/repro            # about 8.3 h on a 2-core CPU (from a clone's root)
    python experiments/reproduce.py --out out/repro --list     # the plan, and what is done

The steps of the paper plan (all on synthetic data, rendered here; `--plan shipped` and
`--plan refine` are the shipped weights' and refine's):
1. data: `patient-jax synth-slp` renders the shipped weights' data into `OUT/slp` (the
   randomised training subjects 1-80 and validation split 81-90, 6 frames each under the
   three covers; the fixed-lab danaLab test split 91-102, simLab and heldoutLab) and as many
   unlabeled randomised training scenes again (`OUT/slp_unlabeled`, another seed) for SimSiam;
2. the finder's box errors on validation (the training crops' jitter);
3. SimSiam on the detector's depth crops of patients, for each of `SSL_CROPS` (the same
   `SSL_STEPS`), each with its k-NN probe on the validation crops; the largest is the depth
   detector's backbone;
4. the working recipe's `cpu` detectors (spatial cross-entropy, the table-referenced depth
   input with depth augmentation, the crop jitter, 64 x 64), the fusion score on validation
   crops neither detector saw, the detectors' errors on validation, then the full-epoch
   regressor (`shipped` config: 332,800 pairs) with the measured input noise and, for the
   ablation, on clean heatmaps (`regressor_noaug`);
5. Table 3: the depth detector fine-tuned on each of `SCARCE_FRACTIONS` of the training
   labels (the same `SCARCE_STEPS`) from scratch and from each SimSiam backbone, at the scarcest
   on more label draws (`SCARCE_SEEDS`) from scratch and from the largest backbone, then the
   views' ablation: SimSiam on the largest amount with views that keep left and right
   (`SSL_KEEP`), fine-tuned the same way;
6. `evaluate.py` on the runs and the test splits, then `REPORT.md`: the machine, each step's
   command, commit and wall time, and the tables.

`--part` runs one of four parts of the paper plan from nothing (`plan_parts`), each within
3 h on the 2-core CPU: `small_ssl`, `scratch`, `tables`, `large_ssl`; together they make every
figure.

A step that finished is skipped (a marker in `OUT/steps/`). A training step that was cut off
resumes from its last checkpoint (the training loop's own resume); a data chunk that was
cut off is rendered again. Each step logs to `OUT/logs/<step>.log`. `--only` runs the named
steps (and redoes them when `--force` is given).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
from tqdm import tqdm

ROOT = Path.cwd()  # the steps run here (a clone's root when `git` can tell the commit)

# Table 3's unlabeled amounts, in depth crops (a frame under one cover; 0 = from scratch is the
# first row): a quarter of the 1,440 labelled training crops, all of them (labels unread), and
# those with as many unlabeled renders again (`_unlabeled_steps`)
SSL_CROPS = (360, 1440, 2880)
SSL_STEPS = 1500  # every SimSiam run the same steps: its loss falls from about step 300 (RESULTS.md)
SCARCE_FRACTIONS = (0.1, 0.01)  # of the 1,440 training crops: 144 and 14 labelled crops
# the same for every fine-tune of a fraction: the shortest of 500, 1,500 and 3,000 steps after which the
# scratch fine-tune's last validation error fell by less than 1 px (one evaluation's wobble) on the
# next length (RESULTS.md, at 02016dd: 10% 21.5 -> 13.1 -> 11.1 px, 1% 33.5 -> 29.0 -> 28.3 px)
SCARCE_STEPS = {0.1: 3000, 0.01: 1500}
# Table 3's label draws (the config's `seed`: which crops are labelled, and the training's keys): seed 0
# for every fine-tune, and these as well at the scarcest fraction, from scratch and from the largest
# backbone, whose difference there is smaller than one draw's (RESULTS.md, validation at 02016dd: 28.95
# and 23.03 px from scratch on draws 0 and 1)
SCARCE_SEEDS = (1, 2)
SCARCE_BATCH = 32  # the cpu config's; a fraction with fewer labelled crops takes them all as its batch
# Table 3's ablation of the views (RESULTS.md: the default views, mirrored with 0.5 and cut from
# 20-100% of the crop, teach invariance to a mirror and to position, which a keypoint detector
# must keep): SimSiam on the largest amount again with views that keep left and right and cover
# at least half the crop (`ssl_<n>_keep`), fine-tuned like the others
SSL_KEEP = ("flip_prob=0", "crop_scale_min=0.5")


@dataclasses.dataclass(frozen=True)
class Step:
    name: str
    argv: tuple  # after `python`
    what: str
    minutes: float  # the expected wall time on the 2-core CPU (for --list)


def _helpers(out: Path):
    slp, runs = str(out / "slp"), out / "runs"
    cli = ("-m", "patient_jax.app.cli", "synth-slp", "--out", slp)
    data = f"data_root={slp}"

    def train(task, wd, *sets, on_slp=True, config="cpu"):
        """`python -m patient_jax.train <task>` (the same run as `experiments/<script>.py`)."""
        sets = (data, *sets) if on_slp else sets
        return ("-m", "patient_jax.train", task, "--config", config, "--workdir", str(runs / wd), "--no-progress",
                *[a for s in sets for a in ("--set", s)])

    return slp, runs, cli, train


def _data_steps(cli) -> list[Step]:
    return [
        Step("data_test", (*cli, "--subjects", "91-102", "--frames", "6"), "danaLab test split: 216 frames", 3),
        Step("data_val", (*cli, "--subjects", "81-90", "--frames", "6"),
             "danaLab validation split (every choice made in training): 180 frames", 3),
        *[Step(f"data_train_{i}", (*cli, "--subjects", f"{lo}-{lo + 9}", "--frames", "12"),
               f"danaLab training subjects {lo}-{lo + 9}: 360 frames", 4) for i, lo in enumerate((1, 11, 21), 1)]]


SHIPPED_TRAIN = (1, 80, 6)  # the shipped weights' training subjects (first, last) and frames per subject


def _shipped_data_steps(out: Path, folder: str = "slp_shipped") -> list[Step]:
    """The shipped weights' data under `OUT/<folder>`: the randomised training domain
    (`synth-slp --scenes random`) for the training subjects (in chunks of 10 subjects) and
    the validation split; the fixed labs danaLab (test split), simLab and the held-out domain
    (heldoutLab) for the final figures only. The paper plan renders the same into `OUT/slp`."""
    cli = ("-m", "patient_jax.app.cli", "synth-slp", "--out", str(out / folder))
    first, last, frames = SHIPPED_TRAIN
    return [
        *[Step(f"data_train_{lo}", (*cli, "--scenes", "random", "--subjects", f"{lo}-{min(lo + 9, last)}", "--frames",
                                    str(frames)),
               f"randomised training subjects {lo}-{min(lo + 9, last)}: {30 * frames} frames", 2)  # 0.6-1.0 min each in out/repro24
          for lo in range(first, last + 1, 10)],
        Step("data_val", (*cli, "--scenes", "random", "--subjects", "81-90", "--frames", "6"),
             "randomised validation split (every choice made in training): 180 frames", 3),
        Step("data_test", (*cli, "--subjects", "91-102", "--frames", "6"), "danaLab test split (fixed lab): 216 frames",
             4),
        Step("data_simlab", (*cli, "--lab", "simLab", "--subjects", "7", "--frames", "6"),
             "the shifted domain (simLab, fixed): 126 frames", 2),
        Step("data_heldout", (*cli, "--lab", "heldoutLab", "--subjects", "7", "--frames", "6"),
             "the held-out domain (heldoutLab, outside the training ranges): 126 frames", 2)]


# predict's settings swept on the validation split, one after the other: each sweep runs with the
# bundle that holds the choices before it (coordinate descent), and its choice goes into the next bundle
TUNED = (("passes", "1,2"), ("plane_below", "0.1,0.2,0.3,0.5"))
SHIPPED_FILE = "synthetic-small-tuned.npz"  # the plan's last bundle: copied into the package as synthetic-small.npz


def _tune_steps(out: Path, sh: Path, slp: Path) -> list[Step]:
    steps, weights = [], sh / "synthetic-small.npz"
    for i, (field, values) in enumerate(TUNED):
        tuned = sh / (SHIPPED_FILE if i == len(TUNED) - 1 else f"synthetic-small-{field}.npz")
        steps += [Step(f"shipped_tune_{field}", ("experiments/tune_predict.py", "--out", str(out / "tune" / field),
                                                 "--weights", str(weights), "--data", str(slp), "--field", field,
                                                 "--values", values, "--no-progress"),
                       f"predict's {field} re-decided on the validation split, with "
                       + ("these weights" if i == 0 else "the choices before it in the bundle"), 8),
                  Step(f"shipped_tuned_{field}", ("-m", "patient_jax.app.cli", "bundle", "--from", str(weights),
                                                  "--tuned", str(out / "tune" / field / "sweep.json"), "--out",
                                                  str(tuned)),
                       f"the bundle with {field}'s choice in its config"
                       + (" (the file that ships)" if tuned.name == SHIPPED_FILE else ""), 1)]
        weights = tuned
    return steps


def plan_shipped(out: Path) -> list[Step]:
    """The shipped weights (`patient_jax/pretrained/synthetic-small.npz`): the `shipped`
    configs of the detectors, the fusion score and the small regressor on the randomised
    training domain, `patient-jax bundle` of the four runs, predict's settings swept on the
    validation split and set in the bundle (`SHIPPED_FILE`, copied into the package by hand as
    synthetic-small.npz), then the final figures with it."""
    _, runs, _, train = _helpers(out)
    slp = out / "slp_shipped"

    def train(task, wd, *sets, on_slp=True, config="shipped", _t=train):
        return _t(task, wd, *((f"data_root={slp}",) if on_slp else ()), *sets, on_slp=False, config=config)
    sh = runs / "shipped"
    finder, errors = out / "finder", out / "detector_errors"
    jitter = f"crop_jitter={finder / 'finder_errors.json'}"
    v1 = "init=synthetic-small-v1"  # the detectors are fine-tuned from the first shipped weights (in the package)
    return [
        *_shipped_data_steps(out),
        Step("shipped_finder", ("-m", "patient_jax.evaluate.finder", "--data", str(slp), "--out", str(finder)),
             "the patient finder's box errors on the validation split (the crops' jitter)", 1),
        Step("shipped_rgb", train("keypoints", "shipped/rgb", "modality=rgb", jitter, v1),
             "shipped RGB detector: v1's, fine-tuned 400 steps (W18-small, 96 x 96, cross-entropy, the finder's "
             "crop jitter)", 13),
        Step("shipped_depth", train("keypoints", "shipped/depth", "modality=depth", jitter, v1),
             "shipped depth detector: v1's, fine-tuned 400 steps on the height above the table and validity (v1's "
             "stem widened), depth augmentation", 13),
        Step("shipped_fusion", train("fusion", "shipped/fusion", f"rgb_run={sh / 'rgb'}",
                                     f"depth_run={sh / 'depth'}"),
             "shipped fusion score (on validation crops neither detector was trained on)", 8),
        Step("shipped_errors", ("-m", "patient_jax.evaluate.detector_errors", "--runs", str(sh), "--data", str(slp),
                                "--out", str(errors)),
             "the detectors' fused errors and confidences on the validation split (the regressor's noise)", 3),
        Step("shipped_regressor", train("regressor", "shipped/regressor", f"noise_from={errors / 'detector_errors.npz'}",
                                        on_slp=False),
             "shipped mesh regressor (half-width ResNet-18, 332,800 pairs, the measured noise)", 85),
        Step("shipped_bundle", ("-m", "patient_jax.app.cli", "bundle", "--runs", str(sh), "--out",
                                str(sh / "synthetic-small.npz")), "the four runs as one float16 bundle", 1),
        *_tune_steps(out, sh, slp),
        *[Step(f"shipped_eval_{lab}", ("-m", "patient_jax.app.cli", "quickstart", "--weights",
                                        str(sh / SHIPPED_FILE), "--data", str(slp), "--lab", lab,
                                        "--subjects", subjects, "--no-refine", "--out", str(out / "card" / lab)),
               f"the final figures on {what} (evaluated once; predict alone, no refine)", 3)
          for lab, subjects, what in (("danaLab", "91-102", "the danaLab test split"),
                                      ("simLab", "1-7", "simLab"), ("heldoutLab", "1-7", "the held-out domain"))],
    ]


# refine's re-decision (issue 23), one field at a time on the validation split, by the isocentering error
REFINE_SWEEPS = (("surfaces", "head,height"), ("orientations", "1,2,4"), ("flips", "1,0"), ("w_contact", "0,0.02,0.1"),
                 ("cover_window", "1,2,4"), ("estimate_thickness", "0,1"), ("steps", "60,100"),
                 ("pose_cover", "20,100,300,1000"), ("w_pose", "0.05,0.2"), ("w_cover_rest", "0,0.2,0.5"),
                 ("w_sink", "0,0.03,0.1,0.3,1"), ("betas_cover", "0,10,100,1000"), ("select_on_pose", "1,0"),
                 ("table_gradient", "all,limbs,limbs_transl"), ("w_facing", "0,0.1,0.3,1"), ("w_table", "0.05,0,0.01"),
                 ("w_free_space", "0.005,0.02,0.05"), ("w_free_head", "0,0.005,0.01,0.02,0.05"),
                 ("free_head_window", "2,4,8,12"), ("free_head_facing", "-1,0,0.3,0.6"),
                 ("free_head_reach", "0,0.02,0.05,0.1"),
                 ("w_outline", "0,0.1,0.3,1"), ("w_outline_head", "0,0.1,0.3,1,3"),
                 ("start_margin", "0,0.05,0.1,0.2,0.4"), ("turn_margin", "0,0.1,0.2,0.3,0.5"), ("lift_start", "0,0.5,1"))


def plan_refine(out: Path) -> list[Step]:
    """`refine` under covers with the shipped weights (`synthetic-small`): the surface head's
    frames (their own seeds: training subjects in the fixed lab and the randomised domain, the
    validation split with empty-table frames), the head (`train_surface.py`, copied into the
    package by hand as `surface-small.npz`), the facing head's frames and the head
    (`train_facing.py`, copied by hand as `facing-small.npz`), `refine`'s settings swept on the validation frames
    (`REFINE_SWEEPS`; the choices go into `RefineConfig`'s defaults by hand), then the study once
    (`evaluate_isocenter.py`: 40 held-out patients x 3 covers)."""
    _, runs, _, train = _helpers(out)
    cli = ("-m", "patient_jax.app.cli", "synth-slp")
    tr, val, fa = out / "surface" / "train", out / "surface" / "val", out / "facing" / "train"
    return [
        Step("surface_data_val", (*cli, "--out", str(val), "--subjects", "81-90", "--frames", "2", "--seed", "7072",
                                  "--batch", "2", "--empty"),
             "validation frames for the head and refine (danaLab 81-90, 2 poses, empty-table frames): 60 frames", 2),
        Step("surface_data_lab", (*cli, "--out", str(tr), "--subjects", "1-40", "--frames", "1", "--seed", "7071",
                                  "--batch", "1"), "the head's training frames, fixed lab (subjects 1-40): 120", 3),
        Step("surface_data_random", (*cli, "--out", str(tr), "--subjects", "41-80", "--frames", "1", "--seed", "7071",
                                     "--batch", "1", "--scenes", "random"),
             "the head's training frames, randomised scenes (subjects 41-80): 120", 3),
        Step("surface_head", train("surface", "surface", f"data_root={tr}", f"val_root={val}", on_slp=False,
                                   config="shipped"),
             "the surface head (body, cover, other on refine's grid), evaluated on the validation frames", 5),
        Step("facing_data_lab", (*cli, "--out", str(fa), "--subjects", "1-40", "--frames", "8", "--seed", "7081"),
             "the facing head's training frames, fixed lab (subjects 1-40): 960", 4),
        Step("facing_data_random", (*cli, "--out", str(fa), "--subjects", "41-80", "--frames", "8", "--seed", "7081",
                                    "--scenes", "random"),
             "the facing head's training frames, randomised scenes (subjects 41-80): 960", 4),
        Step("facing_head", train("facing", "facing", f"data_root={fa}", f"val_root={val}", on_slp=False,
                                  config="shipped"),
             "the facing head (which way the head faces, from a crop around it), evaluated on the validation "
             "frames", 5),
        Step("refine_tune", ("experiments/tune_refine.py", "--out", str(out / "tune_refine"), "--data", str(val),
                             "--frames", "2", "--tie", "0.5", "--no-progress",
                             *[a for f, v in REFINE_SWEEPS for a in ("--sweep", f"{f}={v}")]),
             "refine's settings on the validation frames, by the isocentering error, among those no worse than "
             "predict on every mesh metric under every cover", 80),
        Step("refine_study", ("experiments/evaluate_isocenter.py", "--out", str(out / "isocenter"), "--no-progress"),
             "the study, once: 40 held-out patients x 3 covers, predict against predict + refine", 8),
    ]


UNLABELED_SEED = 1  # the unlabeled renders' seed (the labelled tree's is 0): other poses, beds, rooms and sensors


def _unlabeled_steps(out: Path) -> list[Step]:
    """More randomised training scenes, under `OUT/slp_unlabeled`, for SimSiam only (its labels
    are never read: the crops' boxes come from the same crop function as the detector's)."""
    cli = ("-m", "patient_jax.app.cli", "synth-slp", "--out", str(out / "slp_unlabeled"))
    first, last, frames = SHIPPED_TRAIN
    return [Step(f"unlabeled_{lo}", (*cli, "--scenes", "random", "--seed", str(UNLABELED_SEED), "--subjects",
                                     f"{lo}-{min(lo + 9, last)}", "--frames", str(frames)),
                 f"unlabeled randomised scenes, training subjects {lo}-{min(lo + 9, last)} (seed {UNLABELED_SEED}): "
                 f"{30 * frames} frames", 2)  # 0.9-1.6 min each in out/repro24
            for lo in range(first, last + 1, 10)]


def plan(out: Path) -> list[Step]:
    """The paper's experiments with the working recipe (the `cpu` configs): the randomised
    training domain and validation split of the shipped weights (`OUT/slp`), more unlabeled
    renders (`OUT/slp_unlabeled`), the finder's crop jitter, SimSiam on the detector's depth
    crops for each of `SSL_CROPS` (the largest is the depth detector's backbone), the two
    detectors, the fusion score, the full-epoch regressor with and without input
    augmentation, Table 3's fine-tunes on each of `SCARCE_FRACTIONS` of the labels with the
    views' ablation (`SSL_KEEP`), and the tables."""
    slp, runs, _, train = _helpers(out)
    finder, errors = out / "finder", out / "detector_errors"
    jitter = f"crop_jitter={finder / 'finder_errors.json'}"
    unlabeled = out / "slp_unlabeled"
    steps = [
        *_shipped_data_steps(out, "slp"),
        *_unlabeled_steps(out),
        Step("finder", ("-m", "patient_jax.evaluate.finder", "--data", slp, "--out", str(finder)),
             "the patient finder's box errors on the validation split (the crops' jitter)", 1),
    ]
    n_labelled = 3 * (SHIPPED_TRAIN[1] - SHIPPED_TRAIN[0] + 1) * SHIPPED_TRAIN[2]
    for n in SSL_CROPS:
        extra = (f"unlabeled_root={unlabeled}",) if n > n_labelled else ()
        steps.append(Step(f"ssl_{n}", train("simsiam", f"ssl/ssl_{n}", f"num_frames={n}", f"steps={SSL_STEPS}", *extra),
                          f"SimSiam on {n} unlabeled depth crops of patients, {SSL_STEPS} steps, its k-NN probe on "
                          "the validation crops", 30))
    backbone = runs / "ssl" / f"ssl_{max(SSL_CROPS)}"
    steps += [
        Step("depth", train("keypoints", "depth", "modality=depth", jitter, f"init={backbone}"),
             f"depth detector from the SimSiam backbone of {max(SSL_CROPS)} crops", 16),
        Step("rgb", train("keypoints", "rgb", "modality=rgb", jitter), "RGB detector", 16),
        Step("fusion", train("fusion", "fusion", f"rgb_run={runs / 'rgb'}", f"depth_run={runs / 'depth'}"),
             "the fusion score (both detectors frozen; validation crops neither was trained on)", 5),
        Step("errors", ("-m", "patient_jax.evaluate.detector_errors", "--runs", str(runs), "--data", slp, "--out",
                        str(errors), "--no-progress"),
             "the detectors' fused errors on the validation split (the regressor's input noise)", 2),
        Step("regressor", train("regressor", "regressor", f"noise_from={errors / 'detector_errors.npz'}",
                                on_slp=False, config="shipped"),
             "mesh regressor: one full epoch of synthetic pairs (332,800), the measured input noise", 35),
        Step("regressor_noaug", train("regressor", "regressor_noaug", "augment=false", on_slp=False,
                                      config="shipped"),
             "ablation: the same regressor on clean heatmaps (no input augmentation)", 35),  # 31.6 min alone
    ]
    def scarce(frac, name, seed=0):  # name: an ssl/ run, or "" (from scratch); seed: the label draw
        # a batch of at most the labelled crops (1%: 14 of the 1,440, every one a step)
        labelled = max(1, int(round(frac * n_labelled)))
        batch = (f"batch_size={labelled}",) if labelled < SCARCE_BATCH else ()
        init = (*batch, f"init={runs / 'ssl' / name}") if name else batch
        init = (*init, f"seed={seed}") if seed else init
        tag = (name.removeprefix("ssl_") if name else "0") + (f"_seed{seed}" if seed else "")
        return Step(f"scarce_{_pct(frac)}_{tag}",
                    train("keypoints", f"table3/scarce_{_pct(frac)}_{tag}", "modality=depth", jitter,
                          f"label_fraction={frac}", f"steps={SCARCE_STEPS[frac]}", "eval_every=250",
                          "checkpoint_every=250", *init),
                    f"Table 3: depth detector on {_pct(frac)}% of the labels, {SCARCE_STEPS[frac]} steps, "
                    + (f"from {name}" if name else "from scratch") + (f", label draw {seed}" if seed else ""),
                    # out/repro52_{scratch,large_ssl}'s runs, alone on the CPU: 0.42 s a step at 10% (batch
                    # 32), 0.23-0.29 s at 1% (batch 14), an evaluation and a checkpoint every 250 steps
                    # included, and 1.5 min of start and compiles
                    round(SCARCE_STEPS[frac] * (0.45 if labelled >= SCARCE_BATCH else 0.3) / 60 + 1.5))

    steps += [scarce(frac, f"ssl_{n}" if n else "") for frac in SCARCE_FRACTIONS for n in (0, *SSL_CROPS)]
    steps += [scarce(min(SCARCE_FRACTIONS), name, seed) for name in ("", f"ssl_{max(SSL_CROPS)}")
              for seed in SCARCE_SEEDS]
    keep = f"ssl_{max(SSL_CROPS)}_keep"
    steps.append(Step(keep, train("simsiam", f"ssl/{keep}", f"num_frames={max(SSL_CROPS)}", f"steps={SSL_STEPS}",
                                  f"unlabeled_root={unlabeled}", *SSL_KEEP),
                      f"Table 3's ablation: SimSiam on {max(SSL_CROPS)} crops with views that keep left and right "
                      "(not mirrored, 50-100% of the crop), its k-NN probe", 30))
    steps += [scarce(frac, keep) for frac in SCARCE_FRACTIONS]
    steps.append(Step("evaluate", ("-m", "patient_jax.evaluate.paper", "--runs", str(runs), "--data", slp, "--out",
                                   str(out / "eval")),
                      "evaluate.py: every table and picture", 6))
    return steps


def plan_parts(out: Path) -> dict[str, list[str]]:
    """The paper plan in parts (`--part`), each of which runs from nothing into its own `OUT`:
    the steps it trains and evaluates, after the data and measurements they read, rendered and
    measured again (the renders are deterministic). The plan takes about 8.3 h on the 2-core
    CPU; the parts about 2.0, 0.9, 2.1 and 2.3 h there (scratch and large_ssl measured at
    e4c62b1, tables at 02016dd, small_ssl from those step times), each within a 3 h session
    that keeps nothing between sessions.
    `small_ssl`: Table 3's rows from the smaller SimSiam runs; `scratch`: Table 3's rows from
    scratch, on every label draw; `tables`: the largest SimSiam run, the detectors, the fusion
    score and both regressors, for Tables 1, 2A, 4, 2B and the regressor alone; `large_ssl`:
    Table 3's rows from the largest SimSiam run (on every label draw) and its views' ablation.
    Together they cover the plan; `evaluate.paper --merge-table3` joins the Table 3 rows of
    `small_ssl`, `scratch` and `large_ssl` (their `eval/table3.json`) into one table."""
    names = [s.name for s in plan(out)]
    data = [n for n in names if n.startswith("data_") and n not in ("data_simlab", "data_heldout")]
    unlabeled = [n for n in names if n.startswith("unlabeled_")]
    big = f"ssl_{max(SSL_CROPS)}"
    small = [f"ssl_{n}" for n in SSL_CROPS if n != max(SSL_CROPS)]

    def fine(*ssl):  # Table 3's fine-tunes from these SimSiam runs ("" = from scratch): scarce_<pct>_<tag>
        tags = {n.removeprefix("ssl_") or "0" for n in ssl}
        return [n for n in names
                if n.startswith("scarce_") and re.sub(r"_seed\d+$", "", n.split("_", 2)[2]) in tags]
    parts = {"small_ssl": [*data, "finder", *small, *fine(*small), "evaluate"],
             "scratch": [*data, "finder", *fine(""), "evaluate"],
             "tables": [*data, "data_simlab", "data_heldout", *unlabeled, "finder", big, "depth", "rgb", "fusion",
                        "errors", "regressor", "regressor_noaug", "evaluate"],
             "large_ssl": [*data, *unlabeled, "finder", big, f"{big}_keep", *fine(big, f"{big}_keep"), "evaluate"]}
    return {k: [n for n in names if n in v] for k, v in parts.items()}  # in the plan's order


def _pct(frac: float) -> str:
    """A label fraction as the run names write it: 0.1 -> "10", 0.01 -> "1"."""
    return f"{100 * frac:g}"


def _commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _marker(out: Path, step: Step) -> Path:
    return out / "steps" / f"{step.name}.json"


def run_step(out: Path, step: Step) -> dict:
    log = out / "logs" / f"{step.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, *step.argv]
    commit = _commit()  # the code the step starts with
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
    wall = time.perf_counter() - t0
    if rc:
        tail = log.read_text().splitlines()[-25:]
        raise RuntimeError(f"step {step.name} failed (exit {rc}) after {wall:.0f} s; the end of {log}:\n"
                           + "\n".join(tail))
    rec = {"step": step.name, "what": step.what, "command": "python " + " ".join(step.argv), "wall_s": wall,
           "commit": commit, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    m = _marker(out, step)
    m.parent.mkdir(parents=True, exist_ok=True)
    m.write_text(json.dumps(rec, indent=2))
    return rec


def machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "backend": jax.default_backend(), "processor": platform.processor()}


def _md_file(path: Path) -> str:
    if not path.is_file():
        return f"({path.name} not written)\n"
    text = path.read_text().splitlines()
    return "\n".join(("#" + line) if line.startswith("#") else line for line in text) + "\n"


PLANS = {"paper": "plan", "shipped": "plan_shipped", "refine": "plan_refine"}  # by name (tests replace them)
REPORTS = {"paper": "REPORT.md", "shipped": "REPORT_shipped.md", "refine": "REPORT_refine.md"}
TABLES = {"paper": ("table1_2a", "table4", "table2b", "regressor", "table3"), "shipped": (), "refine": ()}
PART_TABLES = {"small_ssl": ("table3",), "tables": ("table1_2a", "table4", "table2b", "regressor"),
               "scratch": ("table3",), "large_ssl": ("table3",)}  # what each part's evaluate writes (`plan_parts`)


def write_report(out: Path, steps: list[Step], name: str = "REPORT.md",
                 tables=("table1_2a", "table4", "table2b", "regressor", "table3"), part: str | None = None) -> Path:
    """`OUT/REPORT.md` and `OUT/timings.json`: the machine, each step's command, commit and
    wall time, then evaluate.py's tables as it wrote them."""
    recs = [json.loads(_marker(out, s).read_text()) for s in steps if _marker(out, s).is_file()]
    total = sum(r["wall_s"] for r in recs)
    info = machine()
    timings = out / name.replace("REPORT", "timings").replace(".md", ".json")
    timings.write_text(json.dumps({"machine": info, "steps": recs, "total_s": total}, indent=2))
    lines = ["# patient-jax: the reproduced experiments (synthetic data only)", "",
             "**Every figure here is on synthetic SLP-layout scenes rendered by `patient-jax synth-slp` and "
             "synthetic pairs, not on real SLP or patients.**", "",
             f"Made by `python experiments/reproduce.py --out {str(out).replace(str(ROOT) + '/', '')}"
             + ("" if name == "REPORT.md" else f" --plan {name[len('REPORT_'):-3]}")
             + ("" if part is None else f" --part {part}") + "`"
             + ("" if part is None else f" (the paper plan's part {part}: its steps from nothing)") + ".", "",
             f"Machine: {info['platform']}, {info['cpus']} CPUs, Python {info['python']}, jax {info['jax']} "
             f"({info['backend']}).", "",
             "| step | what | wall time | commit | command |", "|---|---|---|---|---|"]
    for r in recs:
        lines.append(f"| {r['step']} | {r['what']} | {r['wall_s'] / 60:.1f} min | {r['commit']} | "
                     f"`{r['command'].replace(str(ROOT) + '/', '')}` |")
    lines += [f"| all | | {total / 60:.1f} min | | |", ""]
    ev = out / "eval"
    for table in tables:
        lines.append(_md_file(ev / f"{table}.md"))
    path = out / name
    path.write_text("\n".join(lines))
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/repro", help="where the data, runs, evaluation and report go")
    p.add_argument("--plan", choices=sorted(PLANS), default="paper",
                   help="paper: every experiment behind RESULTS.md; shipped: the weights inside the package; "
                        "refine: the surface head, refine's settings and the isocentering study")
    p.add_argument("--list", action="store_true", help="print the plan and what is done, run nothing")
    p.add_argument("--only", nargs="+", default=None, metavar="STEP", help="run these steps only")
    p.add_argument("--force", action="store_true", help="with --only: redo the steps even when done")
    p.add_argument("--part", default=None, metavar="PART",
                   help="the paper plan's part (small_ssl, scratch, tables or large_ssl; `plan_parts`), from nothing "
                        "into its own --out")
    a = p.parse_args(argv)
    out = Path(a.out).absolute()
    steps = globals()[PLANS[a.plan]](out)
    names = [s.name for s in steps]
    if a.part is not None:
        parts = plan_parts(out) if a.plan == "paper" else {}
        if a.part not in parts or a.only:
            print(f"reproduce: --part takes one of {sorted(parts)} with the paper plan and no --only, got "
                  f"{a.part!r}" + (" with --only" if a.only else ""), file=sys.stderr)
            return 2
        steps = [s for s in steps if s.name in parts[a.part]]
        names = [s.name for s in steps]
    if a.only:
        bad = [n for n in a.only if n not in names]
        if bad:
            print(f"reproduce: unknown steps {bad}; the steps are {names}", file=sys.stderr)
            return 2
    if a.force and not a.only:
        print("reproduce: --force needs --only (it redoes the named steps)", file=sys.stderr)
        return 2
    if a.list:
        width = max(len(n) for n in names)
        for s in steps:
            state = "done" if _marker(out, s).is_file() else "to do"
            print(f"{s.name:{width}s} {state:6s} ~{s.minutes:4.0f} min  {s.what}")
        print(f"expected in all: ~{sum(s.minutes for s in steps):.0f} min")
        return 0
    todo = [s for s in steps if (a.only is None or s.name in a.only)
            and (not _marker(out, s).is_file() or (a.force and a.only))]
    done = sum(_marker(out, s).is_file() for s in steps)
    print(f"reproduce: {done} of {len(steps)} steps done; {len(todo)} to run now into {out}")
    bar = tqdm(todo, desc="reproduce", unit="step")
    for s in bar:
        bar.set_postfix_str(s.name)
        try:
            rec = run_step(out, s)
        except RuntimeError as e:
            print(f"reproduce: {e}", file=sys.stderr)
            return 1
        tqdm.write(f"{s.name}: done in {rec['wall_s'] / 60:.1f} min")
    tables = TABLES[a.plan] if a.part is None else PART_TABLES[a.part]
    report = write_report(out, steps, REPORTS[a.plan], tables, a.part)
    print(f"reproduce: -> {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
