import dataclasses
import json

import numpy as np
import pytest

from safepred.collect import main
from safepred.collection import assign_controllers, collect, summarize
from safepred.errors import ConfigError, DataError
from tests.conftest import tiny_config


def test_donkey_collection_goes_through_tubs(donkey_store):
    cfg, store = donkey_store
    assert len(store) == 3
    ep = store.load(0)
    assert ep.images.shape[1:] == (32, 32, 3) and ep.images.dtype == np.uint8
    assert ep.actions.shape[1] == 2 and len(ep.safe) == len(ep.images)
    assert (store.root.parent / "tubs" / "ep_000000" / "manifest.json").is_file()
    assert store.manifest["label_source"].startswith("pos/cte threshold 0.35")
    # labels come from the recorded cross-track error, i.e. from the true state
    cte = ep.states[:, 4]
    assert np.array_equal(ep.safe, (np.abs(cte) <= 0.35).astype(np.uint8))


def test_rerun_resumes_and_changed_config_refused(donkey_store, tmp_path):
    cfg, store = donkey_store
    again = collect(cfg)
    assert again.root == store.root
    cfg2 = tiny_config(tmp_path, "cartpole", controllers=[{"kind": "random"}])
    s = collect(cfg2)
    first = s.load(0).images.copy()
    (s.episodes_dir / "ep_000002").rename(s.episodes_dir / ".tmp-ep_000002-1")  # "crash"
    s = collect(cfg2)
    assert len(s) == 3 and np.array_equal(s.load(0).images, first)
    cfg3 = tiny_config(tmp_path, "cartpole", controllers=[{"kind": "random"}], seed=9)
    with pytest.raises(DataError, match="different config"):
        collect(cfg3)


def test_parallel_collection_matches_serial(tmp_path):
    serial = collect(tiny_config(tmp_path / "a", "cartpole", controllers=[{"kind": "random"}]))
    par = collect(tiny_config(tmp_path / "b", "cartpole", controllers=[{"kind": "random"}],
                              num_envs=2))
    for i in range(3):
        assert np.array_equal(serial.load(i).states, par.load(i).states)


def test_controller_mix_is_weighted(tmp_path):
    cfg = tiny_config(tmp_path, episodes=12, controllers=[{"kind": "random", "weight": 2},
                                                      {"kind": "random", "weight": 1}])
    plan = assign_controllers(cfg)
    assert plan.count(0) == 8 and plan.count(1) == 4


def test_summary_reports_quality_and_unsafe_share(tmp_path):
    store = collect(tiny_config(tmp_path, "cartpole", controllers=[{"kind": "random"}],
                                max_steps=60))
    s = summarize(store, [5, 10])
    assert s["episodes"] == 3 and 0 <= s["unsafe_fraction@k10"] <= 1
    assert set(s["fraction_safe_by_controller"]) == {"random"}


def test_cli_bad_key_gives_one_clear_error(tmp_path, capsys):
    conf = tmp_path / "c.yaml"
    conf.write_text(json.dumps({"collect": {"system": "cartpole", "root": str(tmp_path),
                                            "episdes": 2}}))
    assert main(["--config", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "collect.episdes" in err and "did you mean 'collect.episodes'" in err
    assert main(["--config", str(tmp_path / "missing.yaml")]) == 2
    assert main(["--config", str(conf), "--collect.tubs=[/no/such/tub]",
                 "--collect.episdes=1"]) == 2
    conf.write_text(json.dumps({"collect": {"system": "donkey", "root": str(tmp_path / "d"),
                                            "tubs": [str(tmp_path / "no_tub")]}}))
    assert main(["--config", str(conf)]) == 2
    assert "tub folder" in capsys.readouterr().err
    from safepred.systems.donkey.tub import TubWriter

    with TubWriter(tmp_path / "empty", ["cam/image_array", "user/angle", "user/throttle"],
                   ["image_array", "float", "float"]):
        pass  # a tub that was opened and closed without a record
    conf.write_text(json.dumps({"collect": {"system": "donkey", "root": str(tmp_path / "d"),
                                            "tubs": [str(tmp_path / "empty")],
                                            "label": {"key": "user/angle"}}}))
    assert main(["--config", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "holds no records" in err and "Traceback" not in err and err.count("\n") == 1


def _episode_bytes(store) -> dict[str, bytes]:
    """Every array and the meta (less the path it was decoded from) of every episode."""
    out = {}
    for name in store.names():
        folder = store.episodes_dir / name
        for f in sorted(folder.glob("*.npy")):
            out[f"{name}/{f.name}"] = f.read_bytes()
        meta = json.loads((folder / "meta.json").read_text())
        meta.pop("tub", None)
        out[f"{name}/meta"] = json.dumps(meta, sort_keys=True).encode()
    return out


def test_same_config_and_seed_give_byte_identical_episodes(tmp_path):
    """Distillation included: the driving policy is trained anew in each root."""
    a = collect(tiny_config(tmp_path / "a", eval_episodes=2, eval_max_steps=15))
    b = collect(tiny_config(tmp_path / "b", eval_episodes=2, eval_max_steps=15))
    ba, bb = _episode_bytes(a), _episode_bytes(b)
    assert len(a) == 5 and ba.keys() == bb.keys()
    assert all(ba[k] == bb[k] for k in ba)
    pa = next((tmp_path / "a" / "donkey" / "controllers").glob("*.pt")).read_bytes()
    pb = next((tmp_path / "b" / "donkey" / "controllers").glob("*.pt")).read_bytes()
    assert pa == pb


def test_episodes_record_how_they_ended_and_eval_episodes_their_role(tmp_path):
    store = collect(tiny_config(tmp_path, "cartpole", controllers=[{"kind": "random"}],
                                max_steps=200, eval_episodes=3, eval_max_steps=12))
    metas = [store.load(n).meta for n in store.names()]
    assert [m["role"] for m in metas] == ["train"] * 3 + ["eval"] * 3
    for m, n in zip(metas, store.names(), strict=True):
        ep = store.load(n)
        if m["end"] == "failure":  # a random policy drops the pole past 48 degrees
            assert abs(ep.states[-1, 2]) > np.radians(6) or ep.safe[-1] == 0
        elif m["role"] == "eval":
            assert m["end"] == "time_limit" and len(ep) == 12
    assert any(m["end"] == "failure" for m in metas[:3])


def test_a_moved_data_root_is_recognised_by_content(tmp_path):
    cfg = tiny_config(tmp_path / "a", "cartpole", controllers=[{"kind": "random"}])
    first = collect(cfg)
    images = first.load(1).images.copy()
    (tmp_path / "a").rename(tmp_path / "b")
    moved = collect(tiny_config(tmp_path / "b", "cartpole", controllers=[{"kind": "random"}]))
    assert len(moved) == 3 and np.array_equal(moved.load(1).images, images)
    with pytest.raises(DataError) as exc:
        collect(tiny_config(tmp_path / "b", "cartpole", controllers=[{"kind": "random"}],
                            seed=4))
    assert "delete" not in str(exc.value) and "['seed']" in str(exc.value)


def test_two_runs_collecting_one_root_at_once_both_succeed(tmp_path):
    """Tubs, decoding and the distilled policy included (donkey): the second run waits for
    the first and reuses what it wrote; nothing half-written reads as complete."""
    import subprocess
    import sys

    cfg = {"collect": {"system": "donkey", "root": str(tmp_path / "d"), "episodes": 4,
                       "max_steps": 20, "image_size": 32, "progress": False,
                       "distill": {"iterations": 1, "episodes_per_iteration": 1,
                                   "max_steps": 20, "epochs": 1}}}
    conf = tmp_path / "c.yaml"
    conf.write_text(json.dumps(cfg))
    cmd = [sys.executable, "-m", "safepred.collect", "--config", str(conf)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert all(json.loads(o[0][o[0].index("{"):])["episodes"] == 4 for o in outs)
    (store_dir,) = (tmp_path / "d").glob("store-*")  # the lock files are hidden
    assert (store_dir / "DONE").is_file() and (store_dir / "manifest.json").is_file()
    assert not list((tmp_path / "d").glob(".tmp-*"))


def test_workers_end_when_the_collecting_process_is_killed(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = {"collect": {"system": "cartpole", "root": str(tmp_path / "c"), "episodes": 400,
                       "max_steps": 200, "image_size": 32, "progress": False, "num_envs": 2,
                       "controllers": [{"kind": "random"}]}}
    conf = tmp_path / "c.yaml"
    conf.write_text(json.dumps(cfg))
    proc = subprocess.Popen([sys.executable, "-m", "safepred.collect", "--config", str(conf)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children():
        out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True)
        return [int(x) for x in out.stdout.split()]

    deadline = time.time() + 120
    while time.time() < deadline and len(children()) < 2:
        time.sleep(0.2)
    workers = children()
    assert len(workers) >= 2
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    alive = workers
    while time.time() < deadline and alive:
        time.sleep(0.2)
        alive = [w for w in workers if os.path.exists(f"/proc/{w}")
                 and open(f"/proc/{w}/stat").read().split()[2] != "Z"]
    assert not alive
    n_eps = len(list((tmp_path / "c" / "episodes_store" / "episodes").glob("ep_*")))
    time.sleep(2)
    assert len(list((tmp_path / "c" / "episodes_store" / "episodes").glob("ep_*"))) == n_eps


def test_help_prints_usage_and_exits_0(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "usage: python -m safepred.collect [--config CONFIG]" in out
    assert "--collect.eval_episodes" in out and "--print_config" in out


def test_randomized_share_of_training_episodes_gets_a_new_look_eval_keeps_its_own(tmp_path):
    from safepred.collection import randomized_episodes

    plain = collect(tiny_config(tmp_path / "a", episodes=4, eval_episodes=2, eval_max_steps=10))
    cfg = tiny_config(tmp_path / "b", episodes=4, eval_episodes=2, eval_max_steps=10,
                      randomized=0.5)
    chosen = randomized_episodes(cfg)
    assert len(chosen) == 2 and chosen <= set(range(4))
    mixed = collect(cfg)
    for name in mixed.names():
        m, ep, ref = mixed.load(name).meta, mixed.load(name), plain.load(name)
        if m["role"] == "train" and int(name.split("_")[1]) in chosen:
            assert m["appearance"] == "randomized"
            # a new palette: the frames' mean colour moves well beyond the default look's
            assert np.abs(ep.images.mean((0, 1, 2)) - ref.images.mean((0, 1, 2))).max() > 5
        else:
            assert "appearance" not in m and np.array_equal(ep.images, ref.images)
    # a store collected before the option existed keeps its provenance
    assert "randomized" not in tiny_config(tmp_path / "c").provenance()
    assert cfg.provenance()["randomized"] == 0.5


@pytest.mark.parametrize("system", ["donkey", "cartpole"])
def test_a_randomized_root_resumed_with_another_count_is_refused(tmp_path, system):
    """The randomized share is drawn from ``collect.episodes`` (not in the provenance): a
    root resumed with another count would mix two draws, so it gets one clear error and
    nothing is written; the same count resumes."""
    from safepred.collection import randomized_episodes

    cfg = tiny_config(tmp_path, system=system, episodes=4, max_steps=10, randomized=0.5)
    collect(cfg)
    more = tiny_config(tmp_path, system=system, episodes=6, max_steps=10, randomized=0.5)
    assert randomized_episodes(cfg) != randomized_episodes(more) & set(range(4))
    folder = tmp_path / system / ("tubs" if system == "donkey" else "episodes_store/episodes")
    before = sorted(p.name for p in folder.iterdir())
    with pytest.raises(ConfigError, match=r"another collect.episodes.*\[0, 3\]|\[0, 3\].*"
                                          r"another collect.episodes"):
        collect(more)
    assert sorted(p.name for p in folder.iterdir()) == before
    assert len(collect(cfg).names()) == 4


def test_randomized_drives_in_their_own_look_keep_the_drive_and_lose_the_palette(tmp_path):
    """``randomized_look: own``: a randomized drive is the same drive (actions, states,
    labels) as its camera-look twin, its frames the system's own look drawn again from the
    recorded poses, and the store says so."""
    from safepred.collection import randomized_episodes
    from safepred.systems import make_system

    kw = dict(episodes=4, randomized=0.5)
    camera = collect(tiny_config(tmp_path / "a", **kw))
    cfg = tiny_config(tmp_path / "b", randomized_look="own", **kw)
    own = collect(cfg)
    chosen = randomized_episodes(cfg)
    sim = make_system("donkey", 32)
    names = list(own.manifest["state_names"])
    for name in own.names():
        a, b = camera.load(name), own.load(name)
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.safe, b.safe)
        assert np.array_equal(a.states, b.states)
        if int(name.split("_")[1]) in chosen:
            assert b.meta["appearance"] == "randomized" and b.meta["look"] == "own"
            assert np.abs(a.images.astype(int) - b.images).mean() > 10  # the palette is gone
            # ... and what is left is the own look at the recorded poses (a tub records no
            # yaw, and its frames are JPEG: the re-render is within two levels)
            again = sim.appearance_views(b.images, b.states, names, 0, np.arange(len(b.safe)))
            assert np.abs(again.astype(int) - b.images).mean() < 2.0
        else:
            assert "look" not in b.meta and np.array_equal(a.images, b.images)
    assert cfg.provenance()["randomized_look"] == "own"
    assert "randomized_look" not in tiny_config(tmp_path / "a", **kw).provenance()


@pytest.mark.parametrize("overrides, match", [
    ({"randomized_look": "palette", "randomized": 0.5}, "camera .* or own"),
    ({"randomized_look": "own"}, "randomized > 0"),
    ({"randomized_look": "own", "randomized": 0.5, "system": "cartpole"},
     r"a system that can \(donkey\)"),
])
def test_randomized_look_needs_a_drive_it_can_draw_again(tmp_path, overrides, match):
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match=match):
        tiny_config(tmp_path, **overrides)


def test_plain_episodes_carry_nothing_of_the_evaluation_episodes(tmp_path):
    """``CollectConfig.plain``: an audit's, a benchmark's or a replay's fresh drives are
    the same whatever evaluation episodes the config they come from has."""
    short = tiny_config(tmp_path / "a", eval_episodes=2, eval_max_steps=15)
    long = tiny_config(tmp_path / "a", eval_episodes=3, eval_max_steps=40)
    a, b = short.plain(seed=5, episodes=2), long.plain(seed=5, episodes=2)
    assert a.eval_episodes == 0 and a.indices() == [0, 1] and a.seed == 5
    assert a.provenance() == b.provenance() != short.provenance()


def test_eval_steps_is_the_length_cal_val_and_test_see(tmp_path):
    """``CollectConfig.eval_steps``: the evaluation episodes' length where there are any,
    else (none, or no length of their own) the training episodes'."""
    cfg = tiny_config(tmp_path, eval_episodes=2, eval_max_steps=15)
    assert cfg.eval_steps == 15
    assert dataclasses.replace(cfg, eval_max_steps=None).eval_steps == cfg.max_steps
    assert cfg.plain().eval_steps == cfg.max_steps


def test_randomized_share_out_of_range_is_refused(tmp_path):
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match="between 0 and 1"):
        tiny_config(tmp_path, randomized=1.5)


def test_a_collection_in_this_process_gives_torch_its_threads_back(tmp_path):
    """With ``num_envs: 1`` the episodes are driven here on one torch thread; a fit that
    trains next in this process must get its threads back, or it trains as no fresh
    process would (torch's results depend on the thread count: a sequential sweep's
    children after the first differed from fresh fits)."""
    import torch

    threads = torch.get_num_threads()
    collect(tiny_config(tmp_path, num_envs=1))
    assert torch.get_num_threads() == threads
