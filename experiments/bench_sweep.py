"""train_sps against num_envs: `python experiments/bench_sweep.py [N ...]` runs `zson_jax.bench` per size, for
each LSTM matmul dtype with the observation kernel and for bfloat16 also with the XLA observation path (one
process each, so peak memory is per run), and writes experiments/results/bench_sweep.jsonl."""

import json
import subprocess
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent / "results" / "bench_sweep.jsonl"
SIZES = [16, 64, 256, 1024, 4096]
RUNS = [("float32", "kernel"), ("bfloat16", "kernel"), ("bfloat16", "xla")]  # (matmul_dtype, observe)

if __name__ == "__main__":
    sizes = [int(a) for a in sys.argv[1:]] or SIZES
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w") as f:
        for n, (dtype, observe) in ((n, r) for n in sizes for r in RUNS):
            upc = max(1, min(10, 20480 // (n * 20)))
            args = [f"num_envs={n}", f"updates_per_call={upc}", "repeats=2", f"matmul_dtype={dtype}",
                    f"observe={observe}"]
            r = subprocess.run([sys.executable, "-m", "zson_jax.bench", *args], capture_output=True, text=True)
            line = r.stdout.strip().splitlines()[-1] if r.returncode == 0 else json.dumps(
                {"num_envs": n, "error": r.stderr.strip().splitlines()[-1]})
            print(line, flush=True)
            f.write(line + "\n")
