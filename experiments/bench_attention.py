"""The self-attention kernel against the XLA formulation: `python experiments/bench_attention.py [N ...]` runs
`zson_jax.bench attention=xla` and `attention=kernel` alternately, one process each, `rounds` times per size
(default 1), and appends to experiments/results/bench_attention.jsonl (one bench line per run, with its round); the
table it prints is the best run per size and path in that file."""

import json
import subprocess
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent / "results" / "bench_attention.jsonl"
SIZES = [16, 64, 256, 1024]
ROUNDS = 1

if __name__ == "__main__":
    sizes = [int(a) for a in sys.argv[1:]] or SIZES
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "a") as f:  # appends: rerun sizes are kept beside earlier runs
        for n in sizes:
            upc = max(1, min(10, 20480 // (n * 20)))
            for rnd in range(ROUNDS):
                for attention in ("xla", "kernel"):
                    args = [f"num_envs={n}", f"updates_per_call={upc}", "repeats=2", f"attention={attention}",
                            "eval_episodes_per_room=25"]
                    r = subprocess.run([sys.executable, "-m", "zson_jax.bench", *args], capture_output=True, text=True)
                    rec = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else {
                        "num_envs": n, "attention": attention, "error": r.stderr.strip().splitlines()[-1]}
                    rec["round"] = rnd
                    print(json.dumps(rec), flush=True)
                    f.write(json.dumps(rec) + "\n")
    rows = [json.loads(x) for x in OUT.read_text().splitlines()]
    print("| num_envs | train_sps xla | train_sps kernel | ratio |")
    for n in sizes:
        best = {a: max((r.get("train_sps", 0) for r in rows if r["num_envs"] == n and r.get("attention") == a),
                       default=0) for a in ("xla", "kernel")}
        print(f"| {n} | {best['xla']:,} | {best['kernel']:,} | {best['kernel'] / max(best['xla'], 1):.2f} |")
