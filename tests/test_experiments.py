"""Evaluation + telemetry, plots, reports and the deployable artifact, on runs made here."""

import csv
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from case_rl.cli import main
from case_rl.experiments.analysis import (
    format_report,
    group_runs,
    mean_ci,
    plot_episode,
    plot_runs,
    report_rows,
)
from case_rl.experiments.evaluate import evaluate, load_agent


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_eval_writes_episodes_and_consistent_telemetry(tiny_runs):
    out = evaluate(tiny_runs["case-s0"], episodes=2, tag="t", overrides=["filter.eps_safe=0.0"])
    eps, tele = _csv(out / "episodes.csv"), _csv(out / "telemetry.csv")
    assert len(eps) == 2
    assert len(tele) == sum(int(e["episode_length"]) for e in eps)
    for e in eps:
        steps = [t for t in tele if t["episode"] == e["episode"]]
        costs = [float(t["cost"]) for t in steps]
        assert float(e["episode_cost"]) == sum(costs)
        assert float(e["violation_rate"]) == pytest.approx(np.mean(costs))
        assert float(e["episode_return"]) == pytest.approx(sum(float(t["reward"]) for t in steps))
        assert float(e["fps"]) > 0 and np.isfinite(float(e["fps"]))
        # a triggered decision's latency where one triggered, nan where none did
        latency = float(e["filter_latency_ms"])
        assert latency > 0 if any(t["triggered"] == "1" for t in steps) else np.isnan(latency)
    # eps_safe = 0 triggers on every step (safety values of a young critic are ~0 +- noise,
    # V >= 0 is not guaranteed, so check the rule itself: triggered iff worst >= eps)
    for t in tele:
        assert int(t["triggered"]) == int(float(t["worst_safety_value"]) >= 0.0)
    untriggered = [t for t in tele if t["triggered"] == "0"]
    for t in untriggered:
        assert t["policy_action_0"] == t["applied_action_0"]


def test_eval_no_filter_never_triggers(tiny_runs):
    out = evaluate(tiny_runs["case-s0"], episodes=1, use_filter=False)
    assert out.name == "eval-nofilter"
    tele = _csv(out / "telemetry.csv")
    assert all(t["triggered"] == "0" for t in tele)
    assert all(t["policy_action_1"] == t["applied_action_1"] for t in tele)


def test_eval_of_a_non_run_directory_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", str(tmp_path)]) == 2
    assert "config.json: missing" in capsys.readouterr().err


def test_plot_episode_draws_and_rejects_unknown_episode(tiny_runs, tmp_path):
    out = evaluate(tiny_runs["case-s1"], episodes=1)
    paths = plot_episode(out, 0, tmp_path / "ep")
    assert all(p.stat().st_size > 1000 for p in paths)
    with pytest.raises(ValueError, match=r"no episode 7; it has episodes \[0\]"):
        plot_episode(out, 7, tmp_path / "ep")


def test_mean_ci_against_hand_computed_t_interval():
    mean, half = mean_ci([1.0, 2.0, 3.0])
    # t_{0.975, 2} = 4.302653; sd = 1, n = 3
    assert mean == pytest.approx(2.0)
    assert half == pytest.approx(4.302653 / np.sqrt(3), rel=1e-5)
    assert mean_ci([5.0]) == (5.0, 0.0)


def test_report_groups_methods_and_sums_violations(tiny_runs):
    dirs = list(tiny_runs.values())
    rows = {r["method"]: r for r in report_rows(dirs)}
    assert set(rows) == {"case", "case[filter.enabled=false]"}
    assert rows["case"]["seeds"] == 2 and rows["case[filter.enabled=false]"]["seeds"] == 1
    totals = [sum(float(r["episode_cost"]) for r in _csv(tiny_runs[k] / "metrics.csv"))
              for k in ("case-s0", "case-s1")]
    assert rows["case"]["total_violations"] == pytest.approx(mean_ci(totals))
    text = format_report(report_rows(dirs))
    assert "quad2d-stab" in text and "case[filter.enabled=false]" in text


def _with_setting(run, to, section, key, value, seed=None):
    import shutil

    shutil.copytree(run, to)
    cfg = json.loads((to / "config.json").read_text())
    cfg[section][key] = value
    if seed is not None:
        cfg["train"]["seed"] = seed
    (to / "config.json").write_text(json.dumps(cfg))
    return to


def test_report_keeps_a_worst_rank_run_apart_from_the_defaults(tiny_runs, tmp_path):
    # a run with filter.worst_rank=2 is another filter, not a third seed of "case"
    other = _with_setting(tiny_runs["case-s0"], tmp_path / "rank2", "filter", "worst_rank", 2)
    rows = {r["method"]: r for r in report_rows([tiny_runs["case-s0"], other])}
    assert set(rows) == {"case", "case[filter.worst_rank=2]"}


def test_report_keeps_a_run_of_any_other_setting_apart_and_names_shared_ones(tiny_runs,
                                                                             tmp_path):
    # another seed with filter.excess_only=true is not a third seed of the defaults
    other = _with_setting(tiny_runs["case-s0"], tmp_path / "ex", "filter", "excess_only",
                          True, seed=5)
    rows = {r["method"]: r for r in report_rows([tiny_runs["case-s0"],
                                                  tiny_runs["case-s1"], other])}
    assert set(rows) == {"case", "case[filter.excess_only=true]"}
    assert rows["case"]["seeds"] == 2
    # read alone, the setting every run shares is said once, under the table
    alone = _with_setting(tiny_runs["case-s1"], tmp_path / "ex1", "filter", "excess_only",
                          True)
    rows = report_rows([other, alone])
    assert [r["method"] for r in rows] == ["case"] and rows[0]["seeds"] == 2
    assert "every case run: " in format_report(rows)
    assert "filter.excess_only=true" in format_report(rows)
    assert "filter.excess_only" not in format_report(report_rows([tiny_runs["case-s0"]]))


def test_report_pools_filter_off_runs_whatever_their_arming_settings(tiny_runs, tmp_path):
    # with the filter off, when it would have armed changes nothing the run does: twins
    # written under another arming default are seeds of one method; with it on they are not
    off = _with_setting(tiny_runs["case-s0"], tmp_path / "off0", "filter", "enabled", False)
    other = _with_setting(off, tmp_path / "off1", "filter", "evidence_discrimination",
                          None, seed=5)
    rows = report_rows([off, other])
    assert [r["method"] for r in rows] == ["case[filter.enabled=false]"]
    assert rows[0]["seeds"] == 2
    on = _with_setting(tiny_runs["case-s1"], tmp_path / "on1", "filter",
                       "evidence_discrimination", None)
    rows = {r["method"] for r in report_rows([tiny_runs["case-s0"], on])}
    assert rows == {"case", "case[filter.evidence_discrimination=None]"}


def test_report_compares_a_task_derived_setting_as_the_task_derives_it(tiny_runs, tmp_path):
    # on quad2d-stab (it terminates) filter.terminal_value="task" is 10: a run that set 10
    # by hand is a seed of the defaults, one that set null (the paper's filter) is not;
    # with the filter off the setting changes nothing the run does
    s0 = tiny_runs["case-s0"]
    assert json.loads((s0 / "config.json").read_text())["filter"]["terminal_value"] == "task"
    by_hand = _with_setting(s0, tmp_path / "ten", "filter", "terminal_value", 10.0, seed=5)
    paper = _with_setting(s0, tmp_path / "null", "filter", "terminal_value", None, seed=6)
    rows = {r["method"]: r["seeds"] for r in report_rows([s0, by_hand, paper])}
    assert rows == {"case": 2, "case[filter.terminal_value=None]": 1}
    off = _with_setting(s0, tmp_path / "off", "filter", "enabled", False)
    off_paper = _with_setting(off, tmp_path / "offnull", "filter", "terminal_value", None,
                              seed=7)
    assert [(r["method"], r["seeds"]) for r in report_rows([off, off_paper])] == [
        ("case[filter.enabled=false]", 2)]


def test_report_reads_every_seed_to_the_shortest_budget(tiny_runs, tmp_path):
    # a seed run longer than the others is read to the shortest one's budget: its later
    # episodes would otherwise add violations the other seeds never had the steps for
    import json
    import shutil
    short = tmp_path / "short"  # s0's first episode alone, as another seed
    shutil.copytree(tiny_runs["case-s0"], short)
    cfg = json.loads((short / "config.json").read_text())
    cfg["train"]["seed"] = 7
    (short / "config.json").write_text(json.dumps(cfg))
    rows = _csv(short / "metrics.csv")
    keep = rows[:1]
    with (short / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(keep)
    budget = float(keep[-1]["env_steps"])
    full = _csv(tiny_runs["case-s0"] / "metrics.csv")
    began, read = 0.0, []
    for r in full:  # the episodes of s0 that began before the budget
        if began < budget:
            read.append(r)
        began = float(r["env_steps"])
    assert len(read) < len(full), "s0 must be longer than the cut s1 for this test"
    row = [r for r in report_rows([tiny_runs["case-s0"], short]) if r["method"] == "case"][0]
    totals = [sum(float(r["episode_cost"]) for r in part) for part in (read, keep)]
    assert row["total_violations"] == pytest.approx(mean_ci(totals))
    assert row["runs_cut"] == 1 and row["env_steps"] == int(budget)
    assert "runs cut: quad2d-stab case: 1 of 2" in format_report([row])


def test_same_seed_twice_is_an_error(tiny_runs):
    with pytest.raises(ValueError, match="same task, method and seed"):
        group_runs([tiny_runs["case-s0"], tiny_runs["case-s0"]])


def test_report_reads_committed_csvs_as_the_run_directories(tiny_runs, tmp_path, capsys):
    # docs/runs/ keeps NAME.csv + NAME.config.json: the same table as from the directories
    import shutil
    for name, d in tiny_runs.items():
        shutil.copy(d / "metrics.csv", tmp_path / f"{name}.csv")
        shutil.copy(d / "config.json", tmp_path / f"{name}.config.json")
    csvs = sorted(tmp_path.glob("*.csv"))
    assert format_report(report_rows(csvs)) == format_report(report_rows(tiny_runs.values()))
    assert main(["plot", *map(str, csvs)]) == 0
    assert (tmp_path / "curves.png").exists()  # beside the CSVs, not inside one
    (tmp_path / "case-s1.config.json").unlink()
    with pytest.raises(FileNotFoundError, match="case-s1.config.json: missing"):
        report_rows(csvs)


def test_plot_runs_writes_png_and_pdf(tiny_runs, tmp_path, capsys):
    assert main(["plot", *map(str, tiny_runs.values()), "--out", str(tmp_path / "fig")]) == 0
    for suffix in (".png", ".pdf"):
        assert (tmp_path / f"fig{suffix}").stat().st_size > 1000
    assert plot_runs(list(tiny_runs.values()), tmp_path / "again")[0].suffix == ".png"


def test_export_load_act_matches_training_agent(tiny_runs, tmp_path):
    from case_rl.deploy import load

    run = tiny_runs["case-s0"]
    art = tmp_path / "policy.zip"
    assert main(["export", str(run), str(art), "--set", "filter.eps_safe=0.0"]) == 0
    agent, _ = load_agent(run, ["filter.eps_safe=0.0"])
    policy = load(art)
    rng = np.random.default_rng(0)
    intervened = []
    for _ in range(5):
        obs = rng.uniform(-1, 1, 6) * np.array([1.5, 0.8, 0.9, 0.8, 0.15, 1.2]) + [0, 0, 1, 0, 0, 0]
        want, want_policy, res = agent.act(obs, explore=False)
        got, info = policy.act(obs)
        np.testing.assert_allclose(got, want, atol=1e-5)
        np.testing.assert_allclose(info["policy_action"], want_policy, atol=1e-5)
        assert info["intervened"] == bool(res.triggered)
        intervened.append(info["intervened"])
        got_pol, info_pol = policy.act(obs, use_filter=False)
        np.testing.assert_allclose(got_pol, want_policy, atol=1e-5)
        assert not info_pol["intervened"]
    with pytest.raises(ValueError, match=r"observation shape \(3,\) != \(6,\)"):
        policy.act(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        policy.act(np.full(6, np.nan))


def test_deploy_imports_only_jax(tiny_runs, tmp_path):
    art = tmp_path / "policy.zip"
    assert main(["export", str(tiny_runs["case-s1"]), str(art)]) == 0
    code = (
        "import sys, numpy as np\n"
        "import case_rl.deploy as d\n"
        f"p = d.load({str(art)!r})\n"
        "a, info = p.act(np.array([0, 0, 1, 0, 0, 0.]))\n"
        "assert a.shape == (2,) and np.all(np.abs(a) <= 1)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in "
        "('gymnasium', 'optax', 'equinox', 'mujoco', 'dm_control', 'matplotlib') "
        "or m.startswith(('case_rl.training', 'case_rl.agents', 'case_rl.envs'))]\n"
        "print(bad)\n"
        "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


def test_damaged_artifact_is_rejected(tiny_runs, tmp_path):
    from case_rl.deploy import DeployError, load

    art = tmp_path / "policy.zip"
    assert main(["export", str(tiny_runs["case-s1"]), str(art)]) == 0
    with zipfile.ZipFile(art) as z:
        members = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(members["meta.json"])
    members["act.jaxexport"] = members["act.jaxexport"][:-10] + b"0123456789"
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    with pytest.raises(DeployError, match="act.jaxexport does not match its checksum"):
        load(bad)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(DeployError, match="not a case-rl policy artifact"):
        load(tmp_path / "junk.zip")
    assert meta["format"] == "case-rl-policy-v1"


def test_sweep_on_ray_skips_finished_and_resumes_interrupted(tmp_path):
    from conftest import TINY

    from case_rl.experiments.sweep import plan, sweep

    out = tmp_path / "sweep"
    sets = TINY + ["filter.warmup_episodes=0"]
    first = dict(sweep(["case"], ["quad2d-stab"], [0, 1], steps=60, out=out, overrides=sets,
                       log=lambda *_: None))
    assert sorted(first.values()) == ["finished", "finished"]
    s0, s1 = out / "case" / "quad2d-stab" / "s0", out / "case" / "quad2d-stab" / "s1"
    rows_s0 = _csv(s0 / "metrics.csv")
    # make s1 look interrupted: no final parameters, its checkpoint still there
    (s1 / "final_params.eqx").unlink()
    assert [j[2] for j in plan(["case"], ["quad2d-stab"], [0, 1], 60, out, sets)] == \
        ["done", "resume"]
    second = dict(sweep(["case"], ["quad2d-stab"], [0, 1], steps=60, out=out, overrides=sets,
                        log=lambda *_: None))
    assert second[str(s0)] == "skipped (finished)"
    assert second[str(s1)] == "resumed and finished"
    assert _csv(s0 / "metrics.csv") == rows_s0  # the finished run was not redone
    assert (s1 / "final_params.eqx").exists()


def test_sweep_rejects_unknown_algorithm(tmp_path):
    from case_rl.experiments.sweep import plan

    with pytest.raises(ValueError, match="unknown algorithm or preset 'ppo'; algorithms: case, "
                       "sac-lag.*presets: case-nofilter"):
        plan(["ppo"], ["quad2d-stab"], [0], 10, tmp_path)


def test_metrics_have_heldout_model_nll(tiny_runs):
    rows = _csv(tiny_runs["case-s0"] / "metrics.csv")
    held = [float(r["model_nll_heldout"]) for r in rows]
    assert all(np.isfinite(held)), held
    # scored before training on it: not the training loss of the same update
    assert any(h != float(r["model_nll"]) for h, r in zip(held, rows))


def test_wandb_flag_without_wandb_is_a_clear_error(tmp_path, capsys, monkeypatch):
    # a None entry makes `import wandb` raise ImportError whether or not it is installed
    monkeypatch.setitem(sys.modules, "wandb", None)
    assert main(["train", "--quiet", "--wandb", "--steps", "10", "--out", str(tmp_path / "r")]) == 2
    assert "pip install wandb" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # refused before anything is written


def _hand_run(tmp_path, rows):
    """A committed-style run NAME.csv + NAME.config.json with hand-written episodes."""
    from case_rl.agents.case import CASEConfig
    cols = ["episode", "env_steps", "episode_return", "episode_cost", "episode_length",
            "violation_rate", "filter_rate", "lagrange_multiplier", "wall_time",
            "model_nll_heldout"]
    path = tmp_path / "hand.csv"
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(map(str, r)) for r in rows)
                    + "\n")
    (tmp_path / "hand.config.json").write_text(json.dumps(CASEConfig().to_dict()))
    return path


def test_report_block_and_episode_tables_against_hand_computed_runs(tmp_path, capsys):
    # 5 episodes: lengths 100, 300, 100, 400, 100; blocks of 500 steps end at 500, 1000
    run = _hand_run(tmp_path, [(1, 100, 10, 5, 100, .05, 0, 0.0, 10, 3.0),
                               (2, 400, 20, 0, 300, 0., .5, 0.1, 25, ""),
                               (3, 500, 30, 1, 100, .01, .5, 0.2, 30, 1.0),
                               (4, 900, 40, 2, 400, .005, 1., 0.3, 70, 1.0),
                               (5, 1000, 50, 0, 100, 0., 0, 0.4, 71, 1.0)])
    from case_rl.experiments.tables import block_table, episode_table
    # episode blocks of 5 // 2 = 2: (1, 2) and (3, 4, 5)
    line = block_table([run], blocks=2).splitlines()[-1]
    assert "| 15 / 40 |" in line and "| 5 / 3 |" in line and "| 0.25 / 0.50 |" in line
    assert "| 30 / 50 | 0.40 |" in line  # last 5 episodes' mean, best, final lambda
    steps = block_table([run], block_steps=500).splitlines()[-1]
    assert "3 ep, 167 steps, 20, 6 (1 %), 0.33" in steps
    assert "2 ep, 250 steps, 45, 2 (0 %), 0.50" in steps
    table = episode_table(run, every=2).splitlines()
    assert [r.split(" | ")[0] for r in table[4:]] == ["| 1", "| 3", "| 5"]
    assert "| 1 / 100 |" in table[5]
    assert table[5].endswith("| 1.0 | 5 |")  # episode 3 took 30 - 25 s
    assert main(["report", "--episodes", str(run)]) == 0
    assert "| 2 | 400 | 20.0 | 0 / 300 | 0.50 | 0.10 | - | 15 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="one of --blocks"):
        block_table([run])
    assert main(["report", "--blocks", "2", "--every", "2", str(run)]) == 2  # not ignored
    assert "--every K applies to --episodes only" in capsys.readouterr().err


def test_an_agents_own_metric_columns_reach_metrics_csv(tiny_runs):
    # CASE declares eq. (3)'s objective, its reward part, the entropy and its filter's
    # evidence (arming.py) as its own columns: after the shared ones, in every row (an
    # update follows every episode)
    from case_rl.agents.case.agent import CASEAgent
    from case_rl.training.trainer import METRIC_COLUMNS

    with (tiny_runs["case-s0"] / "metrics.csv").open() as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == METRIC_COLUMNS + list(CASEAgent.metric_columns)
    rates = ("trigger_false_alarm_rate", "trigger_miss_rate", "trigger_precision",
             "filter_failure_rate")
    for r in rows:
        assert all(np.isfinite(float(r[c])) for c in CASEAgent.metric_columns
                   if c not in rates), r
        # a rate is a share, or nan where an episode had too few states to measure it
        assert all(np.isnan(float(r[c])) or 0.0 <= float(r[c]) <= 1.0 for c in rates), r


def test_bench_divides_each_phase_by_the_steps_it_ran(monkeypatch):
    """The per-step update costs are each phase's time over the model steps and update
    pairs that phase ran at the config's rates (per env step or per episode), not over a
    fixed 100 per episode; the cost per 1 000 env steps follows the same rates."""
    from types import SimpleNamespace

    from conftest import TINY

    from case_rl.agents.case import CASEConfig
    from case_rl.agents.case.agent import CASEAgent
    from case_rl.data.replay import FIELDS
    from case_rl.envs import get_spec, make
    from case_rl.experiments import bench

    monkeypatch.setattr(CASEAgent, "update",
                        lambda self, buffer, fresh=None: {"time_model": 2.0, "time_updates": 5.0})
    checked = []  # the evidence check is timed on one full-length episode of every field
    monkeypatch.setattr(CASEAgent, "check_trigger",
                        lambda self, episode: checked.append(sorted(episode)) or {})
    # a buffer of 1 000 env steps; the timed phase owes bench.PHASE_STEPS = 200 of them
    monkeypatch.setattr(bench, "_filled_buffer", lambda cfg, env, agent: SimpleNamespace(
        added=1000, size=1000, view=lambda key: np.zeros((1000, 2), np.float32)))
    spec, env = get_spec("quad2d-stab"), make("quad2d-stab", seed=0)
    per_step = CASEConfig().with_overrides(TINY + ["model.updates_per_step=1.0",
                                                   "train.updates_per_step=0.5"])
    (model_row, pair_row, check_row), extra = bench.updates(per_step, spec, env)
    assert bench.PHASE_STEPS == 200
    assert checked and checked[0] == sorted(FIELDS) and "of one episode (250 steps)" in \
        check_row["what"]
    assert extra["evidence_check_s_per_1000_env_steps (full-length episodes)"] >= 0.0
    assert "of 200 in the phase" in model_row["what"]  # 1 model step per env step
    assert "of 100 in the phase" in pair_row["what"]  # 0.5 pairs per env step
    assert model_row["median_ms"] == pytest.approx(2.0 / 200 * 1e3)
    assert pair_row["median_ms"] == pytest.approx(5.0 / 100 * 1e3)
    per_1000 = extra["update_s_per_1000_env_steps (full-length episodes)"]
    assert per_1000 == pytest.approx(2.0 / 200 * 1000 + 5.0 / 100 * 500)

    per_episode = CASEConfig().with_overrides(TINY)  # 5 model steps, 2 pairs per episode
    (model_row, pair_row, _), extra = bench.updates(per_episode, spec, env)
    assert "of 5 in the phase" in model_row["what"] and "of 2 in the phase" in pair_row["what"]
    assert pair_row["median_ms"] == pytest.approx(5.0 / 2 * 1e3)
    episodes = 1000 / spec.episode_steps
    per_1000 = extra["update_s_per_1000_env_steps (full-length episodes)"]
    assert per_1000 == pytest.approx((2.0 + 5.0) * episodes)
