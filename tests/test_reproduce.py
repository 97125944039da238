"""experiments/reproduce.py: its plan runs in dependency order, and its driver skips finished
steps, stops at a failing one, goes on from there when run again, and writes the report."""

from pathlib import Path

from experiment_checks import script


def _sets(step):
    a = list(step.argv)
    return dict(a[i + 1].split("=", 1) for i in range(len(a) - 1) if a[i] == "--set")


def test_plan_runs_every_step_after_what_it_reads(tmp_path):
    rp = script("reproduce")
    steps = rp.plan(tmp_path)
    names = [s.name for s in steps]
    assert len(set(names)) == len(names) and names[-1] == "evaluate"
    slp, unlabeled = str(tmp_path / "slp"), str(tmp_path / "slp_unlabeled")
    made = set()  # run folders and measured files written so far
    rendered = set()
    for s in steps:
        a = list(s.argv)
        if "synth-slp" in a:
            assert not made, f"{s.name}: data rendered after training began"
            rendered.add(a[a.index("--out") + 1])
            # training and validation subjects from the randomised domain, the test sets from the fixed labs
            subjects = a[a.index("--subjects") + 1]
            assert ("--scenes" in a) == (s.name.startswith(("data_train", "unlabeled")) or s.name == "data_val"), s.name
            if s.name.startswith("unlabeled"):
                assert a[a.index("--out") + 1] == unlabeled and a[a.index("--seed") + 1] != "0"
                assert int(subjects.split("-")[1]) <= 80  # training subjects only
            continue
        sets = _sets(s)
        for key in ("init", "rgb_run", "depth_run"):
            if key in sets:
                assert sets[key] in made, f"{s.name} reads {sets[key]} before it is made"
        for key in ("crop_jitter", "noise_from"):
            if key in sets:
                assert str(Path(sets[key]).parent) in made, f"{s.name} reads {sets[key]} before it is measured"
        if "unlabeled_root" in sets:
            assert sets["unlabeled_root"] == unlabeled and unlabeled in rendered
        if "--workdir" in a:
            wd = a[a.index("--workdir") + 1]
            assert wd not in made, f"{s.name}: a second run into {wd}"
            made.add(wd)
            assert a[a.index("--config") + 1] == ("shipped" if sets.get("noise_from") or s.name.startswith("regressor")
                                                  else "cpu")
        elif "--out" in a:
            made.add(a[a.index("--out") + 1])
        if "data_root" in sets:
            assert sets["data_root"] == slp
        if s.name in ("depth", "rgb") or s.name.startswith("scarce_"):
            assert "crop_jitter" in sets, f"{s.name}: trained without the finder's crop jitter"
    assert rendered == {slp, unlabeled}
    # SimSiam on every amount for the same steps; the largest reads the unlabeled renders and is the depth backbone
    big = f"ssl_{max(rp.SSL_CROPS)}"
    keep = _sets(steps[names.index(f"{big}_keep")])
    ssl = {s.name: _sets(s) for s in steps if s.name.startswith("ssl_") and not s.name.endswith("_keep")}
    assert [int(x["num_frames"]) for x in ssl.values()] == sorted(rp.SSL_CROPS) and len(rp.SSL_CROPS) >= 3
    assert len({x["steps"] for x in ssl.values()}) == 1 and int(rp.SSL_STEPS) >= 1000
    assert "unlabeled_root" in ssl[big] and sum("unlabeled_root" in x for x in ssl.values()) == 1
    assert _sets(steps[names.index("depth")])["init"].endswith(f"ssl/{big}")
    # the views' ablation: the largest SimSiam run again, unmirrored views of at least half the crop
    assert (keep.pop("flip_prob"), keep.pop("crop_scale_min")) == ("0", "0.5") and keep == ssl[big]
    assert "flip_prob" not in ssl[big] and "crop_scale_min" not in ssl[big]  # the cpu config's 0.5 and 0.2
    # Table 3: per label fraction, every fine-tune on the same scarce labels and steps, one from scratch
    # and one from each SimSiam backbone; the fractions include 10% and 1%
    assert set(rp.SCARCE_FRACTIONS) == {0.1, 0.01} == set(rp.SCARCE_STEPS)
    for frac in rp.SCARCE_FRACTIONS:
        every = [_sets(s) for s in steps if s.name.startswith(f"scarce_{rp._pct(frac)}_")]
        scarce = [x for x in every if "seed" not in x]  # label draw 0: every start
        assert len(scarce) == 2 + len(rp.SSL_CROPS)
        assert {(x["label_fraction"], x["steps"]) for x in every} == {(str(frac), str(rp.SCARCE_STEPS[frac]))}
        assert rp.SCARCE_STEPS[frac] >= 1500  # RESULTS.md: 500 steps had not converged
        assert sum("init" not in x for x in scarce) == 1
        # more label draws at the scarcest fraction only: scratch and the largest backbone on each, paired
        drawn = [x for x in every if "seed" in x]
        if frac != min(rp.SCARCE_FRACTIONS):
            assert drawn == []
        else:
            assert len(rp.SCARCE_SEEDS) >= 2 and 0 not in rp.SCARCE_SEEDS
            assert sorted((x["seed"], x.get("init", "")) for x in drawn) == sorted(
                (str(k), i) for k in rp.SCARCE_SEEDS for i in ("", str(tmp_path / "runs" / "ssl" / big)))
            scratch = next(x for x in scarce if "init" not in x)  # otherwise the same fine-tune
            assert all({k: v for k, v in x.items() if k not in ("seed", "init")} == scratch for x in drawn)
        # every fine-tune of a fraction the same batch: the cpu config's, or every labelled crop when fewer
        labelled = round(frac * 1440)
        assert {x.get("batch_size") for x in scarce} == {None if labelled >= rp.SCARCE_BATCH else str(labelled)}
        assert sorted(x["init"] for x in scarce if "init" in x) == sorted(
            str(tmp_path / "runs" / "ssl" / n) for n in (*ssl, f"{big}_keep"))
    # the regressor with and without input augmentation, otherwise the same run
    reg, noaug = (_sets(steps[names.index(n)]) for n in ("regressor", "regressor_noaug"))
    assert noaug.pop("augment") == "false" and "augment" not in reg
    assert reg.pop("noise_from").endswith("detector_errors.npz") and reg == noaug == {}
    assert names.index("errors") > names.index("fusion")


def _reads_and_writes(step):
    """The run folders, measurements and data roots a step reads, and the folder it writes."""
    a, sets = list(step.argv), _sets(step)
    reads = {sets[k] for k in ("init", "rgb_run", "depth_run", "data_root", "unlabeled_root") if k in sets}
    reads |= {str(Path(sets[k]).parent) for k in ("crop_jitter", "noise_from") if k in sets}
    reads |= {a[a.index(f) + 1] for f in ("--data", "--runs") if f in a}
    writes = a[a.index("--workdir") + 1] if "--workdir" in a else a[a.index("--out") + 1]
    return reads, writes


def test_the_parts_of_the_plan_cover_it_and_each_makes_what_it_reads(tmp_path):
    rp = script("reproduce")
    steps = rp.plan(tmp_path)
    names = [s.name for s in steps]
    parts = rp.plan_parts(tmp_path)
    assert set(parts) == {"small_ssl", "scratch", "tables", "large_ssl"}
    assert set().union(*parts.values()) == set(names)  # together, every step
    runs = str(tmp_path / "runs")
    for part, todo in parts.items():
        assert todo == [n for n in names if n in todo] and todo[-1] == "evaluate", part  # the plan's order
        made, rendered = {runs}, set()  # evaluate reads the runs folder: every run trained before it
        for s in (steps[names.index(n)] for n in todo):
            reads, writes = _reads_and_writes(s)
            if "synth-slp" in s.argv:
                rendered.add(writes)
                continue
            for r in reads:
                assert r in made or r in rendered, f"part {part}: {s.name} reads {r}, which the part does not make"
            made.add(writes)
        # every fine-tune of Table 3 in one part only
        assert all(sum(n in p for p in parts.values()) == 1 for n in todo if n.startswith("scarce_"))
        assert "data_test" in todo and "finder" in todo
    assert {n for n in parts["tables"] if not n.startswith(("data_", "unlabeled_"))} == {
        "finder", f"ssl_{max(rp.SSL_CROPS)}", "depth", "rgb", "fusion", "errors", "regressor", "regressor_noaug",
        "evaluate"}
    # each part's report lists the tables its evaluate writes: Table 3 where it fine-tunes, the rest where it
    # trains the detectors, and together the paper plan's tables
    assert set(rp.PART_TABLES) == set(parts)
    for part, todo in parts.items():
        assert ("table3" in rp.PART_TABLES[part]) == any(n.startswith("scarce_") for n in todo), part
        assert ("table1_2a" in rp.PART_TABLES[part]) == ("fusion" in todo), part
    assert sorted(set().union(*rp.PART_TABLES.values())) == sorted(rp.TABLES["paper"])


def test_the_shipped_plan_trains_on_randomised_scenes_measures_on_validation_and_evaluates_last(tmp_path):
    rp = script("reproduce")
    steps = rp.plan_shipped(tmp_path)
    names = [s.name for s in steps]
    assert len(set(names)) == len(names)
    slp = str(tmp_path / "slp_shipped")
    data = {s.name: list(s.argv) for s in steps if "synth-slp" in s.argv}
    for name, a in data.items():
        assert a[a.index("--out") + 1] == slp
        subjects = a[a.index("--subjects") + 1]
        # training and validation subjects from the randomised domain, the test sets from the fixed labs
        if name.startswith("data_train") or name == "data_val":
            assert a[a.index("--scenes") + 1] == "random", name
        else:
            assert "--scenes" not in a, name
        if name == "data_test":
            assert subjects == "91-102"
    first, last, _ = rp.SHIPPED_TRAIN
    assert (first, last) == (1, 80)
    train = [s for s in steps if "--workdir" in s.argv]
    assert [s.name for s in train] == ["shipped_rgb", "shipped_depth", "shipped_fusion", "shipped_regressor"]
    assert all(s.argv[s.argv.index("--config") + 1] == "shipped" for s in train)
    assert all(_sets(s).get("data_root", slp) == slp for s in train)
    wd = {s.name: s.argv[s.argv.index("--workdir") + 1] for s in train}
    f = _sets(steps[names.index("shipped_fusion")])
    assert f["rgb_run"] == wd["shipped_rgb"] and f["depth_run"] == wd["shipped_depth"]
    # the measured errors come before what reads them: the finder's before the detectors, theirs before the regressor
    finder = steps[names.index("shipped_finder")]
    jitter = _sets(steps[names.index("shipped_rgb")])["crop_jitter"]
    assert jitter == _sets(steps[names.index("shipped_depth")])["crop_jitter"]
    assert jitter.startswith(finder.argv[finder.argv.index("--out") + 1])
    assert names.index("shipped_finder") > max(names.index(n) for n in data)
    errors = steps[names.index("shipped_errors")]
    assert names.index("shipped_fusion") < names.index("shipped_errors") < names.index("shipped_regressor")
    assert _sets(steps[names.index("shipped_regressor")])["noise_from"].startswith(
        errors.argv[errors.argv.index("--out") + 1])
    b = steps[names.index("shipped_bundle")]
    runs = Path(b.argv[b.argv.index("--runs") + 1])
    assert {str(runs / k) for k in ("rgb", "depth", "fusion", "regressor")} == set(wd.values())
    # predict's settings re-decided with the new weights on the validation subjects, before the final figures
    tunes = [s for s in steps if s.name.startswith("shipped_tune_")]
    assert tunes and all(names.index(s.name) > names.index("shipped_bundle") for s in tunes)
    assert all(s.argv[s.argv.index("--data") + 1] == slp and "--subjects" not in s.argv for s in tunes)  # 81-90
    # one after the other: each sweep runs with the bundle that holds the choices before it, and
    # its choice goes into the next bundle; the last one ships, and the final figures are its
    weights = b.argv[b.argv.index("--out") + 1]
    for t in tunes:
        field = t.argv[t.argv.index("--field") + 1]
        tuned = steps[names.index(f"shipped_tuned_{field}")]
        assert names.index(tuned.name) == names.index(t.name) + 1
        assert t.argv[t.argv.index("--weights") + 1] == weights == tuned.argv[tuned.argv.index("--from") + 1]
        assert tuned.argv[tuned.argv.index("--tuned") + 1] == str(Path(t.argv[t.argv.index("--out") + 1]) / "sweep.json")
        weights = tuned.argv[tuned.argv.index("--out") + 1]
    shipped = weights
    assert Path(shipped).name == rp.SHIPPED_FILE
    # the final figures last, once each: the danaLab test split, simLab and the held-out domain
    evals = [s for s in steps if s.name.startswith("shipped_eval_")]
    assert steps[-len(evals):] == evals and len(evals) == 3
    assert all(s.argv[s.argv.index("--weights") + 1] == shipped for s in evals)
    assert {s.argv[s.argv.index("--lab") + 1] for s in evals} == {"danaLab", "simLab", "heldoutLab"}


def test_driver_skips_finished_steps_and_goes_on_after_a_failure(tmp_path, monkeypatch, capsys):
    rp = script("reproduce")
    count, gate = tmp_path / "count.txt", tmp_path / "gate"
    bump = f"p = r'{count}'; import os; n = int(open(p).read()) if os.path.exists(p) else 0; open(p, 'w').write(str(n + 1))"
    steps = [rp.Step("first", ("-c", bump), "counts its runs", 0.1),
             rp.Step("second", ("-c", f"import os, sys; sys.exit(0 if os.path.exists(r'{gate}') else 3)"),
                     "fails until the gate exists", 0.1)]
    monkeypatch.setattr(rp, "plan", lambda out: steps)
    out = tmp_path / "out"
    assert rp.main(["--out", str(out)]) == 1  # the second step fails
    assert "step second failed (exit 3)" in capsys.readouterr().err
    assert (out / "steps" / "first.json").is_file() and not (out / "steps" / "second.json").exists()
    assert count.read_text() == "1"
    gate.touch()
    assert rp.main(["--out", str(out)]) == 0
    assert count.read_text() == "1"  # the finished step was skipped
    assert (out / "steps" / "second.json").is_file()
    report = (out / "REPORT.md").read_text()
    assert "| first | counts its runs |" in report and "| second |" in report and "synthetic" in report
    assert rp.main(["--out", str(out), "--only", "first", "--force"]) == 0
    assert count.read_text() == "2"
    assert rp.main(["--out", str(out), "--list"]) == 0
    assert "done" in capsys.readouterr().out
    assert rp.main(["--out", str(out), "--only", "nope"]) == 2
    assert rp.main(["--out", str(out), "--force"]) == 2
    assert rp.main(["--out", str(out), "--part", "nope"]) == 2
    assert rp.main(["--out", str(out), "--part", "tables", "--only", "first"]) == 2
    assert "--part takes one of" in capsys.readouterr().err
    # a part's report names only the tables of its own evaluate, each as evaluate wrote it
    (out / "eval").mkdir()
    (out / "eval" / "table3.md").write_text("# Table 3 as written\n\n| a | b |\n")
    assert rp.main(["--out", str(out), "--part", "small_ssl"]) == 0
    report = (out / "REPORT.md").read_text()
    assert "## Table 3 as written" in report and "| a | b |" in report and "--part small_ssl" in report
    assert "table1_2a" not in report and "not written" not in report


def test_the_refine_plan_trains_the_head_tunes_on_validation_and_runs_the_study_last(tmp_path):
    rp = script("reproduce")
    steps = rp.plan_refine(tmp_path)
    names = [s.name for s in steps]
    assert names == ["surface_data_val", "surface_data_lab", "surface_data_random", "surface_head", "facing_data_lab",
                     "facing_data_random", "facing_head", "refine_tune", "refine_study"]
    val = str(tmp_path / "surface" / "val")
    a = list(steps[0].argv)
    assert a[a.index("--out") + 1] == val and a[a.index("--subjects") + 1] == "81-90" and "--empty" in a
    for s in steps[1:3]:  # the head's training frames: training subjects only, their own seed
        lo, hi = (int(x) for x in s.argv[s.argv.index("--subjects") + 1].split("-"))
        assert 1 <= lo <= hi <= 80 and s.argv[s.argv.index("--seed") + 1] != a[a.index("--seed") + 1]
    head = dict(x.split("=", 1) for x in steps[3].argv if "=" in x)
    assert head["val_root"] == val and head["data_root"] == str(tmp_path / "surface" / "train")
    for s in steps[4:6]:  # the facing head's frames: training subjects only, a seed of their own
        lo, hi = (int(x) for x in s.argv[s.argv.index("--subjects") + 1].split("-"))
        assert 1 <= lo <= hi <= 80 and s.argv[s.argv.index("--seed") + 1] not in (
            a[a.index("--seed") + 1], steps[1].argv[steps[1].argv.index("--seed") + 1])
    facing = dict(x.split("=", 1) for x in steps[6].argv if "=" in x)
    assert facing["val_root"] == val and facing["data_root"] == str(tmp_path / "facing" / "train")
    tune = list(steps[7].argv)
    assert tune[tune.index("--data") + 1] == val  # chosen on the validation frames
    assert [x.split("=")[0] for x in tune if "=" in x] == [f for f, _ in rp.REFINE_SWEEPS]
    assert "--data" not in steps[8].argv  # the study renders its own held-out patients, once, last
