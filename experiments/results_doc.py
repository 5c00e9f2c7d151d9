"""Generate docs/results.md from the run records kept in experiments/results/<name>/ (config.json,
eval.json, eval_random.json, metrics.jsonl, timing.jsonl copied from a run directory, or from each member of a
sweep with its sweep.json): `python experiments/results_doc.py [RUN_DIR NAME]` (with arguments it first
copies RUN_DIR, a run or a sweep, in as NAME)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import statistics
import sys
from pathlib import Path

from zson_jax import models
from zson_jax.config import RUN_INDEPENDENT, TrainConfig, from_saved, neutral_values
from zson_jax.evaluation import PAPER, table
from zson_jax.vocab import eval_scene_sets

ROOT = Path(__file__).resolve().parent.parent
KEEP = ("config.json", "versions.json", "eval.json", "eval_random.json", "metrics.jsonl", "timing.jsonl",
        "eval_scenes=val.json", "eval_random_scenes=val.json")
TAKE_OFF = 30.0  # final seen SR (%) on the validation scenes above which a seed counts as taken off (random: ~9)
# Records whose runs took an earlier attention kernel (their members at 64 environments, for the first sweeps):
# their commands reproduce them bit for bit at the commit named; today's kernel agrees to float32 rounding only.
EARLIER_KERNEL = {
    **dict.fromkeys(("make_train_quick_14_8_kernel", "recipe_14_8_r4", "recipe_18_4_r1"),
                    ("the attention kernel of before e3d04e0 (where its runs took the kernel: 64 environments)",
                     "65261c0")),
    **dict.fromkeys([f"make_train_quick_14_8_16x5_kernel_seed{s}" for s in range(3)],
                    ("the attention kernel of e3d04e0 (the projections outside it)", "2788b7d")),
    **dict.fromkeys([f"make_train_quick_14_8_{v}_seed{s}" for v in ("16x5_fused", "r11") for s in range(3)]
                    + [f"recipe_14_8_r{r}" for r in (9, 10, 11, 12, 13, 17)]
                    + [f"recipe_18_4_r{r}" for r in (10, 11, 14, 15, 16, 17)],
                    ("the attention kernel of 60a9e20 (before 639a27a ran the keys out of view as scalars)",
                     "95874b9")),
}


def earlier_kernel_note(name: str) -> list[str]:
    if name not in EARLIER_KERNEL:
        return []
    what, commit = EARLIER_KERNEL[name]
    return [f"Made with {what}: the command reproduces it bit for bit at {commit}; today's kernel agrees with "
            f"that one to float32 rounding only, so a rerun today drifts apart from the record as any two runs "
            f"that differ in the last bits do.", ""]


# Short runs of each model of the paper's Table 1 on 14_8 (each at most 30 minutes on the 2 cores).
SIDE_BY_SIDE = ("make_train_quick_14_8", "quick_zs_baseline_14_8", "quick_mjolnir_14_8")


def command_keys(cfg: dict) -> str:
    """The train keys that reproduce a record with today's defaults: model, split, seed, its length and every
    key whose value differs from today's default (those that only say how or where a run goes left out)."""
    defaults = dataclasses.asdict(TrainConfig())
    skip = (RUN_INDEPENDENT - {"total_episodes", "eval_every", "eval_scenes"}) | {"checkpoint_every", "preset"}
    text = lambda v: str(v).lower() if isinstance(v, bool) else str(v)  # noqa: E731  (as typed: true, not True)
    keys = ["model", "split", "seed", "total_episodes"] + sorted(
        k for k in cfg if k in defaults and k not in skip and k not in ("model", "split", "seed", "total_episodes")
        and cfg[k] != defaults[k])
    # what parse_overrides makes neutral where it cannot act (config.neutral_where_unused) needs no key
    neutral = neutral_values(cfg["model"], cfg.get("hide_target"))
    keys = [k for k in keys if not (k in neutral and cfg[k] == neutral[k])]
    n, k = cfg["num_envs"], "attention_kernel_from"
    if k in keys and (cfg["attention"] != "auto" or (cfg[k] <= n) == (defaults[k] <= n)):
        keys.remove(k)  # a threshold that picks the same path as today's
    return " ".join(f"{k}={text(cfg[k])}" for k in keys)


def side_by_side(res: Path) -> list[str]:
    rows, rnd, notes = {}, None, []
    for name in SIDE_BY_SIDE:
        d = res / name
        if not (d / "eval.json").exists():
            continue
        cfg = from_saved(json.loads((d / "config.json").read_text()))
        last = json.loads((d / "metrics.jsonl").read_text().splitlines()[-1])
        secs = sum(json.loads(ln)["seconds"] for ln in (d / "timing.jsonl").read_text().splitlines())
        label = models.get(cfg["model"]).label
        rows[f"{label} ({last['episodes']:,} episodes)"] = json.loads((d / "eval.json").read_text())
        rnd = json.loads((d / "eval_random.json").read_text())
        notes.append(f"{label}: {name}, {secs / 60:.1f} min of update time")
    if not rows:
        return []
    rows["Random (same evaluator)"] = rnd
    return ["## The models side by side: short runs on 14_8", "",
            "Each trained with the quick preset of the time (64 environments x 20 steps, 120,000 episodes, lr 1e-3; "
            "today's `preset=quick` is 16 x 5 at 25,000 episodes; MJOLNIR-o with total_episodes=80000 to stay "
            "within 30 minutes), evaluated on the same 800 test episodes; seed 0. " + "; ".join(notes) + ".", "",
            table(rows, "14_8", paper=("Random", "ZS-Baseline", "MJOLNIR-o", "SSNet")), ""]


def seed_tables(runs) -> list[str]:
    """One table per group of records whose configs differ only in seed (and out_dir), made on one CPU class:
    L>=1 SR / SPL per seed, then the mean and the sample standard deviation."""
    groups: dict[str, list] = {}
    for d in runs:
        cfg = from_saved(json.loads((d / "config.json").read_text()))
        # another kernel or another CPU class (bfloat16 products differ in the last bits) is another group
        cpu = (json.loads((d / "versions.json").read_text()).get("cpu", {}).get("features")
               if (d / "versions.json").exists() else None)  # the class the tests' references go by, not the model
        key = json.dumps({k: v for k, v in cfg.items() if k not in ("seed", "out_dir", "resume", "observe")},
                         sort_keys=True) + str(EARLIER_KERNEL.get(d.name, "")) + json.dumps(cpu, sort_keys=True)
        groups.setdefault(key, []).append((cfg["seed"], d))
    lines = []
    for members in groups.values():
        if len(members) < 2:
            continue
        names = ", ".join(d.name for _, d in sorted(members))
        lines += [f"## Over seeds: {names}", "", "| seed | unseen SR / SPL | seen SR / SPL |", "|---|---|---|"]
        cols = []
        for seed, d in sorted(members):
            ev = json.loads((d / "eval.json").read_text())
            row = [ev[g]["L>=1"][m] for g in ("unseen", "seen") for m in ("SR", "SPL")]
            cols.append(row)
            lines.append(f"| {seed} | {row[0]:.1f} / {row[1]:.1f} | {row[2]:.1f} / {row[3]:.1f} |")
        mean = [statistics.mean(c) for c in zip(*cols)]
        sd = [statistics.stdev(c) for c in zip(*cols)]
        lines += [f"| mean (sd) | {mean[0]:.1f} ({sd[0]:.1f}) / {mean[1]:.1f} ({sd[1]:.1f}) | "
                  f"{mean[2]:.1f} ({sd[2]:.1f}) / {mean[3]:.1f} ({sd[3]:.1f}) |", ""]
    return lines


def sweep_tables(res: Path) -> list[str]:
    """Per recorded sweep (a folder with sweep.json): its members grouped by every swept key but seed, with
    the mean and sample sd over seeds of SR / SPL (L>=1 and L>=5) on both class groups."""
    lines = []
    for d in sorted(p for p in res.iterdir() if (p / "sweep.json").exists()):
        listing = json.loads((d / "sweep.json").read_text())
        groups: dict[str, list] = {}
        for m in listing["members"]:
            if not (d / m["dir"] / "eval.json").exists():
                continue
            key = ", ".join(f"{k}={v}" for k, v in m["settings"].items() if k != "seed") or "(one setting)"
            groups.setdefault(key, []).append(json.loads((d / m["dir"] / "eval.json").read_text()))
        if not groups:
            continue
        first = listing["members"][0]["dir"]
        cfg = from_saved(json.loads((d / first / "config.json").read_text()))
        firsts = [prog["members"][0] for prog in listing["programs"]]  # a program's members share its calls
        secs = sum(sum(json.loads(ln)["seconds"] for ln in (d / m / "timing.jsonl").read_text().splitlines())
                   for m in firsts)
        lines += [f"## Sweep {d.name}", "", f"`{listing['command']}`", "",
                  f"The first member with today's keys (a preset's values may have changed since): "
                  f"`{command_keys(cfg)}`.", "",
                  f"{len(listing['members'])} members in {len(listing['programs'])} programs; split {cfg['split']}, "
                  f"{cfg['total_episodes']:,} episodes per member; {secs / 60:.1f} min of update time for all "
                  f"programs (their members vmapped). Mean (sd) over seeds, SR / SPL:", "",
                  "| setting | seeds | unseen L>=1 | unseen L>=5 | seen L>=1 | seen L>=5 |", "|---|---|---|---|---|---|"]
        for key, evs in groups.items():
            cells = []
            for g in ("unseen", "seen"):
                for k in ("L>=1", "L>=5"):
                    vals = [(e[g][k]["SR"], e[g][k]["SPL"]) for e in evs if e.get(g) and e[g][k]["SR"] is not None]
                    if not vals:
                        cells.append("-")
                        continue
                    sr, spl = zip(*vals)
                    sd = (lambda x: f" ({statistics.stdev(x):.1f})" if len(x) > 1 else "")
                    cells.append(f"{statistics.mean(sr):.1f}{sd(sr)} / {statistics.mean(spl):.1f}{sd(spl)}")
            lines.append(f"| {key} | {len(evs)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def update_minutes(timing: Path) -> tuple[float, float, int]:
    """(minutes of update time, the same without the chunks stopped for a benchmark, how many those were): a
    chunk over 5x the median is one a `kill -STOP` of the campaign fell into (its time was the pause)."""
    secs = [json.loads(ln)["seconds"] for ln in timing.read_text().splitlines()]
    med = statistics.median(secs)
    stopped = [x for x in secs if x > 5 * med]
    return sum(secs) / 60, (sum(secs) - sum(stopped) + med * len(stopped)) / 60, len(stopped)


def curve_tables(res: Path) -> list[str]:
    """Per recorded sweep whose members evaluated on the test scenes during training (eval_every): each seed's
    SR at every evaluation and at the end, its best, the end as a share of the best, against the paper's SSNet
    (issue 12's acceptance: each seed at least the paper's SR at the end, and at least 90% of its best); with the
    learning curves (docs/img/<sweep>.png, one line per seed)."""
    lines = []
    for d in sorted(p for p in res.iterdir() if (p / "sweep.json").exists()):
        listing = json.loads((d / "sweep.json").read_text())
        members = []
        for m in listing["members"]:
            f, final = d / m["dir"] / "metrics.jsonl", d / m["dir"] / "eval.json"
            if not (f.exists() and final.exists()):
                continue
            evals = [r for r in map(json.loads, f.read_text().splitlines()) if "eval" in r]  # whole rows
            if evals:
                members.append((m, evals, json.loads(final.read_text())))
        if not members:
            continue
        cfg = from_saved(json.loads((d / members[0][0]["dir"] / "config.json").read_text()))
        paper = PAPER.get(cfg["split"], {}).get(models.get(cfg["model"]).label)
        img = ROOT / "docs" / "img" / f"{d.name}.png"
        from zson_jax.plot import main as plot

        plot([f"run_dir={d}", f"out={img}", "seeds=lines"])
        firsts = {prog["members"][0] for prog in listing["programs"]}
        times = [update_minutes(d / m["dir"] / "timing.jsonl") for m, _, _ in members if m["name"] in firsts]
        total, alone, stopped = (sum(t[i] for t in times) for i in range(3))
        lines += [f"## Evaluations during training: sweep {d.name} (test scenes)", "",
                  f"`{listing['command']}`", "",
                  f"The first member with today's keys: `{command_keys(cfg)}`.", "",
                  f"Split {cfg['split']}, {cfg['total_episodes']:,} episodes per member, an evaluation every "
                  f"{cfg['eval_every']:,} episodes on the 40 test scenes ({cfg['eval_episodes_per_room']} episodes "
                  f"per room type and group), the end's from eval.json. {total:.0f} min of update time for the "
                  f"program{'s' if len(times) > 1 else ''} (its members vmapped), {alone:.0f} min without the "
                  f"{stopped} calls that a stop of the run for a benchmark fell into. L>=1 SR in percent.", "",
                  f"![{d.name}](img/{d.name}.png)", ""]
        verdict = {m["name"]: [] for m, _, _ in members}  # per seed, the acceptance's conditions that fail
        for g, col in (("unseen", 0), ("seen", 4)):
            at = [r["episodes"] for r in members[0][1]]
            ref = f"; the paper's SSNet: {paper[col]}" if paper else ""
            lines += [f"{g.capitalize()} classes (episodes of seed {members[0][0]['settings'].get('seed')}; the "
                      f"others within a few hundred{ref}):", "",
                      "| seed | " + " | ".join(f"{ep:,}" for ep in at) + " | end | best | end / best |",
                      "|---|" + "---|" * (len(at) + 3)]
            for m, evals, final in members:
                srs = [r["eval"][g]["SR"] for r in evals] + [final[g]["L>=1"]["SR"]]
                best = max(srs)
                lines.append(f"| {m['settings'].get('seed')} | " + " | ".join(f"{x:.1f}" for x in srs)
                             + f" | {best:.1f} | {srs[-1] / best:.2f} |")
                if paper and srs[-1] < paper[col]:
                    verdict[m["name"]].append(f"{g} {srs[-1]:.1f} < {paper[col]}")
                if g == "unseen" and srs[-1] < 0.9 * best:
                    verdict[m["name"]].append(f"{g} end / best {srs[-1] / best:.2f} < 0.9")
            lines.append("")
        if paper and cfg["total_episodes"] >= 900_000:  # the acceptance is at the paper's budget
            held = [m for m, _, _ in members if not verdict[m["name"]]]
            lines += [f"Issue 12's acceptance (at the end, each seed at least the paper's SR on both groups and an "
                      f"unseen SR of at least 90% of its best evaluation): {len(held)} of {len(members)} seeds hold"
                      + "".join(f"; seed {m['settings'].get('seed')}: " + ", ".join(verdict[m["name"]])
                                for m, _, _ in members if verdict[m["name"]]) + ".", ""]
        lines += chosen_on_val(d, members)
        vals = [(m, d / m["dir"] / "eval_scenes=val.json") for m, _, _ in members]
        if all(f.exists() for _, f in vals):  # `evaluate scenes=val` of the end: comparable with the val studies
            lines += ["The end on the validation scenes (`python -m zson_jax.evaluate run_dir=<member> scenes=val`, "
                      "the episode list of the recipe studies), L>=1 SR:", "", "| seed | unseen | seen |",
                      "|---|---|---|"]
            for m, f in vals:
                v = json.loads(f.read_text())
                lines.append(f"| {m['settings'].get('seed')} | {v['unseen']['L>=1']['SR']:.1f} | "
                             f"{v['seen']['L>=1']['SR']:.1f} |")
            lines.append("")
        notes = d / "NOTES.md"
        if notes.exists():
            lines += [notes.read_text().strip(), ""]
    return lines


# experiments/final_900k.sh's runs: their rows' labels, and the paper's row each stands beside (Table 3's on 18_4).
FINAL_RUNS = {"zs_baseline": "ZS-Baseline", "mjolnir": "MJOLNIR-o", "ssnet_paper": "SSNet, the paper's episodes",
              "ssnet": "SSNet, the default recipe (beyond the paper)",
              "ssnet_pr_off": "SSNet, SA on, PR off (default recipe)",
              "ssnet_sa_pr_off": "SSNet, SA off, PR off (default recipe)"}
FINAL_PAPER_ROW = {"zs_baseline": "ZS-Baseline", "mjolnir": "MJOLNIR-o", "ssnet_paper": "SSNet", "ssnet": "SSNet",
                   "ssnet_pr_off": "SSNet, SA on, PR off", "ssnet_sa_pr_off": "SSNet, SA off, PR off"}
# eval.json's cells in PAPER's order: unseen L>=1 SR, SPL, unseen L>=5 SR, SPL, then seen likewise
FINAL_CELLS = [(g, lv, m) for g in ("unseen", "seen") for lv in ("L>=1", "L>=5") for m in ("SR", "SPL")]
FINAL_SPLITS = ("14_8", "18_4", "normal")
# The paper's Table 3 (18_4, unseen classes; SPEC section 8), in PAPER's order: unseen SR, SPL at L>=1, at L>=5.
PAPER_ABLATIONS = {"SSNet, SA on, PR off": (27.9, 8.2, 12.1, 4.8, None, None, None, None),
                   "SSNet, SA off, PR off": (20.3, 4.5, 10.7, 4.3, None, None, None, None)}


def final_tables(res: Path, img_dir: Path = ROOT / "docs" / "img") -> list[str]:
    """The paper's tables from experiments/final_900k.sh's records, experiments/results/final_<split>_<run>/
    seed=N/ (one `python -m zson_jax.train` run each): per split, every column of the paper (unseen and seen, L>=1
    and L>=5, SR and SPL) as the mean and standard deviation over the finished seeds, the paper's row beside each,
    then each seed's values; then each seed's unseen SR at every evaluation, its end over its best, and issue
    12's acceptance for SSNet's default recipe."""
    recs = {}
    for split in FINAL_SPLITS:
        for run in FINAL_RUNS:
            seeds = sorted(d for d in (res / f"final_{split}_{run}").glob("seed=*") if (d / "eval.json").exists())
            if seeds:
                recs[split, run] = seeds
    if not recs:
        return []
    lines = ["## The paper's tables at 900,000 episodes (experiments/final_900k.sh)", "",
             "Each row's runs: `experiments/final_900k.sh RUN CORE RUNS SPLIT SEED`, one seed a process, trained on "
             "all 80 training scenes (holdout_val=false), evaluated on the 40 test scenes (eval.json: 2,000 episodes "
             "per class group). \"SSNet, the paper's episodes\" trains exactly as the baselines do (`ssnet_paper`); "
             "the default recipe adds SSNet's hidden-target and vocabulary-target episodes, beyond the paper. SR / SPL "
             "in percent: the mean ± the standard deviation over the seeds finished so far (n), each seed's below. "
             "Update minutes: of the training chunks, a chunk that a pause of the run for a benchmark fell into (over "
             "5x the run's median) counted at the median.", ""]
    seed_of = lambda d: d.name.split("=")[1]  # noqa: E731  (seed=N)
    head = ("| model | n | unseen SR | unseen SPL | unseen L>=5 SR | unseen L>=5 SPL | seen SR | seen SPL | "
            "seen L>=5 SR | seen L>=5 SPL |")
    rule = "|---|---|" + "---|" * len(FINAL_CELLS)
    cell = lambda e, c: e.get(c[0], {}).get(c[1], {}).get(c[2])  # noqa: E731
    for split in FINAL_SPLITS:
        rows = [(run, recs[split, run]) for run in FINAL_RUNS if (split, run) in recs]
        if not rows:
            continue
        lines += [f"### Split {split}", "", head, rule]
        paper_rows = {**PAPER.get(split, {}), **(PAPER_ABLATIONS if split == "18_4" else {})}
        curves, per_seed, shown = [], [], set()
        for run, seeds in rows:
            evs = [json.loads((d / "eval.json").read_text()) for d in seeds]
            cells = []
            for c in FINAL_CELLS:
                vals = [v for v in (cell(e, c) for e in evs) if v is not None]
                sd = f" ± {statistics.stdev(vals):.1f}" if len(vals) > 1 else ""
                cells.append(f"{statistics.mean(vals):.1f}{sd}" if vals else "-")
            lines.append(f"| {FINAL_RUNS[run]} | {len(seeds)} | " + " | ".join(cells) + " |")
            paper_label = FINAL_PAPER_ROW[run]
            if paper_label in paper_rows and paper_label not in shown:
                shown.add(paper_label)
                lines.append(f"| {paper_label} (paper) | | " + " | ".join("-" if x is None else f"{x}"
                                                                        for x in paper_rows[paper_label]) + " |")
            for d, e in zip(seeds, evs):
                t = d / "timing.jsonl"
                minutes = f"{update_minutes(t)[1]:.0f}" if t.exists() else "-"
                per_seed.append(f"| {FINAL_RUNS[run]} | {seed_of(d)} | " + " | ".join(
                    "-" if cell(e, c) is None else f"{cell(e, c):.1f}" for c in FINAL_CELLS) + f" | {minutes} |")
            curves.append((run, seeds, evs))
        lines += ["", f"Each seed on {split} (the last column: update minutes):", "",
                  head.replace("| model | n |", "| model | seed |") + " minutes |", rule + "---|", *per_seed, ""]
        for run, seeds, evs in curves:
            paper = paper_rows.get(FINAL_PAPER_ROW[run])
            if not evs[0].get("unseen"):  # the normal split: no unseen classes, so no curve of them
                continue
            evals = [[r for r in map(json.loads, (d / "metrics.jsonl").read_text().splitlines()) if "eval" in r]
                     for d in seeds]  # each seed's rows with an evaluation, read once
            first = evals[0]
            at = [r["episodes"] for r in first]
            img = img_dir / f"final_{split}_{run}.png"
            from zson_jax.plot import main as plot

            plot([f"run_dir={d}" for d in seeds] + [f"out={img}"])
            lines += [f"![final_{split}_{run}](img/{img.name})", "",
                      f"{FINAL_RUNS[run]} on {split}, unseen SR at each evaluation during training (test scenes, "
                      f"{first[-1]['eval']['unseen']['episodes']:,} episodes; episodes of seed "
                      f"{seed_of(seeds[0])}, the others within a few hundred; the last is the end's, "
                      f"eval.json):", "",
                      "| seed | " + " | ".join(f"{e:,}" for e in at) + " | best | end / best |",
                      "|---|" + "---|" * (len(at) + 2)]
            held = []
            for d, ev, rows_ in zip(seeds, evs, evals):
                srs = [r["eval"]["unseen"]["SR"] for r in rows_]
                assert srs[-1] == ev["unseen"]["L>=1"]["SR"], d  # the end's evaluation is the last one's
                best = max(srs)
                lines.append(f"| {seed_of(d)} | " + " | ".join(f"{x:.1f}" for x in srs)
                             + f" | {best:.1f} | {srs[-1] / best:.2f} |")
                if paper:
                    seen = ev["seen"]["L>=1"]["SR"]
                    fails = ([f"unseen {srs[-1]:.1f} < {paper[0]}"] * (srs[-1] < paper[0])
                             + [f"seen {seen:.1f} < {paper[4]}"] * (paper[4] is not None and seen < paper[4])
                             + [f"end / best {srs[-1] / best:.2f} < 0.9"] * (srs[-1] < 0.9 * best))
                    held.append((seed_of(d), fails))
            lines.append("")
            if run == "ssnet" and held:
                lines += [f"Issue 12's acceptance on {split} (each of seeds 0, 1 and 2 at the end at least the paper's "
                          f"SR on both groups, and an unseen SR of at least 90% of its best evaluation): "
                          f"{sum(not f for _, f in held)} of {len(held)} finished seeds hold"
                          + "".join(f"; seed {s}: " + ", ".join(f) for s, f in held if f) + ".", ""]
    return lines


def chosen_on_val(d: Path, members) -> list[str]:
    """The release's protocol with the validation scenes in place of the test scenes: per seed, the evaluation
    (every eval_every episodes, and the end) whose validation unseen SR is best, and its test SR. Only for
    sweeps that evaluated on both (eval_scenes=val+test)."""
    rows = []
    for m, rows_with_eval, final in members:  # curve_tables' members: their metrics rows that hold an evaluation
        end_val = d / m["dir"] / "eval_scenes=val.json"
        evals = [(r["episodes"], r["eval_val"]["unseen"]["SR"], r["eval"]) for r in rows_with_eval if "eval_val" in r]
        if not evals or not end_val.exists():
            return []
        ends = {g: {"SR": final[g]["L>=1"]["SR"]} for g in ("unseen", "seen")}
        evals.append(("end", json.loads(end_val.read_text())["unseen"]["L>=1"]["SR"], ends))
        at, val, test = max(evals, key=lambda e: e[1])  # the first of equals: the earliest
        rows.append(f"| {m['settings'].get('seed')} | {at if at == 'end' else f'{at:,}'} | {val:.1f} | "
                    f"{test['unseen']['SR']:.1f} | {test['seen']['SR']:.1f} |")
    return ["Chosen on the validation scenes (the release reports the best of its checkpoints on the test "
            "scenes' unseen targets, docs/training.md; here the evaluation with the best validation unseen SR), "
            "L>=1 SR:", "", "| seed | chosen at (episodes) | val unseen | test unseen | test seen |",
            "|---|---|---|---|---|", *rows, ""]


GLANCE = "<!-- every setting at a glance -->"  # RECIPE_SUMMARY.md's marker for glance_table
# the keys of a study's command that say where and how often, not what was trained
NOT_A_SETTING = ("out_dir", "split", "seed", "eval_every", "eval_scenes", "eval_episodes_per_room", "resume",
                 "total_episodes")


def study_order(name: str) -> tuple:
    """recipe_<split>_r<N>[_<machine>]: by split, then round, so that the rounds read in the order they ran."""
    head, _, rest = name.partition("_r")
    num, _, tail = rest.partition("_")
    return (head, int(num) if num.isdigit() else 0, tail)


def setting_keys(command: str, setting: str) -> str:
    """What a member of a study trained with beyond its commit's defaults: the command's single-valued keys that
    are not NOT_A_SETTING, then the member's own values of the swept ones (`setting`, "k=v, k=v")."""
    fixed = [t for t in command.split()[3:] if "=" in t and t.split("=")[0] not in NOT_A_SETTING and "," not in t]
    return " ".join(fixed + ([] if setting == "(one setting)" else setting.split(", ")))


def glance_table(rows: list[dict]) -> list[str]:
    """One row per setting of every recipe study: the issue's table (take off, final and best SR, wall time) in
    one place, the rounds in the order they ran; each study's section below has its curves and notes."""
    out = ["Every setting of the study at a glance (generated from experiments/results/recipe_*; validation "
           "scenes; SR in percent, mean over the seeds; a seed takes off when its final seen SR is at least "
           f"{TAKE_OFF:.0f}%; \"final\" is the latest evaluation where a study stopped before its end, at the "
           "episodes given; update time of the program its seeds were vmapped in, on the CPU of its time; keys: "
           "those its command set beyond the defaults of the commit that ran it, which its section names):", "",
           "| study | split | keys | episodes | take off | unseen final / best | seen final / best | update time |",
           "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: study_order(r["study"])):
        out.append(f"| [{r['study']}](#recipe-study-{r['study']}-validation-scenes) | {r['split']} | {r['keys']} | "
                   f"{r['episodes']} | {r['take_off']} | {r['unseen']} | {r['seen']} | {r['minutes']:.0f} min |")
    return out + [""]


def recipe_tables(res: Path) -> tuple[list[str], list[dict]]:
    """Per recorded sweep whose members evaluated on the validation scenes (eval_scenes=val): per setting, the
    fraction of seeds that take off, the final and best validation SR during training (mean over seeds, and
    per seed), and the update time; with its learning curves (docs/img/<sweep>.png, one line per seed). A study
    stopped before its end (no evaluation at the end yet) is shown at its latest evaluation during training,
    and says so. Also returns those rows, one per setting, for glance_table."""
    lines, without, glance = [], [], []
    for d in sorted(p for p in res.iterdir() if (p / "sweep.json").exists()):
        listing = json.loads((d / "sweep.json").read_text())
        groups: dict[str, list] = {}
        reached = []  # per member without an end: the episodes its records reach
        for m in listing["members"]:
            f = d / m["dir"] / "metrics.jsonl"
            if not f.exists():
                continue
            mcfg = json.loads((d / m["dir"] / "config.json").read_text())
            if "val" not in eval_scene_sets(mcfg.get("eval_scenes", "test")):
                continue  # a run that evaluated on the test scenes, with a val evaluation after it (curve_tables)
            rows = [json.loads(ln) for ln in f.read_text().splitlines()]
            if not rows:
                continue  # a member stopped before its first chunk
            evals = [(r["episodes"], r["eval_val"]) for r in rows if "eval_val" in r]
            end = d / m["dir"] / "eval_scenes=val.json"
            if end.exists():  # the evaluation at the end of training
                final = json.loads(end.read_text())
                evals.append((None, {g: final[g]["L>=1"] for g in ("unseen", "seen")}))
            if rows[-1]["episodes"] < mcfg.get("total_episodes", 0):
                reached.append(rows[-1]["episodes"])
            if not evals:
                continue
            secs = sum(json.loads(ln)["seconds"] for ln in (d / m["dir"] / "timing.jsonl").read_text().splitlines())
            key = ", ".join(f"{k}={v}" for k, v in m["settings"].items() if k != "seed") or "(one setting)"
            groups.setdefault(key, []).append((m["settings"].get("seed"), evals, secs, end.exists()))
        if not groups:
            if reached and (d / "NOTES.md").exists():  # what its author recorded so far, with its command
                lines += [f"## Recipe study {d.name} (no evaluation during training yet)", "",
                          f"`{listing['command']}`", "", f"The records reach {min(reached):,}-{max(reached):,} "
                          f"episodes per member.", "", (d / "NOTES.md").read_text().strip(), ""]
            elif reached:
                without.append(d.name)
            continue
        cfg = from_saved(json.loads((d / listing["members"][0]["dir"] / "config.json").read_text()))
        img = ROOT / "docs" / "img" / f"{d.name}.png"
        from zson_jax.plot import main as plot

        plot([f"run_dir={d}", f"out={img}", "seeds=lines"])
        unfinished = (f" Stopped before its end: the records reach {min(reached):,}-{max(reached):,} episodes per "
                      f"member, and no evaluation at the end was made, so \"final\" below is the latest evaluation "
                      f"during training." if reached else "")
        lines += [f"## Recipe study {d.name} (validation scenes)", "", f"`{listing['command']}`", "",
                  f"Split {cfg['split']}, {cfg['total_episodes']:,} episodes per member, evaluations every "
                  f"{cfg['eval_every']:,} episodes on the validation scenes ({cfg['eval_episodes_per_room']} "
                  f"episodes per room type and group).{unfinished} A seed takes off when its final seen SR is at "
                  f"least {TAKE_OFF:.0f}% (random actions: about 9%). SR in percent; final (the evaluation at the "
                  f"end) / best of the evaluations during training and the final one; "
                  f"per seed in brackets. Update time: of the program its seeds were vmapped in.", "",
                  *earlier_kernel_note(d.name),
                  f"![{d.name}](img/{d.name}.png)", "",
                  "| setting | take off | unseen final / best | seen final / best | update time |",
                  "|---|---|---|---|---|"]
        for key, seeds in groups.items():
            fin_u = [e[-1][1]["unseen"]["SR"] for _, e, _, _ in seeds]
            best_u = [max(v["unseen"]["SR"] for _, v in e) for _, e, _, _ in seeds]
            fin_s = [e[-1][1]["seen"]["SR"] for _, e, _, _ in seeds]
            best_s = [max(v["seen"]["SR"] for _, v in e) for _, e, _, _ in seeds]
            up = sum(f >= TAKE_OFF for f in fin_s)
            per = lambda xs: "[" + ", ".join(f"{x:.1f}" for x in xs) + "]"  # noqa: E731
            mean = statistics.mean
            unseen, seen = f"{mean(fin_u):.1f} / {mean(best_u):.1f}", f"{mean(fin_s):.1f} / {mean(best_s):.1f}"
            minutes = mean(s for _, _, s, _ in seeds) / 60
            lines.append(f"| {key} | {up}/{len(seeds)} | {unseen} {per(fin_u)} | {seen} {per(fin_s)} | "
                         f"{minutes:.1f} min |")
            keys = setting_keys(listing["command"], key)
            glance.append({"study": d.name, "split": cfg["split"], "keys": f"`{keys}`" if keys else "",
                           "episodes": (f"{cfg['total_episodes']:,}" if not reached else
                                        f"{min(reached):,} (of {cfg['total_episodes']:,})"),
                           "take_off": f"{up}/{len(seeds)}", "unseen": unseen, "seen": seen, "minutes": minutes})
        lines.append("")
        if len(groups) == 1:  # one setting: its SR at every evaluation, seed by seed
            [(key, seeds)] = groups.items()
            at = [ep for ep, _ in seeds[0][1] if ep is not None]
            ended = all(done for *_, done in seeds)
            for g in ("unseen", "seen"):
                lines += [f"{g.capitalize()} SR at each evaluation (episodes of seed {seeds[0][0]}; the others within "
                          "a few hundred):", "", "| seed | " + " | ".join(f"{ep:,}" for ep in at)
                          + (" | end |" if ended else " |"), "|---|" + "---|" * (len(at) + ended)]
                for seed, e, _, _ in seeds:
                    lines.append(f"| {seed} | " + " | ".join(f"{v[g]['SR']:.1f}" for _, v in e) + " |")
                lines.append("")
        notes = d / "NOTES.md"  # what the study's author concluded, kept through regeneration
        if notes.exists():
            lines += [notes.read_text().strip(), ""]
    if without:
        lines += ["Recipe studies stopped before their first evaluation on the validation scenes (records kept, "
                  "nothing to tabulate): " + ", ".join(without) + ".", ""]
    return lines, glance


def main(argv):
    res = ROOT / "experiments" / "results"
    if len(argv) == 2:
        src, dst = Path(argv[0]), res / argv[1]
        members = [m["dir"] for m in json.loads((src / "sweep.json").read_text())["members"]] if (
            src / "sweep.json").exists() else [""]
        for m in members:  # a sweep: its listing and each member's small files
            (dst / m).mkdir(parents=True, exist_ok=True)
            for f in KEEP:
                if (src / m / f).exists():  # val-scene runs have no test evaluation, and the reverse
                    shutil.copyfile(src / m / f, dst / m / f)
        if members != [""]:
            shutil.copyfile(src / "sweep.json", dst / "sweep.json")
    lines = ["# Results", "", "Generated by `python experiments/results_doc.py` from experiments/results/; "
             "SR / SPL in percent on the 40 test scenes, the evaluation episode list of eval_seed 0.", ""]
    runs = sorted(p for p in res.iterdir() if (p / "eval.json").exists())
    lines += final_tables(res)  # the paper's tables first, before any study round
    lines += side_by_side(res)
    recipes, glance = recipe_tables(res)
    summary = res / "RECIPE_SUMMARY.md"  # the recipe study's conclusions so far, written by its author
    if summary.exists():
        lines += [summary.read_text().strip().replace(GLANCE, "\n".join(glance_table(glance)).strip()), ""]
    lines += curve_tables(res)
    lines += recipes
    lines += sweep_tables(res)
    lines += seed_tables(runs)
    for d in runs:
        cfg = from_saved(json.loads((d / "config.json").read_text()))
        ev = json.loads((d / "eval.json").read_text())
        rnd = json.loads((d / "eval_random.json").read_text())
        metrics = [json.loads(ln) for ln in (d / "metrics.jsonl").read_text().splitlines()]
        timing = [json.loads(ln) for ln in (d / "timing.jsonl").read_text().splitlines()]
        secs = sum(t["seconds"] for t in timing)
        last = metrics[-1]
        label = models.get(cfg["model"]).label
        overrides = command_keys(cfg)
        lines += [f"## {d.name}", "", f"`python -m zson_jax.train {overrides} out_dir=runs/{d.name}`", "",
                  *earlier_kernel_note(d.name),
                  f"{last['episodes']} training episodes, {last['env_steps']} env steps in {secs / 60:.1f} min of "
                  f"update time ({last['env_steps'] / secs:,.0f} env steps/s, 2-core CPU); final running "
                  f"training SR {last['train_SR']:.1f}%.", "",
                  table({f"{label} (this run)": ev, "Random (same evaluator)": rnd}, cfg["split"],
                        paper=("Random", label)), ""]
        evals = [(m["episodes"], m["eval"]) for m in metrics if "eval" in m]
        if evals:
            lines += ["Evaluations during training (L>=1 SR):", "", "| episodes | unseen SR | seen SR |",
                      "|---|---|---|"]
            lines += [f"| {e} | {v['unseen']['SR'] if v['unseen'] else '-'} | {v['seen']['SR']} |" for e, v in evals]
            lines.append("")
    (ROOT / "docs" / "results.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {ROOT / 'docs' / 'results.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
