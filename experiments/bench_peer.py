"""zson_jax's training throughput beside the batched PyTorch peer, alternately in one window:
`python experiments/bench_peer.py [--sizes 16,64,256,1024] [--seconds 20] [--rounds 2] [--peer-dtypes auto|bf16,f32|f32]
[--peer FILE]`.

For each size, zson_jax's `python -m zson_jax.bench num_envs=N` (SSNet, 20-step rollouts, the LSTM product in
training's default precision: bfloat16 where the CPU has bfloat16 units, float32 elsewhere) and the peer
`torch_a2c_batched.py N 20 SECONDS DTYPE eager` (../shared/peers: the same SSNet and update in plain PyTorch,
bfloat16 autocast or float32) run one after the other, `rounds` times, best of each kept. The ratio is against
the faster of the peer's precisions. `auto` runs the peer in bfloat16 and float32 where the CPU has bfloat16
units (AMX or AVX-512 BF16), in float32 only elsewhere: without them PyTorch's bfloat16 autocast crawls (AMD
Zen 3: a 20-second run at 1,024 environments had not ended after 6 minutes), and a PyTorch user there would run
float32.
PyTorch is installed into a side environment (~/.cache/zson_jax/torch-peer-venv), never the project's.
Writes the table, with the float32 and bfloat16 matrix-product rates the bench measured in the same run,
between the markers of docs/performance.md's section "Against the PyTorch peer", and prints it.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = Path.home() / ".cache" / "zson_jax" / "torch-peer-venv"
BEGIN, END = "<!-- bench_peer: begin -->", "<!-- bench_peer: end -->"


def torch_python() -> Path:
    py = VENV / "bin" / "python"
    if not (py.exists() and subprocess.run([py, "-c", "import torch"], capture_output=True).returncode == 0):
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
        # 2.13.0 is the CPU build this machine keeps on disk; a bare `torch` would download a CUDA build of GBs
        subprocess.run([py, "-m", "pip", "install", "-q", "numpy", "torch==2.13.0"], check=True)
    return py


def ours(n: int) -> dict:
    r = subprocess.run([sys.executable, "-m", "zson_jax.bench", f"num_envs={n}", "rollout_steps=20",
                        "eval_episodes_per_room=1"], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def peer(py: Path, script: Path, n: int, seconds: float, dtype: str) -> tuple[float, str]:
    r = subprocess.run([py, str(script), str(n), "20", str(seconds), dtype, "eager"], capture_output=True,
                       text=True, check=True)
    out = r.stdout.strip().splitlines()[-1]
    return float(re.search(r"SPS=(\d+)", out).group(1)), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="16,64,256,1024")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--peer-dtypes", default="auto")
    ap.add_argument("--peer", default=str(ROOT.parent / "shared" / "peers" / "torch_a2c_batched.py"))
    args = ap.parse_args()
    py = torch_python()
    version = subprocess.run([py, "-c", "import torch; print(torch.__version__)"], capture_output=True,
                             text=True).stdout.strip()
    cpu = json.loads(subprocess.run([sys.executable, "-c", "import json; from zson_jax.timing import BF16_UNITS, "
                                     "cpu_info; print(json.dumps({**cpu_info(), 'bf16_units': BF16_UNITS}))"],
                                    capture_output=True, text=True).stdout)
    dtypes = args.peer_dtypes.split(",")
    if args.peer_dtypes == "auto":
        dtypes = ["bf16", "f32"] if set(cpu["bf16_units"]) & set(cpu["features"]) else ["f32"]
    rows, rates, ours_dtypes = [], [], set()
    for n in map(int, args.sizes.split(",")):
        best_ours, mfu, mfu32 = 0.0, 0.0, 0.0
        best_peer = {d: 0.0 for d in dtypes}
        for _ in range(args.rounds):
            o = ours(n)
            if o["train_sps"] > best_ours:
                best_ours, mfu, mfu32 = o["train_sps"], o["mfu_bf16"], o["mfu"]
            rates.append((o["matmul_gflops"], o["matmul_bf16_gflops"]))
            ours_dtypes.add(o["matmul_dtype"])
            for d in dtypes:
                best_peer[d] = max(best_peer[d], peer(py, Path(args.peer), n, args.seconds, d)[0])
        top = max(best_peer.values())
        rows.append((n, best_ours, best_peer, top, mfu, mfu32))
        print(json.dumps({"num_envs": n, "zson_jax_train_sps": best_ours, "peer_sps": best_peer,
                          "ratio": round(best_ours / top, 2), "mfu_bf16": mfu, "mfu": mfu32}),
              flush=True)
    f32 = [a for a, _ in rates]
    b16 = [b for _, b in rates]
    table = [BEGIN, f"Measured {time.strftime('%Y-%m-%d')} on {cpu['model']} ({', '.join(cpu['features'])}) by "
             f"`python experiments/bench_peer.py` (PyTorch "
             f"{version}, eager; zson_jax {' and '.join(sorted(ours_dtypes))} LSTM product; best of {args.rounds} "
             f"alternating rounds; float32 "
             f"product {min(f32):.0f}-{max(f32):.0f} GFLOP/s, bfloat16 {min(b16):.0f}-{max(b16):.0f} GFLOP/s in the "
             f"same run; the ratio is against the faster peer):", "",
             "| num_envs | zson_jax train_sps | " + " | ".join(f"PyTorch peer SPS ({d})" for d in dtypes)
             + " | ratio | zson_jax mfu_bf16 | zson_jax mfu |", "|---|---|" + "---|" * len(dtypes) + "---|---|---|"]
    table += [f"| {n:,} | {a:,.0f} | " + " | ".join(f"{p[d]:,.0f}" for d in dtypes)
              + f" | {a / t:.2f} | {m:.3f} | {m32:.3f} |"
              for n, a, p, t, m, m32 in rows]
    table.append(END)
    doc = ROOT / "docs" / "performance.md"
    text = doc.read_text()
    if BEGIN in text:
        text = text[:text.index(BEGIN)] + "\n".join(table) + text[text.index(END) + len(END):]
    else:
        text += "\n## Against the PyTorch peer\n\n" + "\n".join(table) + "\n"
    doc.write_text(text)
    print("\n".join(table))


if __name__ == "__main__":
    main()
