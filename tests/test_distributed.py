"""Training over two processes on 127.0.0.1 (jax.distributed, gloo collectives): the run equals the
single-process run on two forced host devices bit for bit, resumes across the same two processes, and a
process that dies, a coordinator that does not answer or mismatched settings end every other process with
one error line."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest
from test_cli import TINY, read_run, reference_file

CLI_SCRIPT = textwrap.dedent("""
    import contextlib, io, json, signal, sys
    from pathlib import Path
    import jax
    assert len(jax.devices()) == 2, jax.devices()
    from zson_jax import train
    TINY = ["split=18_4", "num_envs=4", "rollout_steps=5", "updates_per_call=2", "checkpoint_every=10",
            "eval_episodes_per_room=2", "lr=7e-4", "lr_final_scale=1", "entropy_floor=0", "matmul_dtype=bfloat16",
            "hide_target=0", "vocab_targets=0"]
    out = Path(sys.argv[1])
    def call(*args):
        o, e = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
            code = train.main(list(args))
        signal.signal(signal.SIGINT, signal.default_int_handler)
        return code, e.getvalue()
    res = {}
    res["straight"] = call(*TINY, "devices=2", "total_episodes=60", f"out_dir={out / 'a'}")[0]
    res["devices=3"] = call(*TINY, "devices=3", f"out_dir={out / 'd'}")
    res["num_envs=5"] = call(*TINY, "devices=2", "num_envs=5", f"out_dir={out / 'e'}")
    print("RESULT " + json.dumps(res))
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(args, port, n=2, env=None, ids=None):
    e = dict(os.environ, **(env or {}))
    e.pop("XLA_FLAGS", None)  # one CPU device per process
    return [subprocess.Popen([sys.executable, "-m", "zson_jax.train", *args, f"coordinator=127.0.0.1:{port}",
                              f"num_processes={n}", f"process_id={i}"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=e) for i in (ids if ids is not None else range(n))]


def finish(procs, timeout=300):
    return [(p.wait(timeout=timeout), *p.communicate()) for p in procs]


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("[Gloo]")]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


@pytest.mark.heavy(90)
def test_two_processes_killed_resumed_equal_two_devices(tmp_path):
    """Two processes, one killed mid-run (the other ends with one error line) and both resumed (restored into the
    sharded layout), equal one process on two forced host devices run straight to 60 episodes, bit for bit; that
    run is its own program (not the one-device one) whose metrics equal the one-device program's (recorded in
    tests/data/sweep_reference) to float tolerance (the mesh's reductions sum in another order), and impossible
    device counts are one error line each."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", CLI_SCRIPT, str(tmp_path)], capture_output=True, text=True, env=env,
                       timeout=500)
    assert r.returncode == 0 and "RESULT " in r.stdout, r.stderr[-3000:]
    res = json.loads(r.stdout.split("RESULT ", 1)[1])
    assert res["straight"] == 0
    # The one-device program's metrics for these settings, recorded (a sweep member's, which equal its run alone
    # bit for bit; checkpoint_every does not change them): the two-device run makes the same updates, its mesh's
    # reductions summed in another order, so it equals them to float tolerance and differs in the last bits.
    two = [json.loads(ln) for ln in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    ref = reference_file("sweep_reference/sweep/seed=0,lr=7e-4/metrics.jsonl").read_text().splitlines()
    one = [json.loads(ln) for ln in ref[:len(two)]]
    assert len(two) > 1 and len(one) == len(two) and all(a.keys() == b.keys() for a, b in zip(one, two))
    worst = max(abs(a[k] - b[k]) / (1e-3 * abs(b[k]) + 1e-5) for a, b in zip(one, two) for k in b)
    assert one != two and worst <= 1, worst
    code, err = res["devices=3"]
    assert code == 2 and err.strip() == "error: devices=3: this machine has 2 device(s)", err
    code, err = res["num_envs=5"]
    assert code == 2 and err.strip() == "error: num_envs=5 does not split evenly over 2 devices", err
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()
    # Two processes, one of them SIGKILLed mid-run: the other stops with one error line; both resumed from the
    # last checkpoint (restored into the sharded layout) finish with what the straight run wrote.
    d = tmp_path / "two"
    procs = launch([*TINY, "total_episodes=60", "peer_timeout=10", f"out_dir={d}"], free_port())
    deadline = time.time() + 240
    # a finished checkpoint (orbax's commit marker): a step directory alone may still be written by the peers
    while time.time() < deadline and not any(c.name.isdigit() and (c / "commit_success.txt").exists()
                                             for c in (d / "checkpoints").glob("*")):
        time.sleep(0.05)
    assert time.time() < deadline, "no finished checkpoint within 240 s"
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.time()
    rc, _, err = finish(procs[:1], timeout=120)[0]
    procs[1].communicate()  # reaped, its pipes closed
    assert not (d / "eval.json").exists(), "the run finished before a process could be killed"
    assert rc == 2 and time.time() - t0 < 60
    # the failed all-reduce (gloo sees the connection reset), or the watchdog if the collective just waits
    assert one_error_line(err).startswith("error: process 0:") and "another process of the run stopped" in err
    out = finish(launch([*TINY, "total_episodes=60", "peer_timeout=120", f"out_dir={d}", "resume=true"],
                        free_port()))
    assert all(rc == 0 for rc, _, _ in out), [e[-2000:] for _, _, e in out]
    assert "resumed from checkpoint" in out[0][2]
    assert "| SSNet (this run" in out[0][1] and out[1][1] == ""  # process 0 alone reports
    # Two gloo-connected processes reduce the same two per-device gradients as one process with two devices.
    ref = tmp_path / "a"
    assert read_run(d) == read_run(ref)
    assert sorted(p.name for p in d.iterdir()) == sorted(p.name for p in ref.iterdir())


@pytest.mark.heavy(15)
def test_unreachable_coordinator_and_mismatched_settings(tmp_path):
    # Process 1 without a coordinator, and process 0 alone (it hosts the coordinator; its peer never comes),
    # side by side, and two processes given different settings.
    p1, p0, port = free_port(), free_port(), free_port()
    procs = launch([*TINY, f"out_dir={tmp_path / 'a'}"], p1, ids=[1], env={"ZSON_INIT_TIMEOUT": "5"}) + \
        launch([*TINY, f"out_dir={tmp_path / 'a'}"], p0, ids=[0], env={"ZSON_INIT_TIMEOUT": "5"})
    # meanwhile (the two above mostly wait), two processes given different settings
    mismatched = [launch([*TINY, f"lr={lr}", f"out_dir={tmp_path / 'b'}"], port, ids=[i])[0]
                  for i, lr in ((0, "1e-3"), (1, "2e-3"))]
    (rc1, _, err1), (rc0, _, err0) = finish(procs, timeout=120)
    assert rc1 == 2 and f"process 1: could not join the 2 processes at 127.0.0.1:{p1} within 5 s" in \
        one_error_line(err1)
    assert rc0 == 2 and "process 0: could not join the 2 processes" in one_error_line(err0)
    assert not (tmp_path / "a").exists()
    for rc, _, err in finish(mismatched, timeout=180):
        assert rc == 2 and "the processes were given different settings" in one_error_line(err)
    assert not (tmp_path / "b").exists()
