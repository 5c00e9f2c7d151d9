"""Throughput of one run over two local processes (jax.distributed, gloo) against one process with two forced
host devices, the same program either way: `python experiments/bench_processes.py [NUM_ENVS] [EPISODES]`.
Prints one JSON line per setting (median env steps/s of the chunks after the first, from timing.jsonl) and
writes nothing else. Run it alone on the machine: a timing is only worth something beside its baseline."""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def median_sps(d: Path) -> float:
    rows = [json.loads(ln) for ln in (d / "timing.jsonl").read_text().splitlines()]
    return statistics.median(r["env_sps"] for r in rows[1:])


def main(argv):
    n = int(argv[0]) if argv else 256
    episodes = int(argv[1]) if len(argv) > 1 else 20000
    args = ["split=14_8", f"num_envs={n}", "rollout_steps=20", f"total_episodes={episodes}",
            "eval_episodes_per_room=1", "checkpoint_every=100000"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
        subprocess.run([sys.executable, "-m", "zson_jax.train", *args, "devices=2", f"out_dir={tmp / 'one'}"],
                       check=True, env=env, capture_output=True)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        procs = [subprocess.Popen([sys.executable, "-m", "zson_jax.train", *args, f"coordinator=127.0.0.1:{port}",
                                   "num_processes=2", f"process_id={i}", f"out_dir={tmp / 'two'}"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(2)]
        if any(p.wait() for p in procs):
            raise SystemExit("the two-process run failed")
        for name in ("one", "two"):
            label = "1 process, 2 devices" if name == "one" else "2 processes, 1 device each"
            print(json.dumps({"setting": label, "num_envs": n, "env_sps": round(median_sps(tmp / name))}))


if __name__ == "__main__":
    main(sys.argv[1:])
