"""The campaign scripts of experiments/: each study's command, under today's defaults, still gives the config its
committed record ran with (so a stopped campaign resumes and a rerun reproduces it); each final run is the paper's
protocol as one `python -m zson_jax.train` run, the campaign runs each once, and results_doc lays them out."""

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from zson_jax.config import RUN_INDEPENDENT, TrainConfig, from_saved, parse_overrides, to_dict

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def command(script: str, *args: str, module: str = "zson_jax.sweep") -> list[str]:
    """The key=value arguments of the `module` run that `script` would start (PY=echo prints them instead)."""
    out = subprocess.run(["bash", str(ROOT / "experiments" / script), *args], env={**os.environ, "PY": "echo"},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[:2] == ["-m", module], out[:3]
    return out[2:]


def member(argv: list[str], seed: str):
    """One member of the sweep `argv` (seed=a,b,c as seed=`seed`), built as the sweep builds it."""
    return parse_overrides(TrainConfig, [a if not a.startswith("seed=") else f"seed={seed}" for a in argv])


def studies(script: str) -> list[str]:
    return re.findall(r"^  ([a-z0-9_|]+)\)", (ROOT / "experiments" / script).read_text(), re.M)


def test_each_recorded_study_gives_its_records_config():
    # matmul_dtype=auto and lstm_product=auto resolve by the machine (a resumed run keeps its own), the rest says how
    # or where it runs
    skip = RUN_INDEPENDENT | {"preset", "matmul_dtype", "lstm_product"}
    checked = 0
    for study in studies("recipe_900k.sh"):
        for split in ("14_8", "18_4"):
            saved = sorted((RESULTS / f"recipe_{split}_{study}").glob("seed=*/config.json"))
            if not saved:
                continue
            argv = command("recipe_900k.sh", study, "0", "/tmp/unused", split)
            rec = from_saved(json.loads(saved[0].read_text()))
            now = to_dict(member(argv, str(rec["seed"])))
            diff = {k: (rec.get(k), v) for k, v in now.items() if k not in skip and rec.get(k) != v}
            assert not diff, f"recipe_900k.sh {study} {split} no longer gives {saved[0]}: {diff}"
            checked += 1
    assert checked >= 40  # the committed records (r9-r48 on one or both splits)


@pytest.mark.parametrize("run", ["ssnet", "ssnet_paper", "ssnet_pr_off", "ssnet_sa_pr_off", "zs_baseline", "mjolnir"])
def test_final_runs_are_the_paper_protocol(run):
    assert run in "|".join(studies("final_900k.sh")).split("|")
    argv = command("final_900k.sh", run, "0", "/tmp/unused", "18_4", "2", module="zson_jax.train")
    c = parse_overrides(TrainConfig, argv)
    assert (c.seed, c.out_dir, c.split, c.resume) == (2, f"/tmp/unused/final_18_4_{run}/seed=2", "18_4", False)
    assert (c.holdout_val, c.total_episodes, c.eval_every, c.eval_scenes, c.eval_episodes_per_room) == \
        (False, 900_000, 100_000, "test", 500)
    assert c.model == (run if run in ("zs_baseline", "mjolnir") else "ssnet")
    assert (c.self_attention, c.partial_reward) == {"ssnet_pr_off": (True, False),
                                                    "ssnet_sa_pr_off": (False, False)}.get(run, (True, True))
    # SSNet's runs are the default recipe; the baselines' and ssnet_paper are it with SSNet's own episodes neutral
    default = TrainConfig()
    keys = ("lr", "lr_final_scale", "lr_decay_episodes", "entropy_floor", "num_envs", "rollout_steps",
            "stop_loss_coef")
    assert all(getattr(c, k) == getattr(default, k) for k in keys)
    ssnet_own = (c.hide_target, c.hidden_partial_reward, c.vocab_targets)
    assert ssnet_own == ((0.0, True, 0.0) if c.model != "ssnet" or run == "ssnet_paper" else
                         (default.hide_target, default.hidden_partial_reward, default.vocab_targets))


def test_final_run_resumes_where_it_has_a_config(tmp_path):
    out = tmp_path / "final_14_8_ssnet" / "seed=0"
    out.mkdir(parents=True)
    (out / "config.json").write_text("{}")
    argv = command("final_900k.sh", "ssnet", "0", str(tmp_path), "14_8", module="zson_jax.train")
    assert parse_overrides(TrainConfig, argv).resume is True


def test_final_run_refuses_an_unknown_run():
    r = subprocess.run(["bash", str(ROOT / "experiments" / "final_900k.sh"), "ssnet_typo"],
                       env={**os.environ, "PY": "echo"}, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: unknown run ssnet_typo"), r.stderr


def test_final_tables_show_each_seed_beside_the_paper(tmp_path):
    import shutil
    import statistics
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    import results_doc

    rec = RESULTS / "recipe_18_4_r46"  # a committed 900,000-episode record stands in for a final run's seeds
    for s in (0, 2):
        shutil.copytree(rec / f"seed={s}", tmp_path / "final_18_4_ssnet" / f"seed={s}")
    ev = [json.loads((rec / f"seed={s}" / "eval.json").read_text()) for s in (0, 2)]
    lines = results_doc.final_tables(tmp_path, img_dir=tmp_path)
    assert (tmp_path / "final_18_4_ssnet.png").stat().st_size > 0 and "![final_18_4_ssnet](img/final_18_4_ssnet.png)" in lines
    label = "SSNet, the default recipe (beyond the paper)"
    row = next(ln for ln in lines if ln.startswith(f"| {label} | 2 |"))
    cells = row.strip("|").split(" | ")[2:]
    assert len(cells) == 8  # every column of the paper: unseen and seen, L>=1 and L>=5, SR and SPL
    for cell, (g, lv, m) in zip(cells, results_doc.FINAL_CELLS):
        vals = [e[g][lv][m] for e in ev]
        assert cell.strip() == f"{statistics.mean(vals):.1f} ± {statistics.stdev(vals):.1f}"
    assert "| SSNet (paper) | | 28.6 | 9.0 | 12.5 | 5.6 | 59.0 | 19.7 | 38.6 | 18.3 |" in lines
    for s, e in zip((0, 2), ev):  # each seed's values one table below
        assert any(ln.startswith(f"| {label} | {s} | {e['unseen']['L>=1']['SR']:.1f} | ") for ln in lines)
    sr = [e["unseen"]["L>=1"]["SR"] for e in ev]
    verdict = next(ln for ln in lines if ln.startswith("Issue 12's acceptance on 18_4"))
    assert "0 of 2 finished seeds hold" in verdict and f"seed 0: unseen {sr[0]:.1f} < 28.6" in verdict


def test_final_campaign_runs_every_table_row_once_and_skips_finished_ones(tmp_path):
    done = tmp_path / "final_14_8_ssnet" / "seed=0"
    done.mkdir(parents=True)
    (done / "eval.json").write_text("{}")
    committed = tmp_path / "records" / "final_18_4_ssnet_pr_off" / "seed=1"  # a committed record counts as done
    committed.mkdir(parents=True)
    (committed / "eval.json").write_text("{}")
    out = subprocess.run(["bash", str(ROOT / "experiments" / "final_campaign.sh"), str(tmp_path), "0",
                          str(tmp_path / "records")],
                         env={**os.environ, "PY": "echo"}, capture_output=True, text=True, check=True).stdout
    jobs = [tuple(ln.split(": ")[1].replace(" seed ", " ").split()) for ln in out.splitlines() if ": " in ln
            and "nothing left" not in ln]
    expected = {(r, s, str(k)) for k in range(3) for r, s in
                [("ssnet", "14_8"), ("ssnet", "18_4"), ("ssnet_pr_off", "18_4"), ("ssnet_sa_pr_off", "18_4")]
                + [(m, s) for m in ("zs_baseline", "mjolnir") for s in ("14_8", "18_4")]
                + [("ssnet_paper", s) for s in ("14_8", "18_4", "normal")]
                + [(m, "normal") for m in ("ssnet", "zs_baseline", "mjolnir")]} - {("ssnet", "14_8", "0"),
                                                                                ("ssnet_pr_off", "18_4", "1")}
    assert len(jobs) == len(set(jobs)) and set(jobs) == expected
    assert jobs[:2] == [("ssnet", "18_4", "0"), ("ssnet", "14_8", "1")]  # SSNet's seeds first, both splits
    # then the ablations, SSNet at the baselines' recipe, normal
    assert {r for r, *_ in jobs[:22]} == {"ssnet", "ssnet_paper", "ssnet_pr_off", "ssnet_sa_pr_off"}
    assert jobs[10] == ("ssnet_paper", "14_8", "0")
    assert jobs[22] == ("zs_baseline", "14_8", "0")  # the baselines last, a seed of each split in turn
    log = (tmp_path / "final_18_4_ssnet_seed0.log").read_text().split()
    assert log[:2] == ["-m", "zson_jax.train"] and f"out_dir={tmp_path}/final_18_4_ssnet/seed=0" in log


def test_glance_table_lists_each_setting_in_round_order_with_its_keys():
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    import results_doc

    cmd = json.loads((RESULTS / "recipe_14_8_r7" / "sweep.json").read_text())["command"]
    assert results_doc.setting_keys(cmd, "lr=3e-4") == "num_envs=16 rollout_steps=5 lr=3e-4"  # out_dir, seed... dropped
    row = dict(split="14_8", keys="`k=1`", episodes="900,000", take_off="3/3", unseen="20.0 / 22.0",
               seen="60.0 / 61.0", minutes=90.4)
    lines = results_doc.glance_table([{**row, "study": n} for n in ("recipe_18_4_r2", "recipe_14_8_r10",
                                                                     "recipe_14_8_r2", "recipe_14_8_r2_zen4")])
    order = [ln.split("]")[0].lstrip("| [") for ln in lines if ln.startswith("| [")]
    assert order == ["recipe_14_8_r2", "recipe_14_8_r2_zen4", "recipe_14_8_r10", "recipe_18_4_r2"]
    assert ("| [recipe_14_8_r10](#recipe-study-recipe_14_8_r10-validation-scenes) | 14_8 | `k=1` | 900,000 | 3/3 | "
            "20.0 / 22.0 | 60.0 / 61.0 | 90 min |") in lines
