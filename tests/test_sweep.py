"""The sweep: one parent run, a nested child per variant x seed, resumable, selection on
the cal split only; and the champion rule: a model must win to take ``champion``."""

import os

import mlflow
import numpy as np
import pytest

from safepred.registry import promote
from safepred.sweep import select


def test_a_child_gets_the_sweeps_config_with_its_variant_and_no_sweep_settings():
    """The sweep's parser is the fit's plus its own keys; a child's config object is the
    fit's, the variant's predictor merged in (overrides that suit it kept)."""
    from safepred.sweep import child_config, parse_sweep

    p, base = parse_sweep(["--config", "conf/donkey.yaml", "--variants", "[cnn,lstm]",
                           "--seeds=2", "--trainer.max_epochs=1",
                           "--model.predictor.init_args.hidden=8"])
    assert base.variants == ["cnn", "lstm"] and base.seeds == 2
    child = child_config(p, base, "lstm", {"seed_everything": 1, "register": False})
    assert "variants" not in child and "seeds" not in child
    predictor = child.model.predictor
    assert predictor.class_path == "safepred.models.MonolithicSequence"
    assert predictor.init_args.kind == "lstm" and predictor.init_args.hidden == 8
    assert child.trainer.max_epochs == 1 and child.seed_everything == 1
    cnn = child_config(p, base, "cnn", {}).model.predictor
    assert cnn.class_path == "safepred.models.MonolithicCNN"


def test_selection_reads_the_cal_split_only():
    runs = {"a": [{"cal/f1_k3": 0.9, "cal/fpr_k3": 0.2}, {"cal/f1_k3": 0.8, "cal/fpr_k3": 0.2}],
            "b": [{"cal/f1_k3": 0.7, "cal/fpr_k3": 0.05}, {"cal/f1_k3": 0.7, "cal/fpr_k3": 0.05}]}
    assert select(runs, None)[0] == ["a", "b"]
    assert select(runs, 0.1)[0] == ["b", "a"]  # a breaks the FPR bound
    with pytest.raises(ValueError, match="cal split only"):
        select({"a": [{"cal/f1_k3": 0.9, "test/f1_k3": 0.1}]}, None)


def test_by_default_a_model_that_calls_everything_safe_does_not_win_on_f1():
    """F1 of the safe class is high for a model that never alarms where most windows are
    safe; the default rule bounds the FPR first (``--max_fpr=null`` restores F1 alone)."""
    from safepred.selection import MAX_FPR
    from safepred.sweep import parse_sweep

    default = parse_sweep(["--config", "conf/donkey.yaml"])[1].max_fpr
    assert default == MAX_FPR
    assert parse_sweep(["--config", "conf/donkey.yaml", "--max_fpr=null"])[1].max_fpr is None
    runs = {"never_alarms": [{"cal/f1_k3": 0.91, "cal/fpr_k3": 0.80}],
            "alarms": [{"cal/f1_k3": 0.85, "cal/fpr_k3": 0.06}],
            "alarms_less": [{"cal/f1_k3": 0.88, "cal/fpr_k3": 0.40}]}
    assert select(runs, default)[0] == ["alarms", "alarms_less", "never_alarms"]
    assert select(runs, None)[0][0] == "never_alarms"


def test_an_fpr_no_split_could_measure_is_unknown_not_zero():
    """A variant whose cal split has no unsafe window has no FPR: it must not pass an FPR
    bound as if it had none, and F1 decides where the FPRs cannot."""
    from safepred.selection import beats, selection_score

    unknown = selection_score({"cal/f1_k3": 0.95, "cal/fpr_k3": float("nan")})
    assert unknown[0] == 0.95 and unknown[1] != unknown[1]
    runs = {"a": [{"cal/f1_k3": 0.95, "cal/fpr_k3": float("nan")}],
            "b": [{"cal/f1_k3": 0.7, "cal/fpr_k3": 0.05}]}
    assert select(runs, 0.1)[0] == ["b", "a"]  # b is shown within the bound, a is not
    assert select(runs, None)[0] == ["a", "b"]
    # both outside the bound: the lower FPR; equal FPRs: the higher F1
    assert beats((0.5, 0.2), (0.9, 0.3), 0.1) and beats((0.9, 0.2), (0.5, 0.2), 0.1)


def test_a_model_that_never_calls_a_window_safe_does_not_win_on_fpr():
    """An alarm that never stops has FPR 0: it meets any bound, and where no variant does,
    the lowest FPR would pick it. It predicts nothing and loses to any model that calls
    some safe window safe, in the sweep and for the champion alike."""
    from safepred.selection import beats

    runs = {"always_alarms": [{"cal/f1_k3": 0.0, "cal/fpr_k3": 0.0}],
            "alarms_often": [{"cal/f1_k3": 0.6, "cal/fpr_k3": 0.3}],
            "alarms_less": [{"cal/f1_k3": 0.9, "cal/fpr_k3": 0.5}]}
    assert select(runs, 0.1)[0] == ["alarms_often", "alarms_less", "always_alarms"]
    assert select(runs, None)[0] == ["alarms_less", "alarms_often", "always_alarms"]
    assert beats((0.1, 0.6), (0.0, 0.0), 0.1) and not beats((0.0, 0.0), (0.1, 0.6), None)
    assert not beats((float("nan"), 0.0), (0.1, 0.6), 0.1)


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_a_sweep_makes_one_parent_and_a_child_per_variant_and_seed(tmp_path, monkeypatch,
                                                                   capsys):
    import yaml

    from tests.test_fit import TINY

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    conf = dict(TINY, collect=dict(TINY["collect"], root=str(tmp_path / "data")),
                model={"predictor": {"class_path": "safepred.models.MonolithicSequence"}})
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(conf))
    from safepred import sweep as sweep_module

    queried = []
    real_select = sweep_module.select

    def spy(per_variant, max_fpr):
        queried.extend(k for runs in per_variant.values() for m in runs for k in m)
        return real_select(per_variant, max_fpr)

    monkeypatch.setattr(sweep_module, "select", spy)
    argv = ["--config", str(path), "--variants", "[cnn,lstm]", "--seeds", "2",
            "--model.predictor.init_args.hidden=8"]
    out = sweep_module.sweep(argv)
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("donkey-sweeps")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if "sweep_parent" in r.data.tags]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == out["parent_run"]]
    assert len(parents) == 1 and len(children) == 4
    assert {(r.data.tags["variant"], r.data.tags["seed"]) for r in children} == \
        {("cnn", "0"), ("cnn", "1"), ("lstm", "0"), ("lstm", "1")}
    assert queried and all(k.startswith("cal/") for k in queried)
    assert "F1 k3" in out["table"] and "±" in out["table"]
    # the state oracle's row, beside (not among) the ranked variants: the seeds share the
    # data and its split, so the four children hold one oracle result
    oracle = [line for line in out["table"].splitlines() if "state oracle" in line]
    assert len(oracle) == 1 and oracle[0].split(" | ")[4] == "1"
    assert all(f"oracle/brier_k{k}" in r.data.metrics for r in children for k in (3, 6))
    assert "state oracle" not in out["ranking"]
    arts = [a.path for a in client.list_artifacts(out["parent_run"], "sweep")]
    assert "sweep/table.md" in arts and "sweep/f1_fpr_vs_horizon.png" in arts
    capsys.readouterr()
    # a sweep killed mid-fit (SIGKILL, a session's end) leaves its child RUNNING
    left = client.create_run(exp.experiment_id, tags={
        k: children[0].data.tags[k] for k in ("mlflow.parentRunId", "sweep", "variant",
                                              "seed", "code")})
    again = sweep_module.sweep(argv)  # resumes: every child finished before
    printed = capsys.readouterr().out
    assert printed.count("finished before, reused") == 4 and "marked KILLED" in printed
    assert client.get_run(left.info.run_id).info.status == "KILLED"
    assert again["parent_run"] == out["parent_run"] and again["ranking"] == out["ranking"]
    client.delete_run(left.info.run_id)
    assert len(client.search_runs([exp.experiment_id])) == 5
    # a child that ran other training code is not this code's result: it is fitted again
    client.set_tag(children[0].info.run_id, "code", "other")
    from safepred.report import main as report_main

    name = parents[0].data.tags["sweep_parent"]
    capsys.readouterr()  # the report of a sweep not finished: the children so far, marked
    assert report_main(["--experiment", "donkey-sweeps", "--sweep", name]) == 0
    printed = capsys.readouterr().out
    assert "has not finished: 3 of 4 children" in printed and "leading so far" in printed
    variant = children[0].data.tags["variant"]
    row = next(line for line in printed.splitlines() if f"| {variant} |" in line)
    assert "| 1 of 2 |" in row and "chosen" not in printed  # one of its two seeds is in
    sweep_module.sweep(argv)
    printed = capsys.readouterr().out
    assert printed.count("finished before, reused") == 3 and printed.count(": fitting") == 1
    assert report_main(["--experiment", "donkey-sweeps", "--sweep", name]) == 0
    printed = capsys.readouterr().out
    assert "F1 k3" in printed and f"chosen: {out['chosen']}" in printed
    assert "4 of 4 children" in printed and "1 of 2" not in printed
    # every child of other code: the table stored when the sweep last finished, marked
    for r in client.search_runs([exp.experiment_id], "tags.sweep != ''"):
        client.set_tag(r.info.run_id, "code", "other")
    assert report_main(["--experiment", "donkey-sweeps", "--sweep", name]) == 0
    printed = capsys.readouterr().out
    assert "no child fitted by this code" in printed and "F1 k3" in printed
    # ... or, asked for, the children of that code as they stand
    assert report_main(["--experiment", "donkey-sweeps", "--sweep", name, "--code", "other"]) == 0
    printed = capsys.readouterr().out
    assert "children of training code other, not this code" in printed
    assert "4 of 4 children" in printed and "chosen:" in printed


def _version(client, name, cal_f1, cal_fpr, data_key="d1"):
    run = client.create_run(client.create_experiment(f"e{np.random.randint(1e9)}"),
                            tags={"data_key": data_key})
    client.log_metric(run.info.run_id, "cal/f1_k3", cal_f1)
    client.log_metric(run.info.run_id, "cal/fpr_k3", cal_fpr)
    client.set_terminated(run.info.run_id)
    v = client.create_model_version(name, f"runs:/{run.info.run_id}/model", run.info.run_id)
    return v.version, run.info.run_id


def test_a_worse_model_does_not_take_champion_and_a_better_one_does(tmp_path):
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    client.create_registered_model("m")
    v1, r1 = _version(client, "m", 0.80, 0.05)
    assert promote(client, "m", v1, r1)[0]  # no champion yet
    v2, r2 = _version(client, "m", 0.70, 0.05)  # worse
    promoted, why = promote(client, "m", v2, r2)
    assert not promoted and "champion kept" in why
    assert client.get_model_version_by_alias("m", "champion").version == v1
    assert client.get_model_version("m", v2).tags["promoted"] == "false"
    v3, r3 = _version(client, "m", 0.90, 0.05)  # better
    assert promote(client, "m", v3, r3)[0]
    assert client.get_model_version_by_alias("m", "champion").version == v3
    v4, r4 = _version(client, "m", 0.95, 0.05, data_key="other")  # other data
    promoted, why = promote(client, "m", v4, r4)
    assert not promoted and "other data" in why
    assert promote(client, "m", v4, r4, mode="force")[0]
    assert client.get_model_version_by_alias("m", "champion").version == v4
    v5, r5 = _version(client, "m", 0.99, 0.30, data_key="other")  # breaks the FPR bound
    assert not promote(client, "m", v5, r5, max_fpr=0.1)[0]
