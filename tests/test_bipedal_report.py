"""benchmarks/bipedal_walker.py's episode statistics against direct re-computations."""

import importlib.util
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("bipedal_walker", REPO / "benchmarks" / "bipedal_walker.py")
bw = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bw)


def test_episode_statistics():
    rng = np.random.default_rng(0)
    returns = list(rng.uniform(-120, 330, size=60))
    means10 = [np.mean(returns[i - 10:i]) for i in range(10, 61)]
    hit = next((i + 10 for i, m in enumerate(means10) if m >= 300), None)
    assert bw.episodes_to(returns) == hit
    assert bw.first_episode_at(returns) == 1 + int(np.argmax(np.array(returns) >= 300))
    assert np.isclose(bw.best_window_mean(returns, 10), max(means10))
    assert bw.best_window_mean(returns[:50], 100) is None  # fewer episodes than the window
    solved = [0.0] * 5 + [310.0] * 10
    assert bw.episodes_to(solved) == 15 and bw.first_episode_at(solved) == 6
    assert bw.first_episode_at([1.0, 2.0]) is None


def test_a_search_gives_each_block_of_lanes_its_setting():
    from hydra import compose, initialize_config_dir

    settings = bw.parse_settings("gamma=0.99,0.98;critic_lr=3e-4,7.3e-4")
    assert settings == [{"gamma": 0.99, "critic_lr": 3e-4}, {"gamma": 0.98, "critic_lr": 7.3e-4}]
    override = bw.lane_overrides(settings, seeds_per_setting=3)
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=bipedal_walker", "num_seeds=6", override])
    assert list(cfg.lane_hparams.gamma) == [0.99] * 3 + [0.98] * 3
    assert list(cfg.lane_hparams.critic_lr) == [3e-4] * 3 + [7.3e-4] * 3
    from tqc_jax.host_loop import HostConfig

    hc = HostConfig(num_seeds=6, lane_hparams=dict(cfg.lane_hparams))
    assert dict(hc.lane_hparams)["gamma"] == (0.99, 0.99, 0.99, 0.98, 0.98, 0.98)
    import pytest

    with pytest.raises(SystemExit, match="every name needs the same number of values"):
        bw.parse_settings("gamma=0.99,0.98;tau=0.005")


def test_a_lane_is_counted_as_its_own_run_would_stop():
    rows = [{"return": str(r)} for r in [0.0] * 5 + [310.0] * 20]  # solved at episode 15, trained on to 25
    assert len(bw.own_stop(rows, "easy")) == 15
    assert len(bw.own_stop([{"return": "0"}] * 450, "easy")) == 400  # max_episodes=400
    assert len(bw.own_stop([{"return": "400"}] * 1200, "hardcore")) == 1000  # no solved rule on hardcore


def _run(num_envs, returns, steps_per_episode, seed=0, task="hardcore"):
    """A result as run_ours writes it, from a scripted curve: episode i ends at i * steps_per_episode steps."""
    rows = [{"return": str(r), "env_steps": str((i + 1) * steps_per_episode), "wall_s": str((i + 1) * 0.5)}
            for i, r in enumerate(returns)]
    return dict(impl="tqc_jax tqc_plus", task=task, seed=seed, num_envs=num_envs, status="finished", wall_s=1.0,
                **bw.episode_stats(rows))


def test_equal_episodes_compares_envs_counts_at_the_fewest_episodes_any_run_has():
    rng = np.random.default_rng(1)
    one = [_run(1, list(rng.uniform(-100, 300, 150)), 100, seed=s) for s in range(3)]
    many = [_run(16, list(rng.uniform(-100, 300, 400)), 60, seed=s) for s in range(2)]
    lines = bw.equal_episodes(one + many)
    k = 150  # the 1-env runs have the fewest episodes
    assert lines[0].startswith(f"Equal episodes, hardcore: every run at its episode {k}")
    row1, row16 = (next(x for x in lines if x.startswith(f"| tqc_jax tqc_plus | {n} |")) for n in (1, 16))
    cells1, cells16 = row1.split(" | "), row16.split(" | ")
    assert cells1[2] == "3" and cells16[2] == "2"  # seeds per envs count
    assert cells1[3] == f"{k * 100:,}" and cells16[3] == f"{k * 60:,}"  # env steps at episode K
    assert cells1[4] == f"{k * 0.5:,.0f}"
    mean_returns = [np.mean(r["curve"]["returns"][:k]) for r in many]
    assert cells16[5] == f"{np.median(mean_returns):,.0f}"
    best10 = [max(np.convolve(r["curve"]["returns"][:k], np.ones(10) / 10, "valid")) for r in one]
    assert cells1[6] == f"{np.median(best10):,.0f}"
    best100 = [max(np.convolve(r["curve"]["returns"][:k], np.ones(100) / 100, "valid")) for r in many]
    assert cells16[7].rstrip(" |") == f"{np.median(best100):,.0f}"
    # one envs count only: nothing to compare; and the report carries the section where there is
    assert bw.equal_episodes(one) == []
    assert "Equal episodes, hardcore" in bw.report(one + many)


def test_the_easy_median_counts_the_seeds_that_never_reached_300():
    """Unsolved seeds took more episodes than they ran: the median over all seeds, a lower bound where it
    falls on one, never the median of the solved seeds alone."""
    def runs(solved, unsolved):
        rs = [dict(episodes_to_300=e, episodes=e + 20) for e in solved]
        return rs + [dict(episodes_to_300=None, episodes=e) for e in unsolved]

    assert bw.censored_median(runs([30, 45, 60], [120, 150])) == "median 60, range 30–> 150 (unsolved seeds count as more than the episodes they ran)"
    assert bw.censored_median(runs([30, 45], [120, 150, 160])).startswith("median > 120, range 30–> 160")
    assert bw.censored_median(runs([30, 45], [100, 120])).startswith("median > 72.5,")  # (45 + >100) / 2
    assert bw.censored_median(runs([40, 30, 50, 36], [])) == "median 38, range 30–50"
    # an unsolved seed cut short before a slow solved one: it sits at its E, not after every solved seed
    assert bw.censored_median(runs([100, 500], [200])).startswith("median > 200, range 100–≥ 500")
    assert bw.censored_median(runs([500], [50, 200])).startswith("median > 200, range > 50–≥ 500")
    results = [_run(1, [0.0] * 5 + [310.0] * 10, 100, seed=0, task="easy"),
               _run(1, [0.0] * 50, 100, seed=1, task="easy"), _run(1, [0.0] * 60, 100, seed=2, task="easy")]
    assert "1/3 seeds reached 300; episodes median > 50, range 15–> 60" in bw.report(results)


def test_a_bound_the_median_may_equal_is_not_printed_as_strict():
    """An unsolved seed cut short below the middle may rise past it or stay below: the median is >= m, not > m."""
    rs = [dict(episodes_to_300=e, episodes=e + 20) for e in (50, 60, 70, 80)] + [dict(episodes_to_300=None, episodes=30)]
    assert bw.censored_median(rs).startswith("median ≥ 60, range > 30–≥ 80")


def test_the_summary_keeps_apart_envs_counts_overrides_and_tasks_and_refuses_a_seed_twice():
    import pytest

    def easy(seed, solved_at, envs=1, cmd="-m tqc_jax.run env=bipedal_walker algo=tqc_plus seed=0 num_envs=1"):
        r = _run(envs, [0.0] * (solved_at - 10) + [310.0] * 10, 100, seed=seed, task="easy")
        return dict(r, cmd=cmd + f" run_dir=/x/s{seed}")

    one = [easy(s, 50) for s in range(3)]
    eight = [easy(s, 200, envs=8) for s in range(3)]
    utd = [easy(s, 120, cmd="-m tqc_jax.run env=bipedal_walker algo=tqc_plus utd=12.0") for s in range(3)]
    hard = [dict(_run(1, [-100.0] * 120, 100, seed=s, task="hardcore"), cmd="-m tqc_jax.run algo=tqc_plus")
            for s in range(3)]  # the same group as `one`: its best-10 line must not take these in (median 105)
    text = bw.report(one + eight + utd + hard)
    assert "- tqc_jax tqc_plus, 1 env, easy: 3/3 seeds reached 300; episodes median 50, range 50–50; best 10-episode mean median 310" in text
    assert "- tqc_jax tqc_plus, 8 envs, easy: 3/3 seeds reached 300; episodes median 200" in text
    assert "- tqc_jax tqc_plus, 1 env [utd=12.0], easy: 3/3 seeds reached 300; episodes median 120" in text
    assert "hardcore: best 100-episode mean median -100" in text  # its own line; the easy best-10 ignores it
    with pytest.raises(ValueError, match="seed 1 of tqc_jax tqc_plus easy with 1 envs and the same settings appears twice"):
        bw.report(one + [one[1]])
    # an --extra of a key run_ours sets itself (max_episodes): recorded as the run's extra, its own group
    short = [dict(easy(s, 60), extra=["max_episodes=200"]) for s in range(3)]
    assert bw.recipe(short[0]) == "max_episodes=200" and bw.recipe(dict(one[0], extra=[])) == ""
    assert bw.recipe(dict(one[0], extra=["algo=droq"])) == bw.recipe(dict(one[0], cmd=one[0]["cmd"] + " algo=droq"))
    text = bw.report(one + short)
    assert "- tqc_jax tqc_plus, 1 env [max_episodes=200], easy: 3/3 seeds reached 300; episodes median 60" in text
    # the n_step the run resolved (the preset's 3 since session 37): its own group unless --extra already said it
    three = [dict(easy(s, 70), extra=[], n_step=3) for s in range(3)]
    assert bw.recipe(three[0]) == "n_step=3" == bw.recipe(dict(one[0], extra=["n_step=3"], n_step=3))
    # an explicit one-step run is the recipe of archived results (no n_step recorded: the presets' 1 then)
    assert bw.recipe(dict(one[0], extra=["n_step=1"], n_step=1)) == "" == bw.recipe(dict(one[0], extra=[]))
    # the same overrides in another order, the resolved n_step appended or given: one recipe
    assert bw.recipe(dict(one[0], extra=["utd=8"], n_step=3)) == bw.recipe(dict(one[0], extra=["n_step=3", "utd=8"]))
    text = bw.report(one + three)
    assert "- tqc_jax tqc_plus, 1 env [n_step=3], easy: 3/3 seeds reached 300; episodes median 70" in text
    assert "- tqc_jax tqc_plus, 1 env, easy: 3/3 seeds reached 300; episodes median 50" in text


def test_resume_continues_the_earlier_parts_run_and_counts_the_whole_of_it(tmp_path, monkeypatch):
    """--resume: the child is `tqc_jax.run resume=RUN_DIR` (the run's own settings), and each seed's result counts
    every episode of the run with the parts' wall-clock summed and the first part's recipe; it refuses without an
    earlier part or without the buffer in the checkpoint. The child here is a stand-in that appends episodes."""
    import csv
    import json

    import pytest

    launched = []

    class Child:  # what the real child leaves behind: episodes.csv grows, the run's config.yaml
        returncode = 0

        def __init__(self, cmd, cwd=None):
            launched.append(cmd)
            run_dir = Path(next(a.split("=", 1)[1] for a in cmd if a.startswith(("run_dir=", "resume="))))
            (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
            (run_dir / "config.yaml").write_text(f"n_step: 3\ncheckpoint_buffer: {Child.keep_buffer}\n")
            path, new = run_dir / "episodes.csv", not (run_dir / "episodes.csv").exists()
            with path.open("a", newline="") as f:
                w = csv.DictWriter(f, ["seed", "episode", "env_steps", "return", "length", "wall_s"])
                if new:
                    w.writeheader()
                start = 0 if new else sum(1 for _ in csv.DictReader(path.open())) // 2
                for k in range(start, start + 12):
                    for seed in (0, 1):
                        w.writerow(dict(seed=seed, episode=k + 1, env_steps=100 * (k + 1), length=100, wall_s=k,
                                        **{"return": 310.0 if seed == 1 and k >= 14 else -100.0}))

        def wait(self, timeout=None):  # the part takes Child.took seconds of a fake clock, cut at the limit
            if timeout is not None and Child.took > timeout:
                clock[0] += timeout
                raise bw.subprocess.TimeoutExpired("child", timeout)
            clock[0] += Child.took if timeout is not None else 0
            return 0

        def send_signal(self, sig):  # the limit's SIGINT: the run checkpoints and ends
            assert sig == bw.signal.SIGINT

    clock = [1000.0]
    Child.keep_buffer, Child.took = True, 70.0
    monkeypatch.setattr(bw.subprocess, "Popen", Child)
    monkeypatch.setattr(bw, "time", type("FakeTime", (), {"perf_counter": staticmethod(lambda: clock[0])}))
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=r"--resume: no earlier part of easy seeds \[0, 1\]"):
        bw.main(["easy", "--seeds", "0,1", "--lanes", "--resume", "--out", str(out)])
    with pytest.raises(SystemExit, match="--resume continues the earlier part's runs with their own settings"):
        bw.main(["easy", "--seeds", "0,1", "--lanes", "--resume", "--extra", "utd=8", "--out", str(out)])
    bw.main(["easy", "--seeds", "0,1", "--lanes", "--budget-s", "50", "--extra", "utd=8", "--out", str(out)])
    first = {s: json.loads((out / f"ours_easy_s{s}.json").read_text()) for s in (0, 1)}
    assert first[0]["episodes"] == 12 and first[1]["episodes_to_300"] is None
    assert first[0]["wall_s"] == 50 and first[0]["status"] == "wall-clock limit 50s"
    Child.took = 25.0
    bw.main(["easy", "--seeds", "0,1", "--lanes", "--budget-s", "40", "--resume", "--out", str(out)])
    assert launched[-1][1:] == ["-m", "tqc_jax.run", f"resume={out / 'ours_easy_s0-1'}", "progress=false"]
    for s in (0, 1):
        r = json.loads((out / f"ours_easy_s{s}.json").read_text())
        assert r["parts"] == 2 and r["cmd"] == first[s]["cmd"] and r["extra"] == ["utd=8"] and r["n_step"] == 3
        assert r["wall_s"] == 50 + 25 and r["status"] == "finished"
    r0, r1 = (json.loads((out / f"ours_easy_s{s}.json").read_text()) for s in (0, 1))
    assert r0["episodes"] == 24 and r0["episodes_to_300"] is None
    assert r1["episodes_to_300"] == 24 and r1["episodes"] == 24  # 310 from episode 15: the last-10 mean at 24
    # a run that finished by its stop rule is not resumed; a part whose child fails says so (not "finished")
    n = len(launched)
    with pytest.raises(SystemExit, match="already finished .*nothing to continue"):
        bw.main(["easy", "--seeds", "0,1", "--lanes", "--resume", "--out", str(out)])
    for s in (0, 1):  # as if part 2 had been cut by its limit too
        path = out / f"ours_easy_s{s}.json"
        path.write_text(json.dumps(dict(json.loads(path.read_text()), status="wall-clock limit 40s")))
    Child.returncode = 1
    bw.main(["easy", "--seeds", "0,1", "--lanes", "--budget-s", "40", "--resume", "--out", str(out)])
    assert json.loads((out / "ours_easy_s0.json").read_text())["status"] == "failed (exit code 1)"
    assert len(launched) == n + 1
    # another grouping of the same seeds (one process per seed) is another run: refused before any child starts
    with pytest.raises(SystemExit, match=r"no earlier part of easy seeds \[0\] .*the runs there: ours_easy_s0-1"):
        bw.main(["easy", "--seeds", "0,1", "--parallel", "--resume", "--out", str(out)])
    (out / "ours_easy_s0").mkdir()
    (out / "ours_easy_s0" / "checkpoints").mkdir()
    with pytest.raises(SystemExit, match=r"the results of seeds \[0\] .* are of another run than"):
        bw.main(["easy", "--seeds", "0", "--resume", "--out", str(out)])
    assert len(launched) == n + 1
    (out / "ours_easy_s0-1" / "config.yaml").write_text("checkpoint_buffer: false\n")
    with pytest.raises(SystemExit, match="ran with checkpoint_buffer=false, so its checkpoint has no buffer"):
        bw.main(["easy", "--seeds", "0,1", "--lanes", "--resume", "--out", str(out)])
