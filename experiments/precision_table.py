"""float32 against bfloat16 LSTM products, same seeds: `python experiments/precision_table.py` prints the
markdown table of docs/performance.md from the runs kept in experiments/results (seed 0:
make_train_quick_14_8 and quick_float32_14_8; seeds 1-2: precision/seed_S_DTYPE), each made with
`python -m zson_jax.train split=14_8 num_envs=64 rollout_steps=20 total_episodes=120000 lr=1e-3 eval_episodes_per_room=100
seed=S matmul_dtype=DTYPE` (the quick preset of the time)."""

import json
from pathlib import Path

RES = Path(__file__).resolve().parent / "results"
RUNS = {(0, "float32"): RES / "quick_float32_14_8", (0, "bfloat16"): RES / "make_train_quick_14_8"}
RUNS.update({(s, d): RES / "precision" / f"seed_{s}_{d}" for s in (1, 2) for d in ("float32", "bfloat16")})


def row(seed, dtype, d):
    ev = json.loads((d / "eval.json").read_text())
    metrics = [json.loads(ln) for ln in (d / "metrics.jsonl").read_text().splitlines()]
    secs = sum(json.loads(ln)["seconds"] for ln in (d / "timing.jsonl").read_text().splitlines())
    sr = {u: m["train_SR"] for m in metrics for u in (500, 1000) if m["update"] == u}
    cells = [f"{ev[g]['L>=1']['SR']:.1f} / {ev[g]['L>=1']['SPL']:.1f}" for g in ("seen", "unseen")]
    curve = " / ".join(f"{v:.1f}" for v in (sr.get(500, float("nan")), sr.get(1000, float("nan")),
                                              metrics[-1]["train_SR"]))
    return f"| {seed} | {dtype} | {secs / 60:.1f} | {curve} | " + " | ".join(cells) + " |"


if __name__ == "__main__":
    print("| seed | matmul_dtype | update minutes | train SR at update 500 / 1000 / end | seen SR / SPL | "
          "unseen SR / SPL |")
    print("|---|---|---|---|---|---|")
    for (seed, dtype), d in sorted(RUNS.items()):
        if (d / "eval.json").exists():
            print(row(seed, dtype, d))
